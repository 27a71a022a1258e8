"""Half-sample variances of bundle adjustment's relative poses: BA's Hessian under Gaussian pixel noise,
larger than it where a few tracks carry larger errors, NaN where nothing can be said, and the REFINE
path's ``covariance="half_sample"``."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from geocond_core.control.ba_covariance import pair_ba_variances
from geocond_core.control.half_sample import MIN_HALF_SAMPLES, half_sample_variances
from geocond_core.control.refine import bundle_adjust_tracks
from geocond_core.geometry import look_at, relative_poses

H, W = 240, 320
K0 = np.array([[280.0, 0.0, 159.5], [0.0, 280.0, 119.5], [0.0, 0.0, 1.0]])
PAIRS = np.array([(0, 1), (0, 2), (1, 2)])


def _problem(noise_px: np.ndarray | float, n: int = 300, S: int = 3, seed: int = 0, lost: tuple[int, ...] = ()):
    """A tuple's tracks with pixel noise ``noise_px`` (scalar or per track ``(n,)``), BA from the true poses, and
    the front-end result the half samples read."""
    rng = np.random.default_rng(seed)
    X = rng.uniform([-1.5, -1.0, 3.0], [1.5, 1.0, 6.0], (n, 3))
    eyes = np.c_[np.linspace(0, 1.0, S), rng.normal(0, 0.05, S), np.linspace(0, 0.3, S)]
    E = np.stack([look_at(e, np.array([0.0, 0.0, 4.5])) for e in eyes])
    E = E @ np.linalg.inv(E[0])
    X = X @ E[0, :3, :3].T + E[0, :3, 3]
    Xc = np.einsum("sij,nj->nsi", E[:, :3, :3], X) + E[None, :, :3, 3]
    uv = (Xc @ K0.T)[..., :2] / Xc[..., 2:3]
    uv = uv + rng.normal(size=uv.shape) * np.broadcast_to(np.asarray(noise_px, float).reshape(-1, 1, 1) if
                                                          np.ndim(noise_px) else noise_px, uv.shape)
    keypoints = [uv[:, s] for s in range(S)]
    tracks = np.tile(np.arange(n)[:, None], (1, S))
    observed = np.ones((n, S), bool)
    K = np.repeat(K0[None], S, 0)
    lost_mask = np.isin(np.arange(S), lost)
    ba = bundle_adjust_tracks(E, K, keypoints, tracks, observed, X, (H, W), covariance=True, registered=~lost_mask)
    result = SimpleNamespace(prediction=SimpleNamespace(H=H, W=W, lost=lost_mask),
                             features=[SimpleNamespace(keypoints=k) for k in keypoints], tracks=tracks,
                             observed=observed)
    return result, ba


def test_half_sample_variances_agree_with_the_hessian_under_gaussian_pixel_noise():
    sigma = 0.5
    ratios = []
    for seed in range(3):
        result, ba = _problem(sigma, seed=seed)
        assert ba.success
        hs = half_sample_variances(result, ba, PAIRS, samples=16, seed=seed)
        hessian = pair_ba_variances(ba.relative_covariance, PAIRS, relative_poses(ba.extrinsics, PAIRS)) * sigma**2
        assert hs.shape == (3, 5) and np.isfinite(hs).all() and (hs > 0).all()
        ratios.append(hs / hessian)
    r = np.concatenate(ratios)
    assert 0.5 < np.median(r[:, :3]) < 2.0 and 0.5 < np.median(r[:, 3:]) < 2.0


def test_half_sample_variances_grow_where_a_few_tracks_carry_larger_errors():
    """10 % of the tracks with 2 px noise among 0.3 px ones: the Hessian at the inliers' pixel variance misses
    them, the half samples see them."""
    noise = np.where(np.arange(300) % 10 == 0, 2.0, 0.3)
    result, ba = _problem(noise, seed=4)
    hs = half_sample_variances(result, ba, PAIRS, samples=16, seed=0)
    hessian = pair_ba_variances(ba.relative_covariance, PAIRS, relative_poses(ba.extrinsics, PAIRS)) * 0.3**2
    assert np.median(hs / hessian) > 2.0


def test_half_sample_variances_are_seeded_and_nan_where_nothing_can_be_said():
    result, ba = _problem(0.5, seed=1)
    a = half_sample_variances(result, ba, PAIRS, seed=3)
    np.testing.assert_array_equal(a, half_sample_variances(result, ba, PAIRS, seed=3))
    assert not np.array_equal(a, half_sample_variances(result, ba, PAIRS, seed=4))
    assert np.isnan(half_sample_variances(result, SimpleNamespace(success=False), PAIRS)).all()  # BA failed
    assert half_sample_variances(result, ba, np.zeros((0, 2), np.int64)).shape == (0, 5)
    with pytest.raises(ValueError, match="samples"):
        half_sample_variances(result, ba, PAIRS, samples=MIN_HALF_SAMPLES - 1)
    # a frame BA did not place (lost): its pairs get no variance, the others do
    result4, ba4 = _problem(0.5, S=4, seed=2, lost=(3,))
    pairs = np.array([(0, 1), (1, 2), (0, 3), (2, 3)])
    v = half_sample_variances(result4, ba4, pairs)
    assert np.isfinite(v[:2]).all() and np.isnan(v[2:]).all()


def test_refine_edges_returns_half_sample_variances_of_the_refined_edges():
    from geocond_core.backbones.classical import ClassicalBackbone
    from geocond_core.control.refine import refine_edges
    from geocond_core.data.synth import render_scene
    from geocond_core.learn.features import all_pairs

    seq = render_scene("indoor", 5, "forward", 2)
    pred = ClassicalBackbone().run(list(seq.images), seq.K).prediction
    pairs = all_pairs(5)
    T_ff = relative_poses(pred.extrinsics, pairs)
    ids = np.arange(5)
    T, refined, var = refine_edges(list(seq.images), seq.K, ids, pairs, T_ff, covariance="half_sample")
    assert refined.any() and np.isfinite(var[refined]).all() and (var[refined] > 0).all()
    assert np.isnan(var[~refined]).all()
    T_h, refined_h, var_h = refine_edges(list(seq.images), seq.K, ids, pairs, T_ff, covariance=True)  # the Hessian
    np.testing.assert_array_equal(T_h, T)
    assert not np.allclose(var_h[refined], var[refined])
    with pytest.raises(ValueError, match="covariance: expected one of"):
        refine_edges(list(seq.images), seq.K, ids, pairs, T_ff, covariance="jackknife")
