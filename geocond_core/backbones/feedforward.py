"""Shared helpers of the feed-forward backbone adapters (private to :mod:`geocond_core.backbones`).

Everything here converts *model outputs* (torch tensors of any float dtype -- float32, float16,
bfloat16 -- or numpy arrays, with or without a batch dimension) into the binding conventions
of :class:`~geocond_core.prediction.Prediction`:

* extrinsics camera-from-world (world-to-camera) 4x4, OpenCV axes, float64;
* intrinsics 3x3 pinhole in pixels of the depth grid, pixel ``(row r, col c)`` at image
  coordinates ``(u, v) = (c, r)`` (pixel centres on integers, as in :mod:`geocond_core.geometry`);
* z-depth, confidence normalised to [0, 1].

Confidence normalisations (one definition for every adapter):

* ``conf_from_expp1``: models whose confidence is ``c = 1 + exp(x) >= 1`` (VGGT ``depth_conf``,
  DUSt3R / MASt3R / CUT3R ``conf``, MapAnything ``conf``) map to ``1 - 1 / c``. This is exactly
  ``sigmoid(x)`` of the head's raw logit ``x`` (since ``1 - 1/(1 + e^x) = e^x / (1 + e^x)``), so
  it is monotone, equals 0 at the floor ``c = 1``, 1/2 at ``c = 2`` and tends to 1.
* ``conf_from_logits``: models that output the raw logit (pi3 ``conf``) map to ``sigmoid(x)``
  -- the *same* scale as above, so normalised confidences are comparable across models.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from geocond_core.geometry import invert_se3, make_se3, project_to_so3, quat_to_matrix
from geocond_core.errors import GeoCondError
from geocond_core.prediction import Prediction, PredictionError

__all__ = [
    "BackboneUnavailableError",
    "ORTHONORMAL_INPUT_TOL",
    "to_numpy",
    "stack_views",
    "take_batch",
    "conf_from_expp1",
    "conf_from_logits",
    "quat_to_rotation",
    "rigid_from_matrices",
    "intrinsics_from_pointmap",
    "focal_from_pointmap",
    "build_prediction",
    "LocalCheckpointRunner",
    "validate_images",
]

ORTHONORMAL_INPUT_TOL: float = 0.05
"""Largest ``||R^T R - I||_F`` accepted for a rotation block given by a model as a matrix
(before it is projected onto SO(3)); bfloat16 rounding stays well below it, a wrong field or
a scaled matrix does not."""


class BackboneUnavailableError(GeoCondError, RuntimeError):
    """A backbone cannot be built here: optional package or local weights missing, or the model
    is adapter-only (its outputs must be converted with its ``prediction_from_*`` function)."""


# --------------------------------------------------------------------------- array intake
def to_numpy(value: Any, name: str, dtype: Any = np.float64) -> np.ndarray:
    """``value`` (torch tensor of any dtype incl. bfloat16, numpy array, nested lists) -> numpy.

    Torch tensors are detached and moved to the CPU; floating tensors are widened to float64
    *in torch* (numpy has no bfloat16). Raises :class:`PredictionError` naming ``name``.
    """
    if value is None:
        raise PredictionError(f"{name}: missing")
    if hasattr(value, "detach") and hasattr(value, "cpu") and hasattr(value, "numpy"):
        t = value.detach().cpu()
        if t.is_floating_point():
            t = t.double()
        arr = t.numpy()
    else:
        arr = np.asarray(value)
    if arr.dtype == object:
        raise PredictionError(f"{name}: expected a numeric array, got ragged/object data")
    try:
        return np.asarray(arr, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise PredictionError(f"{name}: cannot convert to {np.dtype(dtype).name} ({exc})") from exc


def stack_views(values: Any, name: str, dtype: Any = np.float64) -> np.ndarray:
    """A list/tuple of per-view arrays (e.g. DUSt3R ``get_depthmaps()``) or one array -> stacked."""
    if isinstance(values, (list, tuple)):
        if not values:
            raise PredictionError(f"{name}: empty list")
        arrs = [to_numpy(v, f"{name}[{k}]", dtype) for k, v in enumerate(values)]
        shapes = {a.shape for a in arrs}
        if len(shapes) != 1:
            raise PredictionError(f"{name}: views have different shapes {sorted(shapes)}")
        return np.stack(arrs)
    return to_numpy(values, name, dtype)


def take_batch(arr: np.ndarray, name: str, core_ndim: int, batch_index: int | None) -> np.ndarray:
    """Strip an optional leading batch axis: ``(B, *core)`` -> ``core`` (element ``batch_index``).

    ``arr`` with ``core_ndim`` dims is returned unchanged. A batch of ``B > 1`` needs an explicit
    ``batch_index``; ``B == 1`` defaults to element 0.
    """
    if arr.ndim == core_ndim:
        return arr
    if arr.ndim != core_ndim + 1:
        raise PredictionError(
            f"{name}: expected {core_ndim} dims (or {core_ndim + 1} with a batch axis), got shape {arr.shape}"
        )
    B = arr.shape[0]
    if batch_index is None:
        if B != 1:
            raise PredictionError(f"{name}: batch of B = {B} outputs; pass batch_index to choose one")
        batch_index = 0
    if not -B <= int(batch_index) < B:
        raise PredictionError(f"{name}: batch_index {batch_index} out of range for B = {B}")
    return arr[int(batch_index)]


# --------------------------------------------------------------------------- confidence
def conf_from_expp1(conf: np.ndarray) -> np.ndarray:
    """Native confidence ``c = 1 + exp(x) >= 1`` -> ``1 - 1/c = sigmoid(x)`` in [0, 1] (float32).

    Values below 1 (rounding) map to 0, ``+inf`` to 1, NaN to 0.
    """
    c = np.asarray(conf, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = 1.0 - 1.0 / np.maximum(c, 1.0)
    out = np.where(np.isnan(c), 0.0, np.where(c == np.inf, 1.0, out))
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def conf_from_logits(logits: np.ndarray) -> np.ndarray:
    """Raw confidence logits ``x`` -> ``sigmoid(x)`` in [0, 1] (float32; stable ``tanh`` form)."""
    x = np.asarray(logits, dtype=np.float64)
    out = 0.5 * (1.0 + np.tanh(0.5 * np.where(np.isnan(x), -np.inf, x)))
    return np.clip(out, 0.0, 1.0).astype(np.float32)


# --------------------------------------------------------------------------- rotations / poses
def quat_to_rotation(q: np.ndarray, order: str = "xyzw") -> tuple[np.ndarray, np.ndarray]:
    """Possibly unnormalised quaternions ``(*, 4)`` -> rotations ``(*, 3, 3)`` and a bad mask ``(*)``.

    ``order`` is ``"xyzw"`` (scalar last: VGGT, MapAnything, ROS) or ``"wxyz"`` (scalar first:
    CUT3R / PyTorch3D). The quaternion is normalised (``R(q) = R(q / |q|)``, the same matrix as
    PyTorch3D's ``2 / |q|^2`` form); non-finite or zero quaternions are flagged and replaced by
    the identity.
    """
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1:] != (4,):
        raise PredictionError(f"quaternion: expected shape (*, 4), got {q.shape}")
    if order == "wxyz":
        q = q[..., [1, 2, 3, 0]]
    elif order != "xyzw":
        raise ValueError(f"order: expected 'xyzw' or 'wxyz', got {order!r}")
    n = np.linalg.norm(q, axis=-1)
    bad = ~np.isfinite(n) | (n <= 1e-12)
    q = np.where(bad[..., None], np.array([0.0, 0.0, 0.0, 1.0]), q)
    return quat_to_matrix(q), bad


def rigid_from_matrices(
    T: np.ndarray, name: str, *, camera_to_world: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Model pose matrices ``(*, S, 3|4, 4)`` -> camera-from-world ``(*, S, 4, 4)`` and bad mask ``(S,)``.

    The rotation block is checked (``det > 0``, ``||R^T R - I||_F <= ORTHONORMAL_INPUT_TOL``) and
    projected onto SO(3) (SVD; a no-op up to rounding for an orthonormal input, a repair of
    float16/bfloat16 rounding otherwise). ``camera_to_world=True`` inverts the transform.
    Frames with non-finite entries (in any leading slice) are flagged and set to the identity.
    """
    T = np.asarray(T, dtype=np.float64)
    if T.ndim < 3 or T.shape[-2:] not in ((3, 4), (4, 4)):
        raise PredictionError(f"{name}: expected shape (*, S, 4, 4) or (*, S, 3, 4), got {T.shape}")
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    finite = np.isfinite(R).all(axis=(-2, -1)) & np.isfinite(t).all(axis=-1)
    bad = ~finite.reshape(-1, T.shape[-3]).all(axis=0)
    R = np.where(finite[..., None, None], R, np.eye(3))
    t = np.where(finite[..., None], t, 0.0)
    dev = np.linalg.norm(np.swapaxes(R, -1, -2) @ R - np.eye(3), axis=(-2, -1))
    det = np.linalg.det(R)
    worst = np.argmax(np.where(finite, np.maximum(dev, -det), -np.inf).reshape(-1))
    k = np.unravel_index(worst, dev.shape)
    if finite[k] and (det[k] <= 0 or dev[k] > ORTHONORMAL_INPUT_TOL):
        raise PredictionError(
            f"{name}[frame {int(k[-1])}]: rotation block is not a rotation "
            f"(||R^T R - I||_F = {dev[k]:.3g}, det = {det[k]:.3g}); wrong field or convention?"
        )
    E = make_se3(project_to_so3(R), t)
    if camera_to_world:
        E = invert_se3(E)
    E[..., bad, :, :] = np.eye(4)
    return E, bad


# --------------------------------------------------------------------------- intrinsics
def _pp_array(principal_point: Any, S: int, H: int, W: int) -> np.ndarray | None:
    if isinstance(principal_point, str):
        if principal_point == "centre":
            return np.broadcast_to(np.array([(W - 1) / 2.0, (H - 1) / 2.0]), (S, 2)).copy()
        if principal_point == "estimate":
            return None
        raise ValueError(f"principal_point: expected 'centre', 'estimate' or an array, got {principal_point!r}")
    pp = np.asarray(principal_point, dtype=np.float64)
    if pp.shape == (2,):
        pp = np.broadcast_to(pp, (S, 2)).copy()
    if pp.shape != (S, 2) or not np.isfinite(pp).all():
        raise ValueError(f"principal_point: expected finite (2,) or ({S}, 2) (cx, cy), got {pp.shape}")
    return pp


def intrinsics_from_pointmap(
    points: np.ndarray,
    valid: np.ndarray | None = None,
    principal_point: Any = "centre",
    method: str = "weiszfeld",
    iterations: int = 10,
) -> np.ndarray:
    """Pinhole intrinsics ``(S, 3, 3)`` from camera-frame point maps ``(S, H, W, 3)``.

    For models that predict per-pixel camera-frame points but no intrinsics (pi3, CUT3R; also
    MapAnything rays). Pixel ``(r, c)`` is at ``(u, v) = (c, r)``; ``(x, y) = (X/Z, Y/Z)``.

    * ``principal_point="centre"`` (default): ``(cx, cy) = ((W - 1) / 2, (H - 1) / 2)``, the
      image centre in the pixel-centres-on-integers convention; one focal ``f`` (square pixels)
      minimising ``sum |(u - cx, v - cy) - f (x, y)|`` -- ``method="l2"`` closed form
      ``f = sum((u-cx) x + (v-cy) y) / sum(x^2 + y^2)``, ``method="weiszfeld"`` the robust L1
      version by iteratively re-weighted least squares started from it (as DUSt3R's
      ``estimate_focal_knowing_depth``, ``dust3r/post_process.py``, minus its focal clipping).
      An explicit ``(2,)`` / ``(S, 2)`` array fixes ``(cx, cy)`` instead.
    * ``principal_point="estimate"``: per-axis linear least squares ``u = cx + fx x``,
      ``v = cy + fy y`` (as MapAnything's ``recover_pinhole_intrinsics_from_ray_directions``);
      ``method`` is ignored.

    Pixels used: ``valid`` (default all) with finite points and ``Z > 0``. Frames with fewer than
    two usable pixels get NaN intrinsics (the adapters mark them lost). Exact for noise-free
    pinhole point maps.
    """
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 4 or P.shape[-1] != 3:
        raise PredictionError(f"points: expected shape (S, H, W, 3), got {P.shape}")
    S, H, W, _ = P.shape
    if method not in ("l2", "weiszfeld"):
        raise ValueError(f"method: expected 'l2' or 'weiszfeld', got {method!r}")
    m = np.ones((S, H, W), bool) if valid is None else np.asarray(valid, bool)
    if m.shape != (S, H, W):
        raise PredictionError(f"valid: expected shape {(S, H, W)}, got {m.shape}")
    Z = P[..., 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        m = m & np.isfinite(P).all(axis=-1) & (Z > 1e-12)
        x = np.where(m, P[..., 0] / np.where(m, Z, 1.0), 0.0)
        y = np.where(m, P[..., 1] / np.where(m, Z, 1.0), 0.0)
    u = np.broadcast_to(np.arange(W, dtype=np.float64)[None, None, :], (S, H, W))
    v = np.broadcast_to(np.arange(H, dtype=np.float64)[None, :, None], (S, H, W))
    n = m.reshape(S, -1).sum(axis=1)
    K = np.full((S, 3, 3), np.nan)
    K[:, 0, 1] = K[:, 1, 0] = K[:, 2, 0] = K[:, 2, 1] = 0.0
    K[:, 2, 2] = 1.0
    pp = _pp_array(principal_point, S, H, W)
    w_m = m.astype(np.float64)
    if pp is None:  # per-axis least squares: [1, x] [cx, fx]^T = u
        for axis, (a, obs) in enumerate(((x, u), (y, v))):
            s0 = w_m.sum(axis=(1, 2))
            s1 = (w_m * a).sum(axis=(1, 2))
            s2 = (w_m * a * a).sum(axis=(1, 2))
            b0 = (w_m * obs).sum(axis=(1, 2))
            b1 = (w_m * a * obs).sum(axis=(1, 2))
            det = s0 * s2 - s1 * s1
            ok = (n >= 2) & (np.abs(det) > 1e-18 * np.maximum(s0 * s2, 1e-300))
            with np.errstate(invalid="ignore", divide="ignore"):
                f = np.where(ok, (s0 * b1 - s1 * b0) / np.where(ok, det, 1.0), np.nan)
                c = np.where(ok, (s2 * b0 - s1 * b1) / np.where(ok, det, 1.0), np.nan)
            K[:, axis, axis] = f
            K[:, axis, 2] = c
        return K
    du = u - pp[:, 0, None, None]
    dv = v - pp[:, 1, None, None]
    dot_xp = w_m * (x * du + y * dv)
    dot_xx = w_m * (x * x + y * y)
    num, den = dot_xp.sum(axis=(1, 2)), dot_xx.sum(axis=(1, 2))
    ok = (n >= 2) & (den > 0)
    f = np.where(ok, num / np.where(ok, den, 1.0), np.nan)
    if method == "weiszfeld":
        for _ in range(int(iterations)):
            fe = np.where(ok, f, 0.0)[:, None, None]
            dis = np.hypot(du - fe * x, dv - fe * y)
            wgt = w_m / np.maximum(dis, 1e-8)
            den_w = (wgt * (x * x + y * y)).sum(axis=(1, 2))
            ok = ok & (den_w > 0)
            f = np.where(ok, (wgt * (x * du + y * dv)).sum(axis=(1, 2)) / np.where(ok, den_w, 1.0), np.nan)
    K[:, 0, 0] = K[:, 1, 1] = f
    K[:, 0, 2] = pp[:, 0]
    K[:, 1, 2] = pp[:, 1]
    return K


def focal_from_pointmap(
    points: np.ndarray,
    valid: np.ndarray | None = None,
    principal_point: Any = "centre",
    method: str = "weiszfeld",
) -> np.ndarray:
    """Focal length ``(S,)`` (square pixels) from camera-frame point maps ``(S, H, W, 3)``.

    See :func:`intrinsics_from_pointmap` (``principal_point`` must be ``"centre"`` or an array).
    """
    if isinstance(principal_point, str) and principal_point == "estimate":
        raise ValueError("focal_from_pointmap: principal_point='estimate' gives fx != fy; use intrinsics_from_pointmap")
    return intrinsics_from_pointmap(points, valid, principal_point, method)[:, 0, 0]


# --------------------------------------------------------------------------- assembly
def build_prediction(
    iterations: np.ndarray,
    intrinsics: np.ndarray,
    depth: np.ndarray,
    confidence: np.ndarray | None,
    *,
    valid: np.ndarray | None = None,
    lost: np.ndarray | None = None,
    frame_ids: Any = None,
    backbone: str,
    pair_stats: Mapping[str, Any] | None = None,
) -> Prediction:
    """Assemble a validated :class:`Prediction` from converted arrays.

    Args:
        iterations: ``(L, S, 4, 4)`` camera-from-world poses first..last (last = extrinsics).
        intrinsics: ``(S, 3, 3)`` in pixels of the depth grid.
        depth: ``(S, H, W)`` z-depth; confidence: ``(S, H, W)`` in [0, 1] (None: ones).
        valid: optional ``(S, H, W)`` mask, AND-ed with ``isfinite(depth) & depth > 0``.
        lost: optional ``(S,)`` frames already known to be unplaceable.

    A frame is also *lost* when any of its iterations or its intrinsics is non-finite or its
    focal lengths are not positive. Lost frames get identity poses in every iteration,
    placeholder intrinsics (the median of the placed frames', else ``f = max(H, W)`` at the
    image centre), no valid pixel and zero confidence (the :class:`Prediction` contract).
    """
    It = np.array(iterations, dtype=np.float64)
    if It.ndim != 4 or It.shape[-2:] != (4, 4):
        raise PredictionError(f"iterations: expected shape (L, S, 4, 4), got {It.shape}")
    S = It.shape[1]
    K = np.array(intrinsics, dtype=np.float64)
    if K.shape != (S, 3, 3):
        raise PredictionError(f"intrinsics: expected shape ({S}, 3, 3), got {K.shape}")
    D = np.array(depth, dtype=np.float64)
    if D.ndim != 3 or D.shape[0] != S:
        raise PredictionError(f"depth: expected shape ({S}, H, W), got {D.shape}")
    H, W = D.shape[1:]
    C = np.ones(D.shape, np.float32) if confidence is None else np.array(confidence, dtype=np.float32)
    if C.shape != D.shape:
        raise PredictionError(f"confidence: expected shape {D.shape}, got {C.shape}")
    L_mask = np.zeros(S, bool) if lost is None else np.array(lost, dtype=bool).reshape(-1)
    if L_mask.shape != (S,):
        raise PredictionError(f"lost: expected shape ({S},), got {L_mask.shape}")
    L_mask = L_mask | ~np.isfinite(It).all(axis=(0, 2, 3)) | ~np.isfinite(K).all(axis=(1, 2))
    with np.errstate(invalid="ignore"):
        L_mask = L_mask | ~(K[:, 0, 0] > 0) | ~(K[:, 1, 1] > 0)
    if L_mask.any():
        It[:, L_mask] = np.eye(4)
        good = ~L_mask
        if good.any():
            K_ph = np.median(K[good], axis=0)
        else:
            f = float(max(H, W))
            K_ph = np.array([[f, 0.0, (W - 1) / 2.0], [0.0, f, (H - 1) / 2.0], [0.0, 0.0, 1.0]])
        K[L_mask] = K_ph
    with np.errstate(invalid="ignore"):
        V = np.isfinite(D) & (D > 0)
    if valid is not None:
        vm = np.asarray(valid, dtype=bool)
        if vm.shape != D.shape:
            raise PredictionError(f"valid: expected shape {D.shape}, got {vm.shape}")
        V &= vm
    V[L_mask] = False
    D = np.where(V, D, 0.0)
    C = np.where(np.isfinite(C), np.clip(C, 0.0, 1.0), 0.0).astype(np.float32)
    C[L_mask] = 0.0
    fids = np.arange(S, dtype=np.int64) if frame_ids is None else np.asarray(frame_ids)
    if fids.shape != (S,):
        raise PredictionError(f"frame_ids: expected shape ({S},), got {fids.shape}")
    return Prediction(
        frame_ids=fids,
        extrinsics=It[-1],
        intrinsics=K,
        depth=D.astype(np.float32),
        confidence=C,
        valid=V,
        iterations=It,
        lost=L_mask,
        backbone=backbone,
        pair_stats={} if pair_stats is None else dict(pair_stats),
    )


# --------------------------------------------------------------------------- runners
def validate_images(images: Sequence[np.ndarray]) -> list[np.ndarray]:
    """S >= 2 images ``(H, W, 3)`` RGB or ``(H, W)`` grey uint8 of one size -> list of RGB uint8."""
    if isinstance(images, np.ndarray) and images.ndim in (3, 4):
        images = list(images)
    imgs = list(images)
    if len(imgs) < 2:
        raise ValueError(f"images: a tuple needs at least 2 frames, got {len(imgs)}")
    out = []
    for k, im in enumerate(imgs):
        a = np.asarray(im)
        if a.dtype != np.uint8 or not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 3)):
            raise ValueError(f"images[{k}]: expected (H, W, 3) or (H, W) uint8, got {a.shape} {a.dtype}")
        out.append(np.repeat(a[..., None], 3, axis=2) if a.ndim == 2 else a)
    if len({a.shape for a in out}) != 1:
        raise ValueError(f"images: all frames must have the same size, got {sorted({a.shape for a in out})}")
    return out


class LocalCheckpointRunner:
    """Base of the optional model runners: optional package + *local* checkpoint, never a download.

    Subclasses set ``name``, ``package`` (import name), ``install_hint`` and implement
    ``_build_model()`` and ``__call__``. The constructor checks both requirements first and
    raises one :class:`BackboneUnavailableError` naming everything that is missing.
    """

    name: str = "model"
    package: str = ""
    install_hint: str = ""
    weights_hint: str = ""

    def __init__(self, weights_path: str | Path | None, device: str = "cpu", num_permutations: int = 6,
                 seed: int = 0, amp: str = "auto") -> None:
        problems = []
        if importlib.util.find_spec(self.package) is None:
            problems.append(f"the Python package `{self.package}` is not installed ({self.install_hint})")
        path = None if weights_path is None else Path(weights_path).expanduser()
        if path is None:
            problems.append(f"no weights path was given (weights=<local checkpoint, {self.weights_hint}>)")
        elif not path.exists():
            problems.append(f"weights file {str(path)!r} does not exist")
        if problems:
            raise BackboneUnavailableError(
                f"{self.name} backbone unavailable: " + "; ".join(problems)
                + ". Nothing is downloaded at run time: fetch the checkpoint on a machine with "
                "internet access and pass its local path."
            )
        if int(num_permutations) < 2:
            raise ValueError(f"num_permutations: expected >= 2, got {num_permutations}")
        if amp not in ("auto", "fp32", "fp16", "bf16"):
            raise ValueError(f"amp: expected 'auto', 'fp32', 'fp16' or 'bf16', got {amp!r}")
        self.weights_path = path
        self.device = str(device)
        self.num_permutations = int(num_permutations)
        self.seed = int(seed)
        self.amp = amp
        self.backbone_id = f"{self.name}:{path.name}"
        self.model = self._build_model()

    # -- helpers for subclasses ------------------------------------------------------------
    def _resolve_checkpoint(self) -> Path:
        p = self.weights_path
        assert p is not None
        if p.is_dir():
            for cand in ("model.safetensors", "model.pt", "model.pth", "pytorch_model.bin"):
                if (p / cand).is_file():
                    return p / cand
            raise BackboneUnavailableError(
                f"{self.name}: no checkpoint (model.safetensors / model.pt / model.pth / "
                f"pytorch_model.bin) in directory {str(p)!r}"
            )
        return p

    def _load_state_dict(self) -> dict:
        import torch

        ckpt = self._resolve_checkpoint()
        if ckpt.suffix == ".safetensors":
            if importlib.util.find_spec("safetensors") is None:
                raise BackboneUnavailableError(
                    f"{self.name}: {str(ckpt)!r} is a .safetensors file but the `safetensors` package is not installed"
                )
            from safetensors.torch import load_file

            sd = load_file(str(ckpt), device="cpu")
        else:
            sd = torch.load(str(ckpt), map_location="cpu", weights_only=True)
        for key in ("model", "state_dict"):
            if isinstance(sd, dict) and key in sd and isinstance(sd[key], dict):
                sd = sd[key]
        if not isinstance(sd, dict):
            raise BackboneUnavailableError(f"{self.name}: {str(ckpt)!r} does not hold a state dict")
        return sd

    def _autocast(self):
        """``torch.autocast`` context for CUDA (bf16 on compute capability >= 8, else fp16), or a
        no-op context on the CPU / with ``amp='fp32'``."""
        import contextlib

        import torch

        if not self.device.startswith("cuda") or self.amp == "fp32":
            return contextlib.nullcontext()
        if self.amp == "auto":
            dtype = torch.bfloat16 if torch.cuda.get_device_capability()[0] >= 8 else torch.float16
        else:
            dtype = torch.bfloat16 if self.amp == "bf16" else torch.float16
        return torch.autocast(device_type="cuda", dtype=dtype)

    def _build_model(self):  # pragma: no cover - needs the optional package
        raise NotImplementedError
