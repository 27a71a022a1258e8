"""Linear triangulation of points from several views (DLT; Hartley & Zisserman, Multiple View Geometry, 2nd ed., Sec. 12.2).

Cameras are 3 x 4 projection matrices on normalised image coordinates (``P = [R | t]``, camera-from-world);
points come out in world coordinates."""

from __future__ import annotations


import numpy as np


__all__ = ["triangulate_dlt"]


def triangulate_dlt(P: np.ndarray, x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Batched linear (DLT) triangulation from normalised image coordinates (H&Z 12.2).

    Args:
        P: ``(S, 3, 4)`` camera-from-world projection matrices ``[R | t]``.
        x: ``(T, S, 2)`` normalised coordinates ``K^-1 [u, v, 1]``; arbitrary where not masked.
        mask: ``(T, S)`` bool, observations to use (a track needs >= 2).

    Returns:
        ``(T, 3)`` world points; NaN where fewer than 2 observations or the solution is at
        infinity.
    """
    P = np.asarray(P, dtype=np.float64)
    x = np.asarray(x, dtype=np.float64)
    m = np.asarray(mask, dtype=bool)
    T, S = m.shape
    out = np.full((T, 3), np.nan)
    if T == 0:
        return out
    xs = np.where(m[..., None], x, 0.0)
    A0 = xs[..., 0:1] * P[None, :, 2, :] - P[None, :, 0, :]  # (T, S, 4)
    A1 = xs[..., 1:2] * P[None, :, 2, :] - P[None, :, 1, :]
    A = np.stack([A0, A1], axis=2) * m[..., None, None]  # (T, S, 2, 4)
    A = A.reshape(T, 2 * S, 4)
    _, _, Vt = np.linalg.svd(A)
    X = Vt[:, -1, :]
    w = X[:, 3]
    good = (m.sum(axis=1) >= 2) & (np.abs(w) > 1e-12 * np.linalg.norm(X[:, :3], axis=1))
    out[good] = X[good, :3] / w[good, None]
    return out
