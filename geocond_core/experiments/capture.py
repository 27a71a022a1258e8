"""Adaptive capture: add frames until the set's calibrated pairwise uncertainty is low enough.

Paper Sec. 4.5 and Table "control" (left). A capture sequence delivers frames one at a time;
after ``n`` frames (``n = 2 .. max_frames``) the backbone runs on the ``n``-frame tuple, the head
scores every pair, the pairwise failure probabilities ``p_ij = P(e_ij > tau)`` (Platt-calibrated,
:mod:`geocond_core.experiments.curation`) are aggregated into a *set score* (:func:`set_failure_score`,
default the mean: the expected fraction of catastrophic pairs), and capture stops as soon as
the set score is at most a threshold (:func:`should_request_views` is the negation: "request
more views"). The ROS predictor's ``CaptureRequest`` applies the same rule to each tuple.

Accuracy of a set of ``n`` frames: ``A(n)`` = AUC@``acc_tau`` (integer thresholds, percent,
:func:`geocond_core.metrics.auc`) of the pose errors of all its pairs. A set *matches* the
all-frames accuracy when ``A(n) >= (1 - slack) A(max_frames)``; ``slack = 0`` is "strict",
``slack = 0.05`` "within 5 %". The full set matches by definition.

Thresholds are conformal at the level of sequences (:func:`capture_threshold`, Learn-then-Test
with a Clopper-Pearson bound): on the calibration sequences the largest threshold is chosen
whose *stopped* sets fail to match in at most a fraction ``alpha`` (certified with probability
``1 - delta``). Sequences are split at random into calibration and held-out halves
(``n_trials`` seeded splits); held-out sequences report the mean number of frames used, the
realised match rate and the mean accuracy at stopping. The certificate is strict with few
calibration sequences (with 40 and ``alpha = 0.1``, ``delta = 0.05`` no calibration miss is
allowed), so the report adds a *plug-in* diagnostic (calibration miss rate ``<= alpha``, no
finite-sample guarantee) showing what each score could do with unlimited calibration data.

Policies: ``oracle`` (stop at the first matching prefix, uses ground truth), ``geocond``
(set score of the GeoCond probabilities), ``geocond+native`` (of their mean), ``native``
(of the Platt-scaled native-confidence probabilities), ``backbone_flag`` (of the backbone's own
signals as probabilities: a pair with a frame it flagged lost at the calibration split's failure rate
of flagged pairs, others by native confidence; :class:`~geocond_core.experiments.curation.FailureCalibration`), ``fixed`` (the smallest fixed ``N``
certified in the same way, :func:`fixed_prefix_index`) and ``all`` (``max_frames``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from geocond_core.learn.features import all_pairs, conditioning_features, pose_encoding
from geocond_core.geometry import relative_poses
from geocond_core.learn.head import GeoCondModel
from geocond_core.metrics import auc
from geocond_core.learn.teachers import gt_pose_error
from geocond_core.control.capture import AGGREGATES, capture_threshold, fixed_prefix_index, set_failure_score, stopping_index
from geocond_core.experiments.scaffold import SceneSource, render_source_scene, run_jobs

__all__ = ["POLICIES", "CaptureConfig", "CaptureSequence", "render_capture_sequence", "capture_sequence_passes", "score_capture_sequences", "evaluate_capture", "capture_experiment"]

POLICIES = ("oracle", "geocond", "geocond+native", "native", "backbone_flag", "fixed", "all")
#: the policies that stop on a set score
_SCORED = ("geocond", "geocond+native", "native", "backbone_flag")
_SEED_SALT = 7102


# --------------------------------------------------------------------------- the decision rule


# --------------------------------------------------------------------------- sequences
@dataclass(frozen=True)
class CaptureConfig(SceneSource):
    """Capture sequences and evaluation settings (stored in ``metrics.json``)."""

    n_sequences: int = 80
    max_frames: int = 8
    acc_tau: int = 30
    slacks: tuple[float, ...] = (0.0, 0.05)
    alpha: float = 0.1
    delta: float = 0.05
    aggregate: str = "mean"
    n_trials: int = 20
    cal_fraction: float = 0.5

    def __post_init__(self) -> None:
        if self.max_frames < 3:
            raise ValueError(f"max_frames: expected >= 3, got {self.max_frames}")
        if self.n_sequences < 2:
            raise ValueError(f"n_sequences: expected >= 2, got {self.n_sequences}")
        if self.aggregate not in AGGREGATES:
            raise ValueError(f"aggregate: expected one of {AGGREGATES}, got {self.aggregate!r}")
        if not 0 < self.alpha < 1 or not 0 < self.delta < 1:
            raise ValueError("alpha and delta must lie in (0, 1)")


@dataclass(frozen=True, eq=False)
class CaptureSequence:
    """Backbone passes over the prefixes ``n = 2 .. max_frames`` of one capture sequence.

    ``phi``/``psi``/``errors`` are lists over prefixes (prefix ``k`` has ``k + 2`` frames and
    ``(k + 2)(k + 1) / 2`` pairs in :func:`all_pairs` order); errors in degrees (lost: 180);
    ``lost``: per prefix, ``(P,)`` bool, the backbone flagged frame i or j lost (empty: unknown, none).
    """

    index: int
    seed: int
    phi: list[np.ndarray]
    psi: list[np.ndarray]
    errors: list[np.ndarray]
    regime: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype="U1"))
    lost: list[np.ndarray] = field(default_factory=list)


def render_capture_sequence(config: CaptureConfig, index: int):
    """Render capture sequence ``index`` (``max_frames`` frames); returns ``(sequence, seed)``."""
    return render_source_scene(config, config.max_frames, index, _SEED_SALT)


def capture_sequence_passes(config: CaptureConfig, index: int, backbone: Any | None = None) -> CaptureSequence:
    """Render sequence ``index`` and run the backbone on each prefix (features/matches shared)."""
    from geocond_core.backbones.classical import ClassicalBackbone

    backbone = backbone or ClassicalBackbone()
    seq, seed = render_capture_sequence(config, index)
    images = list(seq.images)
    feats = backbone.extract(images)
    M = {(i, j): backbone.match(feats[i], feats[j]) for i, j in all_pairs(len(images)).tolist()}
    phis, psis, errs, lost = [], [], [], []
    for n in range(2, config.max_frames + 1):
        pairs = all_pairs(n)
        res = backbone.run(images[:n], seq.K[:n], np.arange(n), features=feats[:n],
                           matches={(i, j): M[(i, j)] for i, j in pairs.tolist()})
        _, phi = conditioning_features(res.prediction, pairs)
        phis.append(phi)
        psis.append(pose_encoding(relative_poses(res.prediction.extrinsics, pairs)))
        errs.append(np.asarray(gt_pose_error(res.prediction, seq.cam_from_world[:n], pairs), np.float64))
        lost.append(res.prediction.lost[pairs].any(axis=1))
    return CaptureSequence(index, seed, phis, psis, errs, np.asarray(seq.regime), lost)


def _passes_job(args: tuple[CaptureConfig, int]) -> CaptureSequence:
    return capture_sequence_passes(*args)


def _accuracy(errors: np.ndarray, tau: int) -> float:
    e = np.where(np.isfinite(errors), errors, 180.0)
    return float(auc(e, tau))


def score_capture_sequences(sequences: Sequence[CaptureSequence], model: GeoCondModel, calibration: Any,
                            acc_tau: int = 30, aggregate: str = "mean") -> dict[str, np.ndarray]:
    """Set scores and accuracies ``(M, L)`` of every prefix of every sequence.

    Returns ``{"geocond", "geocond+native", "native", "backbone_flag"}`` set scores, ``"accuracy"`` ``A(n)``
    (percent) and ``"frames"`` ``(L,)`` = ``2 .. max_frames``.
    """
    if not sequences:
        raise ValueError("sequences: empty")
    L = len(sequences[0].errors)
    out = {k: np.zeros((len(sequences), L)) for k in (*_SCORED, "accuracy")}
    for m, sq in enumerate(sequences):
        if len(sq.errors) != L:
            raise ValueError("sequences: all must have the same number of prefixes")
        for k in range(L):
            u = model.predict(sq.phi[k], sq.psi[k]).uncertainty
            lost = sq.lost[k] if sq.lost else np.zeros(len(u), bool)
            p = calibration.probabilities(u, sq.phi[k][:, 6], lost)
            out["backbone_flag"][m, k] = set_failure_score(p["backbone_flag"], aggregate)
            out["geocond"][m, k] = set_failure_score(p["geocond"], aggregate)
            out["native"][m, k] = set_failure_score(p["native"], aggregate)
            out["geocond+native"][m, k] = set_failure_score(p["fusion"], aggregate)
            out["accuracy"][m, k] = _accuracy(sq.errors[k], acc_tau)
    out["frames"] = np.arange(2, L + 2)
    return out


# --------------------------------------------------------------------------- evaluation
def evaluate_capture(scores: Mapping[str, np.ndarray], *, slack: float = 0.0, alpha: float = 0.1,
                     delta: float = 0.05, n_trials: int = 20, cal_fraction: float = 0.5,
                     seed: int = 0, bound: str = "clopper-pearson") -> dict[str, dict[str, float]]:
    """Frames used, realised match rate and accuracy of every policy of :data:`POLICIES` (a set-score
    policy only when ``scores`` has its score).

    ``scores`` as returned by :func:`score_capture_sequences`. Means over ``n_trials`` random
    calibration / held-out splits of the sequences. ``bound`` as in :func:`capture_threshold`
    (it applies to the score policies and to the best fixed ``N``).
    """
    A = np.asarray(scores["accuracy"], np.float64)
    M, L = A.shape
    if M < 2:
        raise ValueError("need at least 2 sequences")
    frames = np.asarray(scores["frames"])
    matched = A >= (1.0 - slack) * A[:, -1:] - 1e-9
    rng = np.random.default_rng(seed)
    scored = [p for p in _SCORED if p in scores]  # a score not given is not a policy here
    policies = [p for p in POLICIES if p in scored or p not in _SCORED]
    rec: dict[str, dict[str, list[float]]] = {p: {"frames": [], "match": [], "accuracy": [], "threshold": []}
                                               for p in policies}
    rows = np.arange(M)
    for _ in range(int(n_trials)):
        n_cal = min(max(int(round(cal_fraction * M)), 1), M - 1)
        perm = rng.permutation(M)
        cal, test = perm[:n_cal], perm[n_cal:]
        stops: dict[str, tuple[np.ndarray, float]] = {}
        stops["oracle"] = (np.argmax(matched[test], axis=1), float("nan"))
        for p in scored:
            thr = capture_threshold(scores[p][cal], matched[cal], alpha, delta, bound)
            stops[p] = (stopping_index(scores[p][test], thr), thr)
        k_fixed = fixed_prefix_index(matched[cal], alpha, delta, bound)
        stops["fixed"] = (np.full(test.size, k_fixed), float(frames[k_fixed]))
        stops["all"] = (np.full(test.size, L - 1), float("nan"))
        for p, (k, thr) in stops.items():
            r = rows[: test.size]
            rec[p]["frames"].append(float(frames[k].mean()))
            rec[p]["match"].append(float(matched[test][r, k].mean()))
            rec[p]["accuracy"].append(float(A[test][r, k].mean()))
            rec[p]["threshold"].append(thr)
    out = {}
    for p in policies:
        f = np.array(rec[p]["frames"])
        out[p] = {"frames": float(f.mean()), "frames_std": float(f.std()),
                  "match_rate": float(np.mean(rec[p]["match"])), "accuracy": float(np.mean(rec[p]["accuracy"])),
                  "threshold": float(np.nanmean(rec[p]["threshold"])) if np.isfinite(rec[p]["threshold"]).any()
                  else float("nan")}
    return out


def capture_experiment(model: GeoCondModel, calibration: Any, config: CaptureConfig = CaptureConfig(), *,
                       workers: int = 1, progress: Callable[[str], None] | None = None,
                       sequences: Sequence[CaptureSequence] | None = None) -> dict[str, Any]:
    """Run the adaptive-capture experiment (module docstring); returns its metrics."""
    say = progress or (lambda _m: None)
    if sequences is None:
        jobs = [(config, k) for k in range(config.n_sequences)]
        sequences = list(run_jobs(_passes_job, jobs, workers, progress=say, what="capture sequence"))
    sc = score_capture_sequences(sequences, model, calibration, config.acc_tau, config.aggregate)
    results: dict[str, Any] = {}
    plugin: dict[str, Any] = {}
    for slack in config.slacks:
        kw = dict(slack=slack, alpha=config.alpha, delta=config.delta, n_trials=config.n_trials,
                  cal_fraction=config.cal_fraction, seed=config.seed)
        results[f"{slack:g}"] = evaluate_capture(sc, **kw)
        plugin[f"{slack:g}"] = evaluate_capture(sc, bound="plug-in", **kw)
    A = sc["accuracy"]
    return {"config": asdict(config), "model_id": model.model_id, "n_sequences": len(sequences),
            "mean_accuracy_by_frames": A.mean(axis=0).tolist(), "frames": sc["frames"].tolist(),
            "mean_set_score_by_frames": {p: sc[p].mean(axis=0).tolist() for p in _SCORED},
            "results": results, "results_plugin": plugin, "_scores": sc}


