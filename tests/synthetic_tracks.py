"""Synthetic tracks for bundle-adjustment tests: ground-truth cameras looking at a point cloud and their
exact or noisy projections (pixels, OpenCV centres), every point tracked in every frame it projects into."""

from __future__ import annotations

import numpy as np

from geocond_core.geometry import look_at

H, W = 240, 320
K0 = np.array([[280.0, 0.0, 159.5], [0.0, 280.0, 119.5], [0.0, 0.0, 1.0]])


def synthetic_tracks(S=5, n=300, noise_px=0.0, seed=0):
    """``S`` camera-from-world poses ``(S, 4, 4)`` (frame 0 at the origin) looking at ``n`` points, exact (or
    noisy: ``noise_px`` a std, or one per track ``(n,)``) projections, full tracks: ``(E, K (S, 3, 3), keypoints,
    tracks (n, S), observed (n, S), X (n, 3))``, the arguments of ``bundle_adjust_tracks``."""
    rng = np.random.default_rng(seed)
    X = rng.uniform([-1.5, -1.0, 3.0], [1.5, 1.0, 6.0], (n, 3))
    eyes = np.c_[np.linspace(0, 1.2, S), rng.normal(0, 0.05, S), np.linspace(0, 0.3, S)]
    E = np.stack([look_at(e, np.array([0.0, 0.0, 4.5])) for e in eyes])
    E = E @ np.linalg.inv(E[0])  # frame 0 at the origin
    X = X @ E[0, :3, :3].T + E[0, :3, 3]
    Xc = np.einsum("sij,nj->nsi", E[:, :3, :3], X) + E[None, :, :3, 3]
    uv = (Xc @ K0.T)[..., :2] / Xc[..., 2:3]
    sigma = np.asarray(noise_px, np.float64)
    uv = uv + rng.normal(0, sigma[:, None, None] if sigma.ndim else sigma, uv.shape)
    keypoints = [uv[:, s] for s in range(S)]
    tracks = np.tile(np.arange(n)[:, None], (1, S))
    observed = (Xc[..., 2] > 0) & (uv[..., 0] >= 0) & (uv[..., 0] < W) & (uv[..., 1] >= 0) & (uv[..., 1] < H)
    return E, np.repeat(K0[None], S, 0), keypoints, tracks, observed, X
