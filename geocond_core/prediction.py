"""The ``Prediction`` record: one backbone pass over a tuple of S frames.

Conventions (binding, see ``docs/conventions.md``):

* ``extrinsics[i]`` is the camera-from-world (world-to-camera) 4x4 rigid transform of frame i,
  OpenCV axes (x right, y down, z forward), float64.
* ``intrinsics[i]`` is the 3x3 pinhole matrix in pixels of the *depth-map grid* (H x W).
* ``depth[i]`` is z-depth along the optical axis in the units of the translations.
* ``confidence[i]`` is the backbone's native confidence, already normalised to [0, 1] by its
  adapter (each adapter documents its normalisation, e.g. VGGT ``depth_conf >= 1``).
* ``iterations[l, i]`` are the camera-head iterations first..last; ``iterations[-1]`` equals
  ``extrinsics``. Backbones without an iterative head give ``L == 1``.
* ``lost[i]`` marks frames the backbone could not place. Such frames still carry a valid SE(3)
  placeholder (e.g. identity) in ``extrinsics``/``iterations``, but no valid pixel and zero
  confidence; features treat them as carrying no evidence.

Validation (``__post_init__``) raises :class:`PredictionError` (a ``ValueError``) naming the
field and, where relevant, the frame (index and id). Tolerances:

* rotations: ``||R^T R - I||_F <= ROTATION_TOL`` (1e-4) and ``det R > 0``;
* homogeneous rows: ``|T[3] - (0, 0, 0, 1)|_inf <= 1e-6``, ``|K[2] - (0, 0, 1)|_inf <= 1e-6``;
* ``iterations[-1]`` vs ``extrinsics``: ``|diff|_inf <= 1e-6``.

Arrays are copied to their canonical dtypes on construction and made read-only, so a
``Prediction`` is immutable; use :meth:`Prediction.replace` to derive a modified copy. An array
of the canonical dtype that is already read-only and either C-contiguous and owning its memory
(e.g. another ``Prediction``'s field, or one a converter built and froze for this purpose) or an
aligned view straight onto a ``bytes`` object (a received message's buffer, which is immutable;
such a view may have any strides) is adopted without a copy: it cannot change behind the record's
back without someone re-enabling its write flag.
A converter that has checked the depth while building such arrays (``geocond_ros.conversions``)
records it with :func:`certify_depth`, and the depth check is not repeated for exactly those arrays.
"""

from __future__ import annotations

import dataclasses
import weakref
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Mapping

import numpy as np

from geocond_core.checks import HOMOGENEOUS_TOL, ROTATION_TOL, check_shape, orthonormality
from geocond_core.errors import InputError

__all__ = ["Prediction", "PredictionError", "ROTATION_TOL", "HOMOGENEOUS_TOL", "ITERATION_TOL", "certify_depth"]

ITERATION_TOL: float = 1e-6
"""Maximum ``|iterations[-1] - extrinsics|`` (element-wise)."""


class PredictionError(InputError):
    """Invalid input for :class:`Prediction`; the message names the field (and frame)."""


def _frame_label(idx: int, frame_ids: np.ndarray | None) -> str:
    if frame_ids is not None and frame_ids.shape[0] > idx:
        return f"frame {idx} (id {int(frame_ids[idx])})"
    return f"frame {idx}"


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def _adoptable(value: Any, dtype: Any) -> bool:
    """A read-only array of ``dtype`` that nothing can change any more, adopted without a copy: one
    that is C-contiguous and owns its memory, or an aligned view (any strides) straight onto a
    ``bytes`` object (immutable: e.g. a received message's buffer)."""
    if not (isinstance(value, np.ndarray) and value.dtype == np.dtype(dtype) and not value.flags.writeable):
        return False
    if value.flags.owndata:
        return bool(value.flags.c_contiguous)
    return bool(value.flags.aligned) and type(value.base) is bytes


_CHECKED_DEPTH: "weakref.WeakValueDictionary[int, np.ndarray]" = weakref.WeakValueDictionary()
_CHECKED_VALID: "weakref.WeakValueDictionary[int, np.ndarray]" = weakref.WeakValueDictionary()


def certify_depth(depth: np.ndarray, valid: np.ndarray) -> None:
    """Record that ``depth`` is finite and ``> 0`` wherever ``valid`` is set, for a converter that
    checked it while building the arrays (one pass over the pixels instead of two).

    Both must be adoptable (read-only ``float32`` / ``bool``, C-contiguous and owning their memory
    or views of a ``bytes`` object, see the module docstring): a :class:`Prediction` that adopts
    exactly these two arrays skips its own depth check; any other array (a copy, a different
    mask) is checked as usual. The record lives as long as the arrays (weak references)."""
    if not (_adoptable(depth, np.float32) and _adoptable(valid, np.bool_)):
        raise PredictionError("certify_depth: depth / valid must be read-only float32 / bool arrays that own their "
                              "memory (C-contiguous) or view a bytes object")
    if depth.shape != valid.shape:
        raise PredictionError(f"certify_depth: depth {depth.shape} and valid {valid.shape} differ in shape")
    _CHECKED_DEPTH[id(depth)] = depth
    _CHECKED_VALID[id(depth)] = valid


def _certified(D: np.ndarray, V: np.ndarray) -> bool:
    return _CHECKED_DEPTH.get(id(D)) is D and _CHECKED_VALID.get(id(D)) is V


def _as_array(name: str, value: Any, dtype: Any) -> np.ndarray:
    """``value`` as an owned ``dtype`` array: a copy, or ``value`` itself when :func:`_adoptable`."""
    if _adoptable(value, dtype):
        return value
    try:
        arr = np.array(value, dtype=dtype, copy=True)
    except (TypeError, ValueError) as exc:
        raise PredictionError(f"{name}: cannot convert to {np.dtype(dtype).name} array ({exc})") from exc
    return arr


def _check_shape(name: str, arr: np.ndarray, shape: tuple[int | None, ...]) -> None:
    check_shape(name, arr, shape, PredictionError)


def _check_se3(name: str, T: np.ndarray, frame_ids: np.ndarray, prefix: str = "") -> None:
    """Validate a stack ``(..., S, 4, 4)`` of rigid transforms; frame = last batch axis."""
    S = T.shape[-3]
    flat = T.reshape(-1, 4, 4)
    finite = np.isfinite(flat).all(axis=(-2, -1))
    R = flat[:, :3, :3]
    bottom = np.abs(flat[:, 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=-1)
    orth, det = orthonormality(R)
    if finite.all() and (bottom <= HOMOGENEOUS_TOL).all() and (orth <= ROTATION_TOL).all() and (det > 0.0).all():
        return  # all good: the per-matrix loop below only names the first bad one
    for k in range(flat.shape[0]):
        lead = k // S
        idx = k % S
        where = f"{name}{prefix.format(lead) if prefix else ''}[{_frame_label(idx, frame_ids)}]"
        if not finite[k]:
            raise PredictionError(f"{where}: non-finite values")
        if bottom[k] > HOMOGENEOUS_TOL:
            raise PredictionError(f"{where}: last row must be (0, 0, 0, 1), got {flat[k, 3].tolist()}")
        if orth[k] > ROTATION_TOL:
            raise PredictionError(
                f"{where}: rotation not orthonormal (||R^T R - I||_F = {orth[k]:.3g} > {ROTATION_TOL:g})"
            )
        if det[k] <= 0.0:
            raise PredictionError(f"{where}: rotation has det {det[k]:.3g} <= 0 (reflection)")


def _raise_first_pixel_error(D: np.ndarray, V: np.ndarray, C: np.ndarray, lost: np.ndarray,
                             frame_ids: np.ndarray) -> None:
    """Raise the :class:`PredictionError` of the first frame whose depth / confidence / valid is bad."""
    for i in range(D.shape[0]):
        where = _frame_label(i, frame_ids)
        d, v = D[i], V[i]
        if v.any():
            dv = d[v]
            if not np.isfinite(dv).all():
                raise PredictionError(f"depth[{where}]: non-finite depth at valid pixels")
            if (dv <= 0.0).any():
                raise PredictionError(f"depth[{where}]: depth must be > 0 where valid (min {float(dv.min()):g})")
        c = C[i]
        if not np.isfinite(c).all():
            raise PredictionError(f"confidence[{where}]: non-finite values")
        if c.min() < 0.0 or c.max() > 1.0:
            raise PredictionError(
                f"confidence[{where}]: must be normalised to [0, 1], got range [{float(c.min()):g}, {float(c.max()):g}]"
            )
        if lost[i]:
            if v.any():
                raise PredictionError(f"valid[{where}]: lost frame must have no valid pixel")
            if c.max() > 0.0:
                raise PredictionError(f"confidence[{where}]: lost frame must have zero confidence")
    raise AssertionError("a pixel check failed but no frame was found")  # pragma: no cover


@dataclass(frozen=True, eq=False)
class Prediction:
    """One backbone pass over a tuple of S frames (S >= 2), depth grid H x W.

    Attributes:
        frame_ids: ``(S,)`` int64, unique frame identifiers.
        extrinsics: ``(S, 4, 4)`` float64 camera-from-world, last camera-head iteration.
        intrinsics: ``(S, 3, 3)`` float64 pinhole, pixels of the depth grid, ``fx, fy > 0``.
        depth: ``(S, H, W)`` float32 z-depth (units of the translations); finite and ``> 0``
            where ``valid``, arbitrary elsewhere.
        confidence: ``(S, H, W)`` float32 native confidence normalised to [0, 1] (finite
            everywhere; 0 on lost frames).
        valid: ``(S, H, W)`` bool mask of usable depth pixels (all False on lost frames).
        iterations: ``(L, S, 4, 4)`` float64 camera-head iterations first..last, ``L >= 1``;
            ``iterations[-1] == extrinsics``.
        lost: ``(S,)`` bool, frames the backbone could not place.
        backbone: backbone id / version string.
        tokens: optional ``(S, D)`` float32 camera tokens.
        pair_stats: optional mapping name -> ``(S, S)`` float64 per-pair backbone statistics
            (e.g. ``"inlier_ratio"``); NaN allowed for "not available".
    """

    frame_ids: np.ndarray
    extrinsics: np.ndarray
    intrinsics: np.ndarray
    depth: np.ndarray
    confidence: np.ndarray
    valid: np.ndarray
    iterations: np.ndarray
    lost: np.ndarray
    backbone: str = "unknown"
    tokens: np.ndarray | None = None
    pair_stats: Mapping[str, np.ndarray] = field(default_factory=dict)

    # ------------------------------------------------------------------ validation
    def __post_init__(self) -> None:  # noqa: C901 - a flat list of checks reads best
        set_ = object.__setattr__

        # frame ids first: later messages name frames by id.
        fid_raw = np.asarray(self.frame_ids)
        if fid_raw.ndim != 1:
            raise PredictionError(f"frame_ids: expected shape (S,), got {tuple(fid_raw.shape)}")
        if fid_raw.dtype.kind not in "iub":
            if fid_raw.dtype.kind == "f" and np.all(np.isfinite(fid_raw)) and np.all(fid_raw == np.round(fid_raw)):
                pass
            else:
                raise PredictionError(f"frame_ids: expected integers, got dtype {fid_raw.dtype}")
        frame_ids = _readonly(_as_array("frame_ids", fid_raw, np.int64))
        S = frame_ids.shape[0]
        if S < 2:
            raise PredictionError(f"frame_ids: a tuple needs S >= 2 frames, got S = {S}")
        uniq, counts = np.unique(frame_ids, return_counts=True)
        if np.any(counts > 1):
            dup = int(uniq[np.argmax(counts > 1)])
            where = np.flatnonzero(frame_ids == dup).tolist()
            raise PredictionError(f"frame_ids: duplicated id {dup} at frames {where}")
        set_(self, "frame_ids", frame_ids)

        # extrinsics
        E = _as_array("extrinsics", self.extrinsics, np.float64)
        _check_shape("extrinsics", E, (S, 4, 4))
        _check_se3("extrinsics", E, frame_ids)
        set_(self, "extrinsics", _readonly(E))

        # intrinsics
        K = _as_array("intrinsics", self.intrinsics, np.float64)
        _check_shape("intrinsics", K, (S, 3, 3))
        with np.errstate(invalid="ignore"):
            k_ok = bool(np.isfinite(K).all() and (np.abs(K[:, 2] - np.array([0.0, 0.0, 1.0])) <= HOMOGENEOUS_TOL).all()
                        and (K[:, 0, 0] > 0.0).all() and (K[:, 1, 1] > 0.0).all())
        for i in range(0 if k_ok else S):  # names the first bad frame
            where = f"intrinsics[{_frame_label(i, frame_ids)}]"
            if not np.isfinite(K[i]).all():
                raise PredictionError(f"{where}: non-finite values")
            if np.abs(K[i, 2] - np.array([0.0, 0.0, 1.0])).max() > HOMOGENEOUS_TOL:
                raise PredictionError(f"{where}: last row must be (0, 0, 1), got {K[i, 2].tolist()}")
            if K[i, 0, 0] <= 0.0 or K[i, 1, 1] <= 0.0:
                raise PredictionError(f"{where}: focal lengths must be > 0, got fx={K[i, 0, 0]:g}, fy={K[i, 1, 1]:g}")
        set_(self, "intrinsics", _readonly(K))

        # depth / confidence / valid
        D = _as_array("depth", self.depth, np.float32)
        if D.ndim != 3 or D.shape[0] != S:
            raise PredictionError(f"depth: expected shape ({S}, H, W), got {tuple(D.shape)}")
        _, H, W = D.shape
        if H < 1 or W < 1:
            raise PredictionError(f"depth: empty grid {H}x{W}")
        V_raw = np.asarray(self.valid)
        if V_raw.dtype != np.bool_:
            if V_raw.dtype.kind in "iuf" and np.all(np.isin(V_raw, (0, 1))):
                pass
            else:
                raise PredictionError(f"valid: expected a boolean mask, got dtype {V_raw.dtype}")
        V = _as_array("valid", V_raw, np.bool_)
        _check_shape("valid", V, (S, H, W))
        C = _as_array("confidence", self.confidence, np.float32)
        _check_shape("confidence", C, (S, H, W))
        L_raw = np.asarray(self.lost)
        if L_raw.dtype != np.bool_ and not (L_raw.dtype.kind in "iu" and np.all(np.isin(L_raw, (0, 1)))):
            raise PredictionError(f"lost: expected booleans, got dtype {L_raw.dtype}")
        lost = _as_array("lost", L_raw, np.bool_)
        _check_shape("lost", lost, (S,))
        # One vectorised pass over all frames each (the hot path of every live batch);
        # _raise_first_pixel_error's per-frame loop only runs to name the first offending frame.
        # (min / max propagate NaN, so they also catch non-finite values.)
        with np.errstate(invalid="ignore"):
            if _certified(D, V):  # checked by the converter that built them (certify_depth)
                depth_ok = True
            elif V.all():  # dense depth (learned backbones): two reductions, no temporaries
                depth_ok = bool(D.min() > 0.0 and D.max() < np.inf)
            else:
                depth_ok = bool(((D > 0.0) & (D < np.inf) | ~V).all())
            conf_ok = bool(C.min() >= 0.0 and C.max() <= 1.0)
        lost_ok = not lost.any() or not (V[lost].any() or C[lost].max() > 0.0)
        if not (depth_ok and conf_ok and lost_ok):
            _raise_first_pixel_error(D, V, C, lost, frame_ids)
        set_(self, "depth", _readonly(D))
        set_(self, "valid", _readonly(V))
        set_(self, "confidence", _readonly(C))
        set_(self, "lost", _readonly(lost))

        # iterations
        It = _as_array("iterations", self.iterations, np.float64)
        if It.ndim != 4 or It.shape[1:] != (S, 4, 4) or It.shape[0] < 1:
            raise PredictionError(f"iterations: expected shape (L >= 1, {S}, 4, 4), got {tuple(It.shape)}")
        _check_se3("iterations", It, frame_ids, prefix="[{}]")
        diff = np.abs(It[-1] - E).reshape(S, -1).max(axis=-1)
        if (diff > ITERATION_TOL).any():
            i = int(np.argmax(diff > ITERATION_TOL))
            raise PredictionError(
                f"iterations[-1][{_frame_label(i, frame_ids)}]: must equal extrinsics "
                f"(max |diff| = {diff[i]:.3g} > {ITERATION_TOL:g})"
            )
        set_(self, "iterations", _readonly(It))

        # backbone
        if not isinstance(self.backbone, str) or not self.backbone:
            raise PredictionError(f"backbone: expected a non-empty string, got {self.backbone!r}")

        # tokens
        if self.tokens is not None:
            T = _as_array("tokens", self.tokens, np.float32)
            if T.ndim != 2 or T.shape[0] != S:
                raise PredictionError(f"tokens: expected shape ({S}, D), got {tuple(T.shape)}")
            bad = ~np.isfinite(T).all(axis=1)
            if bad.any():
                raise PredictionError(f"tokens[{_frame_label(int(np.argmax(bad)), frame_ids)}]: non-finite values")
            set_(self, "tokens", _readonly(T))

        # pair stats
        if not isinstance(self.pair_stats, Mapping):
            raise PredictionError(f"pair_stats: expected a mapping name -> (S, S) array, got {type(self.pair_stats)}")
        stats: dict[str, np.ndarray] = {}
        for key, value in self.pair_stats.items():
            if not isinstance(key, str) or not key:
                raise PredictionError(f"pair_stats: keys must be non-empty strings, got {key!r}")
            a = _as_array(f"pair_stats[{key!r}]", value, np.float64)
            _check_shape(f"pair_stats[{key!r}]", a, (S, S))
            if np.isinf(a).any():
                raise PredictionError(f"pair_stats[{key!r}]: infinite values (use NaN for 'not available')")
            stats[key] = _readonly(a)
        set_(self, "pair_stats", MappingProxyType(stats))

    # ------------------------------------------------------------------ properties
    @property
    def S(self) -> int:
        """Number of frames in the tuple."""
        return int(self.frame_ids.shape[0])

    @property
    def H(self) -> int:
        """Depth-grid height in pixels."""
        return int(self.depth.shape[1])

    @property
    def W(self) -> int:
        """Depth-grid width in pixels."""
        return int(self.depth.shape[2])

    @property
    def L(self) -> int:
        """Number of camera-head iterations (>= 1)."""
        return int(self.iterations.shape[0])

    def index_of(self, frame_id: int) -> int:
        """Position in the tuple of ``frame_id``; ``KeyError`` if absent."""
        hits = np.flatnonzero(self.frame_ids == int(frame_id))
        if hits.size == 0:
            raise KeyError(f"frame id {frame_id} not in tuple {self.frame_ids.tolist()}")
        return int(hits[0])

    # ------------------------------------------------------------------ constructors
    def replace(self, **changes: Any) -> "Prediction":
        """Copy with some fields changed; the result is validated again.

        Changing ``extrinsics`` without ``iterations`` replaces the last iteration with the
        new extrinsics (keeping earlier iterations), so the invariant holds.
        """
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise PredictionError(f"replace: unknown field(s) {sorted(unknown)}")
        if "extrinsics" in changes and "iterations" not in changes:
            E = np.asarray(changes["extrinsics"], dtype=np.float64)
            if E.shape == self.extrinsics.shape:
                it = np.array(self.iterations, copy=True)
                it[-1] = E
                changes["iterations"] = it
        if "pair_stats" not in changes:
            changes["pair_stats"] = dict(self.pair_stats)
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_arrays(
        cls,
        extrinsics: Any,
        intrinsics: Any,
        depth: Any,
        confidence: Any | None = None,
        valid: Any | None = None,
        *,
        frame_ids: Any | None = None,
        iterations: Any | None = None,
        lost: Any | None = None,
        backbone: str = "unknown",
        tokens: Any | None = None,
        pair_stats: Mapping[str, Any] | None = None,
    ) -> "Prediction":
        """Build a ``Prediction`` with convenient defaults.

        * ``extrinsics`` may be ``(S, 3, 4)`` or ``(S, 4, 4)`` (camera-from-world), likewise
          ``iterations`` ``(L, S, 3, 4)`` or ``(L, S, 4, 4)``.
        * ``intrinsics`` may be a single ``(3, 3)`` matrix shared by all frames.
        * ``valid`` defaults to ``isfinite(depth) & (depth > 0)``; ``confidence`` to ones.
        * ``frame_ids`` default to ``0..S-1``; ``iterations`` to ``extrinsics[None]`` (L = 1);
          ``lost`` to all False.
        * For frames marked lost, ``valid`` is cleared and ``confidence`` set to 0.
        """
        E = np.asarray(extrinsics, dtype=np.float64)
        if E.ndim == 3 and E.shape[1:] == (3, 4):
            bottom = np.broadcast_to(np.array([0.0, 0.0, 0.0, 1.0]), (E.shape[0], 1, 4))
            E = np.concatenate([E, bottom], axis=1)
        S = E.shape[0] if E.ndim >= 1 else 0
        K = np.asarray(intrinsics, dtype=np.float64)
        if K.shape == (3, 3):
            K = np.broadcast_to(K, (S, 3, 3)).copy()
        D = np.asarray(depth, dtype=np.float32)
        if valid is None:
            with np.errstate(invalid="ignore"):
                V = np.isfinite(D) & (D > 0)
        else:
            V = np.array(valid, dtype=bool, copy=True)
        C = np.ones(D.shape, np.float32) if confidence is None else np.array(confidence, np.float32, copy=True)
        lost_arr = np.zeros(S, bool) if lost is None else np.asarray(lost, dtype=bool)
        if lost_arr.shape == (S,) and lost_arr.any() and V.shape == D.shape and C.shape == D.shape:
            V[lost_arr] = False
            C[lost_arr] = 0.0
        fid = np.arange(S, dtype=np.int64) if frame_ids is None else np.asarray(frame_ids)
        It = E[None] if iterations is None else np.asarray(iterations, dtype=np.float64)
        if It.ndim == 4 and It.shape[2:] == (3, 4):
            bottom4 = np.broadcast_to(np.array([0.0, 0.0, 0.0, 1.0]), It.shape[:2] + (1, 4))
            It = np.concatenate([It, bottom4], axis=2)
        return cls(
            frame_ids=fid,
            extrinsics=E,
            intrinsics=K,
            depth=D,
            confidence=C,
            valid=V,
            iterations=It,
            lost=lost_arr,
            backbone=backbone,
            tokens=tokens,
            pair_stats={} if pair_stats is None else dict(pair_stats),
        )
