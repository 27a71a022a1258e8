"""Two-view geometry on calibrated (normalised) coordinates: pixels to normalised coordinates and
bearings, the four decompositions of an essential matrix and the cheirality depths of a pair
(Hartley & Zisserman, Multiple View Geometry, 2nd ed., Sec. 9.6 and 12).

Convention: ``T_ij = [R | t]`` maps camera-i coordinates to camera-j coordinates, ``x_j ~ R x_i + t``;
pixels are OpenCV's (pixel centres on integers); bearings are unit vectors ``(*, N, 3)``."""

from __future__ import annotations


import cv2
import numpy as np


__all__ = ["normalise_pixels", "bearings", "two_view_depths", "decompose_essential"]


def normalise_pixels(K: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Pixel ``(N, 2)`` -> normalised coordinates ``(N, 2)`` (``K^-1 [u, v, 1]``, skew kept)."""
    y = (uv[:, 1] - K[1, 2]) / K[1, 1]
    x = (uv[:, 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return np.stack([x, y], axis=1)


def bearings(xn: np.ndarray) -> np.ndarray:
    b = np.concatenate([xn, np.ones((xn.shape[0], 1))], axis=1)
    return b / np.linalg.norm(b, axis=1, keepdims=True)


def two_view_depths(R: np.ndarray, t: np.ndarray, b1: np.ndarray, b2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares depths ``(l1, l2)`` along bearings with ``l2 b2 = l1 R b1 + t`` (midpoint)."""
    a = b1 @ R.T  # R b1
    # minimise |l1 a - l2 b2 + t|^2 over (l1, l2)
    aa = np.sum(a * a, 1)
    bb = np.sum(b2 * b2, 1)
    ab = np.sum(a * b2, 1)
    at = a @ t
    bt = b2 @ t
    det = aa * bb - ab * ab
    det = np.where(np.abs(det) < 1e-15, 1e-15, det)
    l1 = (ab * bt - bb * at) / det
    l2 = (aa * bt - ab * at) / det
    return l1, l2


def decompose_essential(E: np.ndarray, b1: np.ndarray, b2: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pick ``(R, t, cheiral_mask)`` from the four decompositions of E (see module doc).

    Rotation: of the twisted pair, the one minimising the median bearing angle between
    ``b2`` and ``R b1``. Translation sign: the one with more points in front of both cameras.
    """
    R1, R2, t = cv2.decomposeEssentialMat(E)
    t = t.reshape(3)
    t = t / max(np.linalg.norm(t), 1e-300)
    best = None
    for R in (R1, R2):
        c = np.clip(np.sum((b1 @ R.T) * b2, 1), -1.0, 1.0)
        med = float(np.median(np.arccos(c))) if c.size else 0.0
        if best is None or med < best[0]:
            best = (med, R)
    R = best[1]
    masks = []
    for s in (1.0, -1.0):
        l1, l2 = two_view_depths(R, s * t, b1, b2)
        masks.append((l1 > 0) & (l2 > 0))
    if masks[1].sum() > masks[0].sum():
        return R, -t, masks[1]
    return R, t, masks[0]
