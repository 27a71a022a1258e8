"""Shape and finiteness checks at public entry points, and the one rotation tolerance.

Used by :mod:`geocond_core.geometry`, :mod:`geocond_core.prediction`,
:mod:`geocond_core.control.posegraph` and the ROS message conversions, so a wrong input is named
the same way everywhere: ``"<name>: expected shape (*, 4, 4), got (3, 3)"``. Each check takes the
exception class to raise (``ValueError`` by default; the prediction schema raises its own
``PredictionError``).

Shapes: ``(*, 3, 3)`` means any leading batch dimensions; ``None`` in an exact shape is a wildcard.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

__all__ = ["ROTATION_TOL", "HOMOGENEOUS_TOL", "check_trailing_shape", "check_shape", "as_float64",
           "rotation_block", "orthonormality", "check_rotations", "first_non_finite"]

#: A matrix is a rotation when ``||R^T R - I||_F <= ROTATION_TOL`` and ``det R > 0``.
ROTATION_TOL: float = 1e-4
#: Tolerance of the fixed rows of homogeneous matrices (``(0, 0, 0, 1)`` of SE(3), ``(0, 0, 1)`` of K).
HOMOGENEOUS_TOL: float = 1e-6


def check_trailing_shape(name: str, a: np.ndarray, shape: tuple[int, ...], error: type[Exception] = ValueError) -> None:
    """Raise ``error`` unless ``a`` has shape ``(*, *shape)``."""
    if a.ndim < len(shape) or a.shape[a.ndim - len(shape):] != shape:
        want = "(*, " + ", ".join(map(str, shape)) + ")"
        raise error(f"{name}: expected shape {want}, got {tuple(a.shape)}")


def check_shape(name: str, a: np.ndarray, shape: Sequence[int | None], error: type[Exception] = ValueError) -> None:
    """Raise ``error`` unless ``a`` has exactly ``len(shape)`` axes matching ``shape`` (``None``: any)."""
    if not (a.ndim == len(shape) and all(s is None or s == d for s, d in zip(shape, a.shape))):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise error(f"{name}: expected shape {want}, got {tuple(a.shape)}")


def as_float64(name: str, a: object, shape: tuple[int, ...], error: type[Exception] = ValueError) -> np.ndarray:
    """``a`` as a float64 array of shape ``(*, *shape)``."""
    arr = np.asarray(a, dtype=np.float64)
    check_trailing_shape(name, arr, shape, error)
    return arr


def rotation_block(name: str, a: object, error: type[Exception] = ValueError) -> np.ndarray:
    """Rotation block ``(*, 3, 3)`` of ``(*, 3, 3)``, ``(*, 3, 4)`` or ``(*, 4, 4)`` input (float64)."""
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim < 2 or arr.shape[-2:] not in ((3, 3), (3, 4), (4, 4)):
        raise error(f"{name}: expected shape (*, 3, 3) or (*, 4, 4), got {tuple(arr.shape)}")
    return arr[..., :3, :3]


def orthonormality(R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(||R^T R - I||_F, det R)``, each ``(*,)``, of matrices ``(*, 3, 3)``; NaN-safe (a non-finite
    matrix gets a non-finite or large deviation, never a warning)."""
    R = np.asarray(R, dtype=np.float64)
    with np.errstate(invalid="ignore", over="ignore"):
        orth = np.linalg.norm(np.swapaxes(R, -1, -2) @ R - np.eye(3), axis=(-2, -1))
        det = np.linalg.det(np.where(np.isfinite(R), R, 0.0))
    return orth, det


def check_rotations(name: str, R: object, shape: Sequence[int | None] | None = None,
                    error: type[Exception] = ValueError, item: str = "entry") -> np.ndarray:
    """``R`` as float64 rotations ``(*, 3, 3)`` (exactly ``shape`` when given), each finite with
    ``||R^T R - I||_F <= ROTATION_TOL`` and ``det R > 0``; the error names the first bad one."""
    arr = np.asarray(R, dtype=np.float64)
    if shape is not None:
        check_shape(name, arr, shape, error)
    else:
        check_trailing_shape(name, arr, (3, 3), error)
    if arr.size == 0:
        return arr
    flat = arr.reshape(-1, 3, 3)
    finite = np.isfinite(flat).all(axis=(-2, -1))
    orth, det = orthonormality(flat)
    bad = np.flatnonzero(~finite | ~(orth <= ROTATION_TOL) | ~(det > 0.0))
    if bad.size:
        k = int(bad[0])
        if not finite[k]:
            raise error(f"{name}: {item} {k} has non-finite entries")
        raise error(f"{name}: {item} {k} is not a rotation (||R^T R - I||_F = {orth[k]:.2e}, det = {det[k]:.3g}, "
                    f"tolerance {ROTATION_TOL:g})")
    return arr


def first_non_finite(a: np.ndarray) -> int | None:
    """Index of the first entry (along axis 0) with a non-finite value, or None."""
    a = np.asarray(a)
    if a.size == 0:
        return None
    bad = np.flatnonzero(~np.isfinite(a.reshape(a.shape[0], -1)).all(axis=1))
    return int(bad[0]) if bad.size else None
