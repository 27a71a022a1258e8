"""Per-edge reliability of one backbone pass: features -> head -> decisions (paper Sec. 3.6).

This is the single code path behind the ROS ``predictor`` node and the offline bag evaluator,
so their outputs are equal by construction. For a :class:`~geocond_core.prediction.Prediction`
of S frames and every pair (i < j):

* ``phi`` (7 features), ``psi`` (pose encoding) and the feed-forward ``T_ij = T_j inv(T_i)``;
* head outputs ``u`` and ``g``; calibrated ``p_fail = P(e > tau)`` (NaN without calibration);
* a decision, in this order of precedence:

  1. ``PRUNE`` when ``p_fail >= prune_probability`` (or, without calibration,
     ``u >= prune_uncertainty``), or when a frame of the pair is lost; it becomes
     ``REQUEST_VIEWS`` when the pair is also poorly conditioned (predicted parallax below
     ``min_parallax_deg`` or co-visibility below ``min_covisibility``): more views, not more
     optimisation, would help;
  2. ``REFINE`` when ``g >= gate_threshold`` (bundle adjustment predicted to help; by default the
     checkpoint's threshold, chosen on its validation split);
  3. ``KEEP`` otherwise;

* a fusion weight ``w = exp(-gamma u)``, 0 for pruned edges;
* the tuple's capture verdict: request more views when fewer than ``min_trusted_edges`` edges
  are KEEP or REFINE, or (with calibration) when the adaptive-capture rule
  :func:`geocond_core.experiments.capture.should_request_views` says so: the mean calibrated failure
  probability of the tuple's edges exceeds ``capture_threshold``.

Decision codes equal the ``msg_defs/EdgeReliability`` constants.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from geocond_core.control.capture import should_request_views
from geocond_core.learn.features import FEATURE_NAMES, conditioning_features, pose_encoding
from geocond_core.geometry import relative_poses
from geocond_core.learn.head import GeoCondModel
from geocond_core.prediction import Prediction

__all__ = ["KEEP", "REFINE", "PRUNE", "REQUEST_VIEWS", "DECISION_NAMES", "DecisionPolicy", "EdgeAssessment",
           "assess", "decide"]

KEEP, REFINE, PRUNE, REQUEST_VIEWS = 0, 1, 2, 3
DECISION_NAMES = ("KEEP", "REFINE", "PRUNE", "REQUEST_VIEWS")


@dataclass(frozen=True)
class DecisionPolicy:
    """Thresholds of the decisions (ROS parameters of the predictor; see the module docstring)."""

    #: None: the model's own (:attr:`GeoCondModel.gate_threshold`), see :meth:`for_model`.
    gate_threshold: float | None = None
    prune_probability: float = 0.5
    prune_uncertainty: float = float("inf")
    min_parallax_deg: float = 1.0
    min_covisibility: float = 0.2
    gamma: float = 1.0
    min_trusted_edges: int = 3
    capture_threshold: float = 0.5
    failure_threshold_deg: float = 30.0

    def __post_init__(self) -> None:
        for name in ("gate_threshold", "prune_probability"):
            v = getattr(self, name)
            if v is None and name == "gate_threshold":
                continue
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name}: must lie in [0, 1], got {v}")
        if self.gamma < 0 or self.min_trusted_edges < 0:
            raise ValueError("gamma and min_trusted_edges must be >= 0")

    def for_model(self, model: GeoCondModel) -> "DecisionPolicy":
        """This policy with ``gate_threshold`` resolved: the model's own when it is None."""
        return self if self.gate_threshold is not None else replace(self, gate_threshold=float(model.gate_threshold))


@dataclass(frozen=True, eq=False)
class EdgeAssessment:
    """Everything the predictor publishes for one tuple; arrays over the P pairs.

    ``pairs (P,2)`` frame indices into the prediction, ``frame_ids (P,2)``, ``T_ff (P,4,4)``,
    ``phi (P,7)``, ``psi (P,7)``, ``u``, ``g``, ``p_fail``, ``weight`` ``(P,)`` float64,
    ``decision (P,)`` uint8; ``request_views`` (bool) and ``set_uncertainty`` (mean u).
    """

    pairs: np.ndarray
    frame_ids: np.ndarray
    T_ff: np.ndarray
    phi: np.ndarray
    psi: np.ndarray
    u: np.ndarray
    g: np.ndarray
    p_fail: np.ndarray
    weight: np.ndarray
    decision: np.ndarray
    request_views: bool
    set_uncertainty: float

    @property
    def trusted(self) -> np.ndarray:
        """``(P,)`` bool: KEEP or REFINE."""
        return (self.decision == KEEP) | (self.decision == REFINE)

    def summary(self) -> dict[str, int]:
        """Counts per decision name."""
        return {name: int((self.decision == code).sum()) for code, name in enumerate(DECISION_NAMES)}


def decide(phi: np.ndarray, u: np.ndarray, g: np.ndarray, p_fail: np.ndarray, lost_pair: np.ndarray,
           policy: DecisionPolicy) -> np.ndarray:
    """Decision codes ``(P,)`` uint8 from features ``(P,7)``, outputs ``(P,)`` and lost flags."""
    if policy.gate_threshold is None:
        raise ValueError("policy.gate_threshold is None: resolve it with DecisionPolicy.for_model(model)")
    calibrated = np.isfinite(p_fail)
    too_uncertain = np.where(calibrated, np.nan_to_num(p_fail) >= policy.prune_probability,
                             u >= policy.prune_uncertainty) | lost_pair
    par, cov = phi[:, FEATURE_NAMES.index("parallax")], phi[:, FEATURE_NAMES.index("covisibility")]
    poorly_conditioned = (par < policy.min_parallax_deg) | (cov < policy.min_covisibility)
    out = np.full(len(u), KEEP, np.uint8)
    out[g >= policy.gate_threshold] = REFINE
    out[too_uncertain] = PRUNE
    out[too_uncertain & poorly_conditioned] = REQUEST_VIEWS
    return out


def assess(pred: Prediction, model: GeoCondModel, policy: DecisionPolicy = DecisionPolicy(),
           stride: int | None = None) -> EdgeAssessment:
    """Assess every pair of ``pred`` with ``model`` under ``policy`` (deterministic; a policy without
    a gate threshold uses the model's)."""
    policy = policy.for_model(model)
    kw = {} if stride is None else {"stride": stride}
    pairs, phi = conditioning_features(pred, **kw)
    T_ff = relative_poses(pred.extrinsics, pairs)
    psi = pose_encoding(T_ff)
    out = model.predict(phi, psi)
    u, g = out.uncertainty, out.gate
    p_fail = model.failure_probability(u) if model.calibration else np.full(len(u), np.nan)
    lost_pair = pred.lost[pairs[:, 0]] | pred.lost[pairs[:, 1]]
    decision = decide(phi, u, g, p_fail, lost_pair, policy)
    weight = np.where((decision == PRUNE) | (decision == REQUEST_VIEWS), 0.0, np.exp(-policy.gamma * u))
    trusted = int(((decision == KEEP) | (decision == REFINE)).sum())
    request = trusted < min(policy.min_trusted_edges, len(pairs))
    if model.calibration:
        request = request or should_request_views(p_fail, policy.capture_threshold)
    return EdgeAssessment(pairs=pairs, frame_ids=pred.frame_ids[pairs], T_ff=T_ff, phi=phi, psi=psi, u=u, g=g,
                          p_fail=p_fail, weight=weight, decision=decision, request_views=request,
                          set_uncertainty=float(np.mean(u)))
