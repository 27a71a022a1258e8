"""Bundle adjustment's own relative-pose covariance in the edge covariance's parametrisation.

:attr:`geocond_core.control.refine.BAResult.relative_covariance` is COLMAP's tangent, rotation first:
``R_est = Exp(d) R_true`` (``d`` a rotation vector, camera-j axes), ``t_est = t_true + dt`` (camera-j
axes), for unit pixel noise. The edge covariance (:mod:`geocond_core.control.covariance`, binding
convention there) is ``T_true = T_est Exp(xi)`` with the rotation about camera-i axes and the
translation's 2-dof direction tangent; this module maps the former to the latter's five variances
``(rx, ry, rz, b1, b2)`` [rad^2] (Hartley & Zisserman, *Multiple View Geometry*, 2nd ed., Sec. 5.2:
first-order propagation of a covariance through a map).
"""

from __future__ import annotations

import numpy as np

from geocond_core.control.covariance import CovarianceError, tangent_basis, valid_ba_rows

__all__ = ["ba_variances", "pair_ba_variances"]


def ba_variances(rel_cov: np.ndarray, T_est: np.ndarray) -> np.ndarray:
    """The five variances ``(P, 5)`` (``rx, ry, rz`` camera-i axes, direction ``b1, b2``) of bundle
    adjustment's own relative-pose covariances ``rel_cov (P, 6, 6)``
    (:attr:`geocond_core.control.refine.BAResult.relative_covariance`: ``R_est = Exp(d) R_true``,
    ``t_est = t_true + dt``, rotation first, camera-j axes) of the poses ``T_est (P, 4, 4)``.

    ``phi = -R^T d`` to first order, so the rotation block is ``R^T S_dd R``; the direction block is
    ``B^T S_tt B / |t|^2`` with :func:`tangent_basis` ``B`` at ``t_est`` (the free scale of the
    tuple, along ``t``, drops out). Unit pixel noise: scale by the pixel variance.
    """
    C = np.asarray(rel_cov, np.float64)
    T = np.asarray(T_est, np.float64)
    if C.ndim != 3 or C.shape[1:] != (6, 6):
        raise CovarianceError(f"rel_cov: expected (P, 6, 6), got {C.shape}")
    if T.shape != (len(C), 4, 4):
        raise CovarianceError(f"T_est: expected ({len(C)}, 4, 4), got {T.shape}")
    R, t = T[:, :3, :3], T[:, :3, 3]
    rot = np.einsum("pki,pkl,plj->pij", R, C[:, :3, :3], R)
    B = tangent_basis(t)
    n2 = np.maximum(np.sum(t * t, axis=1), 1e-300)
    dirn = np.einsum("pkc,pkl,pld->pcd", B, C[:, 3:, 3:], B) / n2[:, None, None]
    return np.column_stack([np.diagonal(rot, axis1=1, axis2=2), np.diagonal(dirn, axis1=1, axis2=2)])


def pair_ba_variances(relative_covariance: np.ndarray | None, pairs: np.ndarray, T_est: np.ndarray) -> np.ndarray:
    """:func:`ba_variances` ``(P, 5)`` of the ``pairs (P, 2)`` ``(i, j)`` of one bundle adjustment
    (``relative_covariance (S, S, 6, 6)`` or None) at its poses ``T_est (P, 4, 4)``; NaN rows where
    it has none (BA failed, a frame it did not place, a non-positive variance)."""
    pairs = np.asarray(pairs, np.int64)
    out = np.full((len(pairs), 5), np.nan)
    if relative_covariance is None or not len(pairs):
        return out
    C = np.asarray(relative_covariance, np.float64)[pairs[:, 0], pairs[:, 1]]
    ok = np.isfinite(C).all(axis=(1, 2))
    if ok.any():
        out[ok] = ba_variances(C[ok], np.asarray(T_est, np.float64)[ok])
    out[~valid_ba_rows(out)] = np.nan
    return out
