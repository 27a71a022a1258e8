"""Test data of the fusion tests: a rendered-free camera trajectory and its overlapping-window edges."""

from __future__ import annotations

import numpy as np

from geocond_core.geometry import look_at, relative_poses, so3_exp


def trajectory(n: int = 14) -> np.ndarray:
    ang = np.linspace(0, 1.4 * np.pi, n)
    eyes = np.column_stack([4 * np.cos(ang), 0.3 * np.sin(3 * ang), 4 * np.sin(ang)])
    return np.array([look_at(e, np.zeros(3)) for e in eyes])


def window_edges(T: np.ndarray, rng, rot_noise: float = 0.0, t_noise: float = 0.0, window: int = 5, stride: int = 2):
    """Edges of overlapping windows, each window's translations in its own random scale."""
    fids, Ts, tids, scales = [], [], [], []
    pairs = np.array([(a, b) for a in range(window) for b in range(a + 1, window)])
    for k, s0 in enumerate(range(0, len(T) - window + 1, stride)):
        w = np.arange(s0, s0 + window)
        Tr = relative_poses(T[w], pairs)
        s = rng.uniform(0.3, 3.0)
        for m in range(len(Tr)):
            Tr[m, :3, :3] = Tr[m, :3, :3] @ so3_exp(rng.normal(0, rot_noise, 3) + 1e-300)
            Tr[m, :3, 3] = (Tr[m, :3, 3] + rng.normal(0, t_noise, 3)) * s
        fids.append(w[pairs]), Ts.append(Tr), tids.append(np.full(len(Tr), k)), scales.append(s)
    return np.concatenate(fids), np.concatenate(Ts), np.concatenate(tids), np.array(scales)


def random_walk(n: int, seed: int = 0) -> np.ndarray:
    """Camera-from-world poses ``(n, 4, 4)`` of a smooth random walk looking ahead (unit mean step)."""
    rng = np.random.default_rng(seed)
    heading = np.cumsum(rng.normal(0, 0.15, n))
    steps = np.column_stack([np.cos(heading), rng.normal(0, 0.1, n), np.sin(heading)])
    eyes = np.cumsum(steps, axis=0)
    return np.array([look_at(e, e + 3.0 * s + np.array([0.0, 0.2, 0.0])) for e, s in zip(eyes, steps)])
