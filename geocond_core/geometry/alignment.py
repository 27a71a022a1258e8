"""Similarity alignment of point sets (Umeyama 1991, "Least-squares estimation of transformation
parameters between two point patterns", IEEE TPAMI 13(4)) and the absolute trajectory error after
it, as evo computes it (``evo_ape --align --correct_scale``). Points are (N, 3) in any frame."""

from __future__ import annotations


import numpy as np


__all__ = ["umeyama_sim3", "align_sim3", "ate_sim3"]


def umeyama_sim3(X: np.ndarray, Y: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity ``(s, R, t)`` minimising ``sum |Y - (s R X + t)|^2`` over points ``X, Y (N, 3)`` (Umeyama 1991)."""
    X, Y = np.asarray(X, np.float64), np.asarray(Y, np.float64)
    if X.shape != Y.shape or X.ndim != 2 or X.shape[1] != 3 or len(X) < 3:
        raise ValueError(f"umeyama_sim3: need two (N >= 3, 3) point sets, got {X.shape}, {Y.shape}")
    mx, my = X.mean(0), Y.mean(0)
    Xc, Yc = X - mx, Y - my
    S = Yc.T @ Xc / len(X)
    U, D, Vt = np.linalg.svd(S)
    E = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        E[2, 2] = -1.0
    R = U @ E @ Vt
    var_x = np.mean(np.sum(Xc**2, 1))
    s = float(np.trace(np.diag(D) @ E) / var_x) if var_x > 0 else 1.0
    t = my - s * R @ mx
    return s, R, t


def align_sim3(centres_est: np.ndarray, centres_gt: np.ndarray) -> np.ndarray:
    """``centres_est (N, 3)`` mapped onto ``centres_gt (N, 3)`` by their Umeyama similarity (gt frame and units)."""
    s, R, t = umeyama_sim3(centres_est, centres_gt)
    return s * np.asarray(centres_est, np.float64) @ R.T + t


def ate_sim3(centres_est: np.ndarray, centres_gt: np.ndarray) -> float:
    """RMSE of camera centres after the Umeyama Sim(3) alignment of ``centres_est`` onto ``centres_gt``."""
    aligned = align_sim3(centres_est, centres_gt)
    return float(np.sqrt(np.mean(np.sum((aligned - np.asarray(centres_gt, np.float64)) ** 2, 1))))
