"""geocond_core.control.fusion_marginals: the redundancy and the global test of a joint solve (the marginals
themselves are checked through :func:`geocond_core.control.fusion.fuse` in test_fusion.py)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from geocond_core.control.fusion import tuple_inflation
from geocond_core.control.fusion_marginals import variance_factor


def _windows(starts: list[int], n: int = 5) -> tuple[np.ndarray, np.ndarray]:
    f, t = [], []
    for k, s in enumerate(starts):
        w = np.arange(s, s + n)
        pairs = [(w[a], w[b]) for a in range(n) for b in range(a + 1, n)]
        f += pairs
        t += [k] * len(pairs)
    return np.array(f), np.array(t)


def test_redundancy_counts_a_tuple_as_its_poses_and_the_unknowns_once():
    # one window of 5 frames: 10 edges, but 4 relative poses' worth, all of them unknowns -> no redundancy
    f, t = _windows([0])
    s2, r, scale = variance_factor(3.0, f, t, tuple_inflation(f, t), (0, 0))
    assert r == 0 and np.isnan(s2) and scale == 1.0
    # two windows sharing 3 frames: 2 x 24 measured dof, 6 x 6 pose unknowns (7 frames, one the gauge), 1 scale
    f, t = _windows([0, 2])
    s2, r, scale = variance_factor(11.0, f, t, tuple_inflation(f, t), (0, 0))
    assert r == 48 - 36 - 1 == 11 and s2 == pytest.approx(1.0) and scale == 1.0
    # the same edges taken as independent (no inflation): every edge 6 dof
    s2, r, _ = variance_factor(11.0, f, t, {}, (0, 0))
    assert r == 6 * 20 - 36 - 1


def test_the_global_test_scales_only_when_the_residuals_exceed_their_quantile():
    f, t = _windows([0, 2, 4, 6])
    inf = tuple_inflation(f, t)
    _, r, _ = variance_factor(1.0, f, t, inf, (0, 0))
    q = chi2.ppf(0.95, r)
    assert variance_factor(0.99 * q, f, t, inf, (0, 0))[2] == 1.0
    s2, _, scale = variance_factor(1.01 * q, f, t, inf, (0, 0))
    assert scale == s2 == pytest.approx(1.01 * q / r) and s2 > 1
    assert variance_factor(10 * q, f, t, inf, (0, 0), level=None)[2] == 1.0
    # a stricter level lets more through
    assert variance_factor(1.01 * q, f, t, inf, (0, 0), level=0.99)[2] == 1.0
