"""Calibrated 6x6 relative-pose covariance per edge: convention, error vectors, model, calibration.

Convention (binding; ``docs/conventions.md`` "Edge covariance", ``msg_defs/msg/EdgeReliability.msg``)::

    T_true = T_est * Exp(xi),    xi = (rho, phi) in R^6, ordered (x, y, z, rx, ry, rz)

* ``T_est`` is the pose the edge recommends: the refined ``j_from_i`` when the edge is refined,
  else the feed-forward one (``T_ij = T_j inv(T_i)``, maps camera-i coordinates to camera j).
* ``Exp`` is the SE(3) exponential with the perturbation on the right, so ``phi`` is a rotation
  vector [rad] about camera-i axes (``R_true = R_est Exp(phi)``) and ``rho`` a displacement in
  camera-i axes, to first order ``rho = R_est^T (t_true - t_est)``, in the units of ``t_est``.
* The order is ROS ``geometry_msgs/PoseWithCovariance``'s (translation first). gtsam's ``Pose3``
  tangent is ``(phi, rho)`` (rotation first): permute with :func:`to_gtsam_order` before building
  ``noiseModel.Gaussian.Covariance``; ``BetweenFactorPose3(j, i, T_est)`` on world-from-camera
  poses then has exactly the error ``Log(T_est^-1 P_j^-1 P_i) = xi`` (gtsam order).

Scale is the tuple's: a feed-forward backbone (ours included) gives translations up to one scale
per tuple, and ground truth for learning exists only as a direction. So the translation error
that is measured and learned is the **direction** error, 2 dof tangent to the unit sphere at
``d = t_est / |t_est|``: ``delta = theta v`` with ``theta`` the angle between the directions and
``v`` the unit tangent towards the true one, in the tangent basis :func:`tangent_basis` (``b1``:
the camera-j "down" axis made orthogonal to ``d``; ``b2 = d x b1``). The 6x6 is built as

* ``Sigma_phi = diag(s_rx, s_ry, s_rz)`` [rad^2] (camera-i axes),
* ``Sigma_rho = |t|^2 R^T (B diag(s_b1, s_b2) B^T + scale_std^2 d d^T) R`` [world units^2],
  ``B = [b1 b2]`` in camera-j axes, ``R = R_est``; ``scale_std`` (relative length std along ``d``)
  is not learned (no ground-truth length exists per tuple): a consumer that estimates each tuple's
  scale (:mod:`geocond_core.control.fusion`) uses the direction block;
* no cross terms.

Learning: :class:`CovarianceModel` maps the conditioning features, the head's ``u`` and ``g``
and the ``refined`` flag to the five log-variances (``rx, ry, rz, b1, b2``); it is a 1-hidden-layer
tanh MLP trained with the Gaussian negative log-likelihood of the error vector
``0.5 sum_k (e_k^2 / s_k + log s_k)`` on the training split (every pair twice: feed-forward pose
with ``refined = 0`` and bundle-adjusted pose with ``refined = 1``), early-stopped on the
validation NLL. The parallax, baseline and rotation features enter as ``log1p``, so the
direction variance can grow as parallax falls. Calibration: one scale per block
(rotation, direction) from the validation split's trusted edges (KEEP / REFINE),
:func:`geocond_core.control.covariance_fit.calibration_scale` (fitting on pair tables lives in
:mod:`geocond_core.control.covariance_fit`; this module is what the nodes run).

Refined edges: bundle adjustment's variances of the refined pose, in the five variances above, times
one factor per block (:attr:`CovarianceModel.ba_scales`, :func:`~geocond_core.control.covariance_fit.fit_ba_scales` on the validation split's
trusted refined edges, the same rule), replace the learned variances where the model has ``ba_scales``
and the edge has them. Which variances is the model's :attr:`~CovarianceModel.ba_source`
(:data:`BA_SOURCES`): ``"half_sample"``, BA re-run on halves of the tuple's tracks
(:func:`geocond_core.control.half_samples.half_sample_variances`; tables: the ``ba_hs_var`` column), or
``"hessian"``, BA's own covariance for unit pixel noise
(:attr:`geocond_core.control.refine.BAResult.relative_covariance`,
:func:`geocond_core.control.ba_covariance.ba_variances`, the factor a pixel variance; ``ba_var``).

Serialisation: its own versioned JSON file (:func:`save_covariance_model`,
:func:`load_covariance_model`), by default beside the head's checkpoint
(``geocond_general.pt`` -> ``geocond_general.cov.json``, :func:`sidecar_path`); it records the
``model_id`` of the head whose ``u, g`` it was trained on, and loading it for another head fails.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from geocond_core.errors import InputError
from geocond_core.learn.features import FEATURE_NAMES
from geocond_core.geometry import quat_to_matrix, so3_log

__all__ = ["FORMAT", "FORMAT_VERSION", "BLOCKS", "CHI2_MEDIAN", "CovarianceError", "CovarianceModel",
           "UNDEFINED_DIRECTION_PARALLAX_DEG", "UNDEFINED_DIRECTION_TRANSLATION", "error_vectors", "tangent_basis",
           "assemble_covariance", "to_gtsam_order", "gtsam_permutation", "nees", "coverage", "save_covariance_model",
           "load_covariance_model", "sidecar_path", "model_inputs", "INPUT_NAMES", "valid_ba_rows",
           "uses_ba_covariance", "load_head_and_covariance", "BA_SOURCES"]

FORMAT = "geocond-covariance"
FORMAT_VERSION = 1
#: log-variance outputs, in order: rotation about camera-i x, y, z; direction tangents b1, b2
OUTPUT_NAMES = ("rot_x", "rot_y", "rot_z", "dir_b1", "dir_b2")
#: the two calibrated blocks and their output columns
BLOCKS: Mapping[str, tuple[int, ...]] = {"rotation": (0, 1, 2), "direction": (3, 4)}
#: medians of chi2(3) and chi2(2)
CHI2_MEDIAN: Mapping[str, float] = {"rotation": 2.365973884375338, "direction": 1.3862943611198906}
#: model inputs: the conditioning features (some log1p-transformed), u, g, refined flag
INPUT_NAMES: tuple[str, ...] = tuple(FEATURE_NAMES) + ("u", "g", "refined")
_LOG1P = ("parallax", "baseline", "rel_rotation", "head_corr_rot", "head_corr_trans")
#: the bundle adjustment variances a model's ``ba_scales`` can apply to, and the table column of each:
#: BA's Hessian for unit pixel noise (:mod:`geocond_core.control.ba_covariance`), the half-sample
#: variances (:func:`geocond_core.control.half_samples.half_sample_variances`)
BA_SOURCES: Mapping[str, str] = {"hessian": "ba_var", "half_sample": "ba_hs_var"}

#: a pair whose ground-truth parallax (the table's ``gt_parallax``, deg) is below this has coinciding camera
#: centres, a pure rotation up to round-off (rendered "mixed" trajectories have such segments; a real
#: baseline's parallax is orders of magnitude above): its translation direction is undefined, its errors NaN
UNDEFINED_DIRECTION_PARALLAX_DEG = 1e-6
#: the same for a ground-truth relative pose itself: a translation shorter than this (its units) has no direction
UNDEFINED_DIRECTION_TRANSLATION = 1e-9
#: ROS (x, y, z, rx, ry, rz) -> gtsam Pose3 tangent (rx, ry, rz, x, y, z)
gtsam_permutation = np.array([3, 4, 5, 0, 1, 2])


class CovarianceError(InputError):
    """A covariance model file or input that is wrong (the message names what)."""


def valid_ba_rows(ba: np.ndarray) -> np.ndarray:
    """``(P,)`` bool: the rows of bundle adjustment's variances ``ba (P, 5)`` that are usable (all finite, > 0)."""
    b = np.asarray(ba, np.float64)
    return np.isfinite(b).all(1) & (b > 0).all(1)


def uses_ba_covariance(covariance_model: Any) -> str | None:
    """The bundle adjustment variances ``covariance_model`` (a :class:`CovarianceModel` or None) publishes for
    refined edges (its :attr:`~CovarianceModel.ba_source`, one of :data:`BA_SOURCES`) when it has
    ``ba_scales``, else None: the caller asks BA for them
    (:func:`geocond_core.control.refine.refine_edges`'s ``covariance``)."""
    if getattr(covariance_model, "ba_scales", None) is None:
        return None
    return str(getattr(covariance_model, "ba_source", "hessian"))


# --------------------------------------------------------------------------- geometry
def tangent_basis(d: np.ndarray) -> np.ndarray:
    """Orthonormal tangent basis ``(*, 3, 2)`` of the unit sphere at unit vectors ``d (*, 3)``.

    ``b1`` is the camera "down" axis ``(0, 1, 0)`` made orthogonal to ``d`` (the x axis where
    ``|d_y| > 0.9``), ``b2 = d x b1``; a zero ``d`` gets the basis of ``(0, 0, 1)``.
    """
    d = np.asarray(d, np.float64)
    n = np.linalg.norm(d, axis=-1, keepdims=True)
    d = np.where(n > 0, d / np.where(n > 0, n, 1.0), np.array([0.0, 0.0, 1.0]))
    ref = np.where(np.abs(d[..., 1:2]) > 0.9, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    b1 = ref - np.sum(ref * d, axis=-1, keepdims=True) * d
    b1 /= np.linalg.norm(b1, axis=-1, keepdims=True)
    b2 = np.cross(d, b1)
    return np.stack([b1, b2], axis=-1)


def _split_pose(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    T = np.asarray(T, np.float64)
    if T.shape[-2:] == (4, 4):
        return T[..., :3, :3], T[..., :3, 3]
    if T.shape[-1] == 7:  # pose encoding psi = (q xyzw, unit t)
        return quat_to_matrix(T[..., :4]), T[..., 4:]
    raise CovarianceError(f"pose: expected (*, 4, 4) transforms or (*, 7) pose encodings, got {T.shape}")


def error_vectors(T_est: np.ndarray, T_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The measurable error of ``T_true = T_est Exp(xi)``: rotation ``phi (P, 3)`` and direction ``delta (P, 2)``.

    ``T_est``, ``T_true``: ``(P, 4, 4)`` ``j_from_i`` transforms or ``(P, 7)`` pose encodings
    (only translation directions are used). ``phi = Log(R_est^T R_true)`` [rad, camera-i axes];
    ``delta``: the tangent vector at ``d_est`` towards ``d_true`` (length = angle between them,
    rad) in :func:`tangent_basis` coordinates. A zero translation gives ``delta = 0``.
    """
    R_e, t_e = _split_pose(T_est)
    R_g, t_g = _split_pose(T_true)
    phi = so3_log(np.swapaxes(R_e, -1, -2) @ R_g)
    d_e = t_e / np.maximum(np.linalg.norm(t_e, axis=-1, keepdims=True), 1e-300)
    d_g = t_g / np.maximum(np.linalg.norm(t_g, axis=-1, keepdims=True), 1e-300)
    c = np.clip(np.sum(d_e * d_g, axis=-1), -1.0, 1.0)
    theta = np.arccos(c)
    v = d_g - c[..., None] * d_e
    nv = np.linalg.norm(v, axis=-1, keepdims=True)
    # antipodal directions: any tangent is as good; take b1
    B = tangent_basis(d_e)
    v = np.where(nv > 1e-12, v / np.maximum(nv, 1e-300), B[..., :, 0])
    delta = theta[..., None] * np.einsum("...k,...kc->...c", v, B)
    zero = (np.linalg.norm(t_e, axis=-1) == 0) | (np.linalg.norm(t_g, axis=-1) == 0)
    delta[zero] = 0.0
    return phi, delta


def assemble_covariance(variances: np.ndarray, T_est: np.ndarray, scale_std: float = 1.0) -> np.ndarray:
    """6x6 covariances ``(P, 6, 6)`` in ROS order from the five variances ``(P, 5)`` (see module docstring).

    ``T_est (P, 4, 4)``: the recommended ``j_from_i``; ``|t|`` scales the translation block.
    """
    var = np.asarray(variances, np.float64)
    T = np.asarray(T_est, np.float64)
    if var.ndim != 2 or var.shape[1] != 5:
        raise CovarianceError(f"variances: expected (P, 5), got {var.shape}")
    if T.shape != (len(var), 4, 4):
        raise CovarianceError(f"T_est: expected ({len(var)}, 4, 4), got {T.shape}")
    R, t = T[:, :3, :3], T[:, :3, 3]
    n = np.linalg.norm(t, axis=1)
    d = t / np.where(n > 0, n, 1.0)[:, None]
    B = tangent_basis(d)
    S_j = np.einsum("pkc,pc,plc->pkl", B, var[:, 3:5], B) + (scale_std**2) * np.einsum("pk,pl->pkl", d, d)
    S_i = np.swapaxes(R, 1, 2) @ S_j @ R
    cov = np.zeros((len(var), 6, 6))
    cov[:, :3, :3] = (n**2)[:, None, None] * S_i
    cov[:, [3, 4, 5], [3, 4, 5]] = var[:, :3]
    # a zero translation (pure rotation) still needs a positive-definite block
    tiny = n == 0
    cov[tiny, :3, :3] = np.eye(3) * 1e-12
    return cov


def to_gtsam_order(cov: np.ndarray) -> np.ndarray:
    """ROS-order ``(*, 6, 6)`` (or ``(*, 36)``) covariance -> gtsam Pose3 tangent order ``(*, 6, 6)``."""
    c = np.asarray(cov, np.float64)
    if c.shape[-1] == 36:
        c = c.reshape(c.shape[:-1] + (6, 6))
    p = gtsam_permutation
    return c[..., p[:, None], p[None, :]]


def nees(err: np.ndarray, var: np.ndarray) -> np.ndarray:
    """NEES ``sum_k err_k^2 / var_k`` of diagonal-covariance errors ``(P, D)``."""
    return np.sum(np.asarray(err) ** 2 / np.asarray(var), axis=-1)


def coverage(nees_values: np.ndarray, dof: int, levels: Sequence[float]) -> np.ndarray:
    """Fraction of ``nees_values`` inside the chi2(dof) ellipsoid of each probability in ``levels``."""
    from scipy.stats import chi2

    q = chi2.ppf(np.asarray(levels, np.float64), dof)
    v = np.asarray(nees_values)
    return np.array([float(np.mean(v <= x)) if len(v) else float("nan") for x in q])


# --------------------------------------------------------------------------- model
def model_inputs(phi: np.ndarray, u: np.ndarray, g: np.ndarray, refined: np.ndarray) -> np.ndarray:
    """Raw model inputs ``(P, 10)`` in :data:`INPUT_NAMES` order (``log1p`` on angle/ratio features)."""
    phi = np.asarray(phi, np.float64)
    if phi.ndim != 2 or phi.shape[1] != len(FEATURE_NAMES):
        raise CovarianceError(f"phi: expected (P, {len(FEATURE_NAMES)}), got {phi.shape}")
    x = phi.copy()
    for name in _LOG1P:
        k = FEATURE_NAMES.index(name)
        x[:, k] = np.log1p(np.maximum(x[:, k], 0.0))
    P = len(phi)
    cols = [np.broadcast_to(np.asarray(a, np.float64), (P,)) for a in (u, g, refined)]
    out = np.column_stack([x, *cols])
    if not np.isfinite(out).all():
        raise CovarianceError("covariance model inputs: non-finite features, u, g or refined flag")
    return out


@dataclass(frozen=True, eq=False)
class CovarianceModel:
    """The learned covariance model (numpy inference; see the module docstring).

    ``mean``/``std (10,)`` input standardisation, ``W1 (H, 10)``, ``b1 (H,)``, ``W2 (5, H)``,
    ``b2 (5,)``, ``scales``: calibration factor per block, ``scale_std``: relative length std,
    ``head_model_id``: the head whose outputs it reads; ``data``: provenance and metrics;
    ``ba_scales``: per block, the factor on the bundle adjustment variances ``ba_source`` names
    (:data:`BA_SOURCES`: ``"hessian"``, BA's own for unit pixel noise,
    :func:`geocond_core.control.ba_covariance.ba_variances`, the factor a pixel variance; ``"half_sample"``,
    :func:`geocond_core.control.half_samples.half_sample_variances`), used for refined edges that have them
    (None: the MLP for all).
    """

    mean: np.ndarray
    std: np.ndarray
    W1: np.ndarray
    b1: np.ndarray
    W2: np.ndarray
    b2: np.ndarray
    scales: Mapping[str, float] = field(default_factory=lambda: {"rotation": 1.0, "direction": 1.0})
    scale_std: float = 1.0
    head_model_id: str = ""
    data: Mapping[str, Any] = field(default_factory=dict)
    min_log_var: float = math.log(1e-10)
    max_log_var: float = math.log(10.0)
    ba_scales: Mapping[str, float] | None = None
    ba_source: str = "hessian"

    def raw_log_variances(self, x: np.ndarray) -> np.ndarray:
        """Uncalibrated log-variances ``(P, 5)`` of raw inputs ``x (P, 10)``."""
        z = (x - self.mean) / self.std
        h = np.tanh(z @ self.W1.T + self.b1)
        return np.clip(h @ self.W2.T + self.b2, self.min_log_var, self.max_log_var)

    def variances(self, phi: np.ndarray, u: np.ndarray, g: np.ndarray, refined: np.ndarray,
                  calibrated: bool = True, ba: np.ndarray | None = None) -> np.ndarray:
        """Variances ``(P, 5)`` [rad^2]: ``rx, ry, rz`` (camera-i axes), direction ``b1, b2``.

        ``ba (P, 5)``: the bundle adjustment variances (:attr:`ba_source`) of the refined poses (NaN rows
        elsewhere); with :attr:`ba_scales` (and ``calibrated``) the refined rows that have them get
        ``ba * ba_scales`` instead of the MLP's.
        """
        return self.input_variances(model_inputs(phi, u, g, refined), calibrated, ba)

    def input_variances(self, x: np.ndarray, calibrated: bool = True, ba: np.ndarray | None = None) -> np.ndarray:
        """:meth:`variances` of raw inputs ``x (P, 10)`` (:func:`model_inputs`; the last column is ``refined``)."""
        var = np.exp(self.raw_log_variances(x))
        if calibrated:
            for block, cols in BLOCKS.items():
                var[:, list(cols)] *= float(self.scales[block])
            use = self.uses_ba(ba, x[:, -1])
            if use.any():
                b = np.asarray(ba, np.float64)
                for block, cols in BLOCKS.items():
                    var[np.ix_(use, list(cols))] = b[np.ix_(use, list(cols))] * float(self.ba_scales[block])
        return var

    def uses_ba(self, ba: np.ndarray | None, refined: np.ndarray) -> np.ndarray:
        """``(P,)`` bool: the rows whose variances come from bundle adjustment (see :meth:`variances`)."""
        P = len(np.atleast_1d(refined))
        if ba is None or self.ba_scales is None:
            return np.zeros(P, bool)
        b = np.asarray(ba, np.float64)
        if b.shape != (P, 5):
            raise CovarianceError(f"ba: expected ({P}, 5) variances, got {b.shape}")
        return (np.asarray(refined) > 0.5) & valid_ba_rows(b)

    def covariance(self, phi: np.ndarray, u: np.ndarray, g: np.ndarray, refined: np.ndarray,
                   T_est: np.ndarray, ba: np.ndarray | None = None) -> np.ndarray:
        """Calibrated 6x6 covariances ``(P, 6, 6)``, ROS order, of the recommended poses ``T_est (P,4,4)``
        (``ba``: see :meth:`variances`)."""
        return assemble_covariance(self.variances(phi, u, g, refined, ba=ba), T_est, self.scale_std)

    def check_head(self, head_model_id: str) -> None:
        """Raise :class:`CovarianceError` when this model was trained on another head's outputs."""
        if self.head_model_id and head_model_id != self.head_model_id:
            raise CovarianceError(f"covariance model was fitted on head {self.head_model_id}, "
                                  f"not on the loaded head {head_model_id}: refit it (geocond covariance fit)")


def sidecar_path(checkpoint: str | Path) -> Path:
    """The covariance model file beside a head checkpoint: ``X.pt`` -> ``X.cov.json``."""
    p = Path(checkpoint)
    return p.with_name(p.stem + ".cov.json")


def save_covariance_model(model: CovarianceModel, path: str | Path) -> Path:
    """Write ``model`` as versioned JSON (atomically)."""
    path = Path(path)
    payload = {"format": FORMAT, "format_version": FORMAT_VERSION, "input_names": list(INPUT_NAMES),
               "output_names": list(OUTPUT_NAMES), "mean": model.mean.tolist(), "std": model.std.tolist(),
               "W1": model.W1.tolist(), "b1": model.b1.tolist(), "W2": model.W2.tolist(), "b2": model.b2.tolist(),
               "scales": dict(model.scales), "scale_std": model.scale_std, "head_model_id": model.head_model_id,
               "min_log_var": model.min_log_var, "max_log_var": model.max_log_var, "data": dict(model.data),
               "ba_scales": dict(model.ba_scales) if model.ba_scales is not None else None,
               "ba_source": model.ba_source}
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(payload, indent=1) + "\n")
    tmp.replace(path)
    return path


def load_covariance_model(path: str | Path, head_model_id: str | None = None) -> CovarianceModel:
    """Read and validate a covariance model file; with ``head_model_id``, check it belongs to that head."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except FileNotFoundError:
        raise CovarianceError(f"{path}: no such covariance model file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CovarianceError(f"{path}: not a covariance model (corrupt JSON: {exc})") from exc
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        raise CovarianceError(f"{path}: not a covariance model (format {d.get('format') if isinstance(d, dict) else None!r})")
    if d.get("format_version") != FORMAT_VERSION:
        raise CovarianceError(f"{path}: format_version {d.get('format_version')!r}, this code reads {FORMAT_VERSION}")
    if d.get("input_names") != list(INPUT_NAMES):
        raise CovarianceError(f"{path}: input_names {d.get('input_names')} differ from this code's {list(INPUT_NAMES)}")
    if d.get("output_names") != list(OUTPUT_NAMES):
        raise CovarianceError(f"{path}: output_names {d.get('output_names')} differ from {list(OUTPUT_NAMES)}")
    try:
        arr = {k: np.asarray(d[k], np.float64) for k in ("mean", "std", "W1", "b1", "W2", "b2")}
        scales = {b: float(d["scales"][b]) for b in BLOCKS}
        scale_std = float(d["scale_std"])
        ba_scales = None if d.get("ba_scales") is None else {b: float(d["ba_scales"][b]) for b in BLOCKS}
        ba_source = str(d.get("ba_source", "hessian"))  # files before the half-sample variances: hessian
    except (KeyError, TypeError, ValueError) as exc:
        raise CovarianceError(f"{path}: missing or malformed field ({type(exc).__name__}: {exc})") from exc
    n_in, H = len(INPUT_NAMES), len(arr["b1"])
    want = {"mean": (n_in,), "std": (n_in,), "W1": (H, n_in), "b1": (H,), "W2": (5, H), "b2": (5,)}
    for k, shape in want.items():
        if arr[k].shape != shape:
            raise CovarianceError(f"{path}: {k} has shape {arr[k].shape}, expected {shape}")
        if not np.isfinite(arr[k]).all():
            raise CovarianceError(f"{path}: {k} has non-finite values")
    if (arr["std"] <= 0).any():
        raise CovarianceError(f"{path}: std must be > 0")
    if not all(math.isfinite(s) and s > 0 for s in scales.values()) or not (math.isfinite(scale_std) and scale_std > 0):
        raise CovarianceError(f"{path}: scales {scales} and scale_std {scale_std} must be finite and > 0")
    if ba_scales is not None and not all(math.isfinite(s) and s > 0 for s in ba_scales.values()):
        raise CovarianceError(f"{path}: ba_scales {ba_scales} must be finite and > 0")
    if ba_source not in BA_SOURCES:
        raise CovarianceError(f"{path}: ba_source {ba_source!r}, expected one of {list(BA_SOURCES)}")
    model = CovarianceModel(scales=scales, scale_std=scale_std, head_model_id=str(d.get("head_model_id", "")),
                            data=dict(d.get("data", {})), min_log_var=float(d.get("min_log_var", math.log(1e-10))),
                            max_log_var=float(d.get("max_log_var", math.log(10.0))), ba_scales=ba_scales,
                            ba_source=ba_source, **arr)
    if head_model_id is not None:
        model.check_head(head_model_id)
    return model


def load_head_and_covariance(checkpoint: str | Path, covariance: str | Path | None = None) -> tuple[Any, CovarianceModel]:
    """The GeoCond head of ``checkpoint`` and the covariance model fitted on it: ``covariance``, or the
    file beside the checkpoint (:func:`sidecar_path`); :class:`CovarianceError` when it is missing or
    belongs to another head."""
    from geocond_core.learn.head import load_checkpoint

    head = load_checkpoint(checkpoint)
    return head, load_covariance_model(covariance or sidecar_path(checkpoint), head.model_id)
