"""Compiled kernel of the two point-level conditioning features: parallax and co-visibility.

One pass over the grid samples of both directions of every pair, in float64, with no per-sample
temporaries (numba, ``nogil``: a node's other threads run while it computes). The definitions are
those of :mod:`geocond_core.learn.features` (module docstring); this module only evaluates them.

Conventions: poses camera-from-world ``(S, 4, 4)``, pixel ``(u, v) = (column, row)``, the grid is
``rows = row0 + stride * [0, nrows)``, ``cols = col0 + stride * [0, ncols)``
(:func:`geocond_core.geometry.pixel_grid`); a point of frame ``a`` is looked up in frame ``b`` at
the nearest pixel (``rint``, ties to even) of its projection.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["middle_pair", "parallax_covisibility"]


@njit(cache=True, nogil=True, error_model="numpy")
def _direction(depth, valid, dense, a, b, row0, col0, stride, nrows, ncols, K, Kinv, E, E_inv, rtol, buf, m):
    """Directed pair ``a -> b``: append the cot of the triangulation angle of every mutually valid
    sample of ``a`` to ``buf[m:]``; return ``(new m, agreeing samples, valid samples of a)``."""
    H, W = depth.shape[1], depth.shape[2]
    # T_ab = E_b E_a^-1 (camera a -> camera b)
    R = np.empty((3, 3))
    t = np.empty(3)
    for i in range(3):
        for j in range(3):
            R[i, j] = E[b, i, 0] * E_inv[a, 0, j] + E[b, i, 1] * E_inv[a, 1, j] + E[b, i, 2] * E_inv[a, 2, j]
        t[i] = E[b, i, 0] * E_inv[a, 0, 3] + E[b, i, 1] * E_inv[a, 1, 3] + E[b, i, 2] * E_inv[a, 2, 3] + E[b, i, 3]
    # z_b [u_b, v_b, 1] = M (d [u, v, 1]) + K_b t_ab, M = K_b R_ab K_a^-1
    KR = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            KR[i, j] = K[b, i, 0] * R[0, j] + K[b, i, 1] * R[1, j] + K[b, i, 2] * R[2, j]
    M = np.empty((3, 3))
    off = np.empty(3)
    for i in range(3):
        for j in range(3):
            M[i, j] = KR[i, 0] * Kinv[a, 0, j] + KR[i, 1] * Kinv[a, 1, j] + KR[i, 2] * Kinv[a, 2, j]
        off[i] = K[b, i, 0] * t[0] + K[b, i, 1] * t[1] + K[b, i, 2] * t[2]
    # centre of b in camera a: c = -R_ab^T t_ab
    c0 = -(R[0, 0] * t[0] + R[1, 0] * t[1] + R[2, 0] * t[2])
    c1 = -(R[0, 1] * t[0] + R[1, 1] * t[1] + R[2, 1] * t[2])
    c2 = -(R[0, 2] * t[0] + R[1, 2] * t[1] + R[2, 2] * t[2])
    cc = c0 * c0 + c1 * c1 + c2 * c2
    Ki = Kinv[a]
    n_valid = 0
    n_agree = 0
    for ir in range(nrows):
        r = row0 + ir * stride
        fr = float(r)
        for ic in range(ncols):
            c = col0 + ic * stride
            if not valid[a, r, c]:
                continue
            n_valid += 1
            d = float(depth[a, r, c])
            x0 = d * c
            x1 = d * fr
            hz = M[2, 0] * x0 + M[2, 1] * x1 + M[2, 2] * d + off[2]
            if not hz > 0.0:
                continue
            iz = 1.0 / hz
            u = (M[0, 0] * x0 + M[0, 1] * x1 + M[0, 2] * d + off[0]) * iz
            if not (u >= -0.5 and u < W - 0.5):
                continue
            v = (M[1, 0] * x0 + M[1, 1] * x1 + M[1, 2] * d + off[1]) * iz
            if not (v >= -0.5 and v < H - 0.5):
                continue
            ub = int(np.rint(u))
            vb = int(np.rint(v))
            if not dense and not valid[b, vb, ub]:
                continue
            Db = float(depth[b, vb, ub])
            if abs(hz - Db) <= rtol * Db:
                n_agree += 1
            # X = K_a^-1 (d [u, v, 1]) in camera a; angle(X, X - c): cot = X.(X - c) / |X x c|
            X0 = Ki[0, 0] * x0 + Ki[0, 1] * x1 + Ki[0, 2] * d
            X1 = Ki[1, 0] * x0 + Ki[1, 1] * x1 + Ki[1, 2] * d
            X2 = Ki[2, 0] * x0 + Ki[2, 1] * x1 + Ki[2, 2] * d
            xx = X0 * X0 + X1 * X1 + X2 * X2
            xc = X0 * c0 + X1 * c1 + X2 * c2
            s = xx * cc - xc * xc
            if s < 0.0:
                s = 0.0
            s = math.sqrt(s) + 0.0  # -0.0 -> +0.0
            cot = (xx - xc) / s
            if cot != cot:  # 0 / 0 (X at a camera centre) counts as angle 0, as atan2(0, 0)
                cot = np.inf
            buf[m] = cot
            m += 1
    return m, n_agree, n_valid


@njit(cache=True, nogil=True, error_model="numpy")
def _kernel(depth, valid, dense, pairs, row0, col0, stride, nrows, ncols, K, Kinv, E, E_inv, rtol):
    """Co-visibility ``(P,)`` and, per pair ``k``, the cot of its pooled triangulation angles in
    ``cot[k, :counts[k]]`` (``cot (P, 2 N)``, ``N = nrows * ncols``)."""
    P = pairs.shape[0]
    covis = np.zeros(P)
    cot = np.empty((P, 2 * nrows * ncols))
    counts = np.zeros(P, np.int64)
    for k in range(P):
        i, j = pairs[k, 0], pairs[k, 1]
        m, agree_ij, valid_i = _direction(depth, valid, dense, i, j, row0, col0, stride, nrows, ncols,
                                          K, Kinv, E, E_inv, rtol, cot[k], 0)
        m, agree_ji, valid_j = _direction(depth, valid, dense, j, i, row0, col0, stride, nrows, ncols,
                                          K, Kinv, E, E_inv, rtol, cot[k], m)
        covis[k] = 0.5 * (agree_ij / max(valid_i, 1) + agree_ji / max(valid_j, 1))
        counts[k] = m
    return cot, counts, covis


def middle_pair(v: np.ndarray) -> tuple[float, float]:
    """The two middle order statistics ``(v_lo, v_hi)``, ``lo = (n - 1) // 2``, ``hi = n // 2``, of a
    non-empty 1-D float array without NaN (reordered in place; equal for odd ``n``)."""
    n = v.size
    hi = n // 2
    v.partition(hi)  # numpy's introselect: faster here than a selection compiled into the kernel
    top = float(v[hi])
    return (float(v[:hi].max()), top) if n % 2 == 0 else (top, top)


def parallax_covisibility(depth: np.ndarray, valid: np.ndarray, dense: bool, pairs: np.ndarray,
                          grid: tuple[int, int, int, int, int], K: np.ndarray, Kinv: np.ndarray, E: np.ndarray,
                          E_inv: np.ndarray, depth_rtol: float) -> tuple[np.ndarray, np.ndarray]:
    """Parallax (degrees) and co-visibility of pairs ``(P, 2)`` int64 of frame indices.

    ``depth (S, H, W)`` float32 or float64, any strides (read only where ``valid``), ``valid (S, H, W)`` bool
    (``dense``: every pixel valid, so the other frame's validity is not looked up),
    ``grid = (row0, col0, stride, nrows, ncols)``, ``K, Kinv (S, 3, 3)``, ``E, E_inv (S, 4, 4)``
    (camera-from-world and its inverse), all float64. Returns two ``(P,)`` float64 arrays; pairs
    with no mutually valid sample get parallax 0 (co-visibility 0). Callers check the arguments
    (:func:`geocond_core.learn.features.conditioning_features`).

    The angle ``atan2(1, cot)`` is decreasing in ``cot``, so a pair's median angle is the mean
    angle of its two middle cot order statistics: ``atan2`` runs twice per pair, not per sample."""
    row0, col0, stride, nrows, ncols = (int(x) for x in grid)
    # depth in any layout (a received message's frames are strided views of its buffer): no copy
    cot, counts, covis = _kernel(depth, np.ascontiguousarray(valid), bool(dense),
                                 np.ascontiguousarray(pairs, dtype=np.int64), row0, col0, stride, nrows, ncols,
                                 np.ascontiguousarray(K, dtype=np.float64),
                                 np.ascontiguousarray(Kinv, dtype=np.float64),
                                 np.ascontiguousarray(E, dtype=np.float64),
                                 np.ascontiguousarray(E_inv, dtype=np.float64), float(depth_rtol))
    parallax = np.zeros(counts.shape[0])
    for k, m in enumerate(counts.tolist()):
        if m:
            c_lo, c_hi = middle_pair(cot[k, :m])
            parallax[k] = math.degrees(0.5 * (math.atan2(1.0, c_lo) + math.atan2(1.0, c_hi)))
    return parallax, covis
