"""Half-sample variances of bundle-adjusted relative poses (geocond_core.control.half_samples): agreement with
BA's Hessian under Gaussian pixel noise, growth where a few tracks are worse, what a half is, seeding and NaN
rows, and how their scatter falls with the number of halves."""

from __future__ import annotations

import numpy as np

from geocond_core.control.half_samples import MIN_HALF_SAMPLES, half_sample_variances
from geocond_core.control.refine import bundle_adjust_tracks
from synthetic_tracks import H, W, synthetic_tracks

PAIRS = np.array([(0, 1), (0, 2), (1, 2)])


def _half_sample_problem(noise_px, S=3, seed=0, lost=(), half_samples=16, half_sample_seed=0):
    """BA of a synthetic tuple from the true poses, with its Hessian and ``half_samples`` halves."""
    E, K, kp, tr, ob, X = synthetic_tracks(S=S, n=300, noise_px=noise_px, seed=seed)
    registered = ~np.isin(np.arange(S), lost)
    return bundle_adjust_tracks(E, K, kp, tr, ob, X, (H, W), covariance=True, registered=registered,
                                half_samples=half_samples, half_sample_seed=half_sample_seed)


def _hessian(ba, pairs, sigma):
    from geocond_core.control.ba_covariance import pair_ba_variances
    from geocond_core.geometry import relative_poses

    return pair_ba_variances(ba.relative_covariance, pairs, relative_poses(ba.extrinsics, pairs)) * sigma**2


def test_half_sample_variances_agree_with_the_hessian_under_gaussian_pixel_noise():
    ratios = []
    for seed in range(3):
        ba = _half_sample_problem(0.5, seed=seed, half_sample_seed=seed)
        assert ba.success and ba.half_sample_extrinsics.shape == (16, 3, 4, 4)
        hs = half_sample_variances(ba, PAIRS)
        assert hs.shape == (3, 5) and np.isfinite(hs).all() and (hs > 0).all()
        ratios.append(hs / _hessian(ba, PAIRS, 0.5))
    r = np.concatenate(ratios)
    assert 0.5 < np.median(r[:, :3]) < 2.0 and 0.5 < np.median(r[:, 3:]) < 2.0


def test_half_sample_variances_grow_where_a_few_tracks_carry_larger_errors():
    """10 % of the tracks with 2 px noise among 0.3 px ones: the Hessian at the inliers' pixel variance misses
    them, the half samples see them (the mixture's variance is 5.3 x the inliers')."""
    ba = _half_sample_problem(np.where(np.arange(300) % 10 == 0, 2.0, 0.3), seed=4)
    assert np.median(half_sample_variances(ba, PAIRS) / _hessian(ba, PAIRS, 0.3)) > 2.0


def test_a_half_is_the_half_problem_solved_from_the_solution():
    """Each half (a copy of the solved problem without the other half's points) is what bundle adjustment of
    the kept tracks alone, started from the normalised solution, gives."""
    from geocond_core.control.covariance import error_vectors
    from geocond_core.geometry import relative_poses

    E, K, kp, tr, ob, X = synthetic_tracks(S=3, n=300, noise_px=0.5, seed=5)
    ba = bundle_adjust_tracks(E, K, kp, tr, ob, X, (H, W), half_samples=4, half_sample_seed=7)
    alive = np.flatnonzero(np.isfinite(ba.points3d).all(1))
    keep = np.sort(np.random.default_rng(7).permutation(alive)[: len(alive) // 2])
    alone = bundle_adjust_tracks(ba.extrinsics, ba.intrinsics, kp, tr[keep], ob[keep], ba.points3d[keep], (H, W),
                                 max_iterations=20, max_passes=1)
    half = relative_poses(ba.half_sample_extrinsics[0], PAIRS)
    phi, delta = error_vectors(relative_poses(alone.extrinsics, PAIRS), half)
    assert np.abs(phi).max() < 1e-7 and np.abs(delta).max() < 1e-7
    assert np.abs(half[:, :3, :3] - relative_poses(ba.extrinsics, PAIRS)[:, :3, :3]).max() > 1e-6  # not the full one


def test_half_sample_variances_are_seeded_and_nan_where_nothing_can_be_said():
    from types import SimpleNamespace

    a = half_sample_variances(_half_sample_problem(0.5, seed=1, half_samples=8, half_sample_seed=3), PAIRS)
    np.testing.assert_array_equal(a, half_sample_variances(_half_sample_problem(0.5, seed=1, half_samples=8,
                                                                                half_sample_seed=3), PAIRS))
    b = half_sample_variances(_half_sample_problem(0.5, seed=1, half_samples=8, half_sample_seed=4), PAIRS)
    assert np.isfinite(a).all() and not np.array_equal(a, b)
    assert np.isnan(half_sample_variances(SimpleNamespace(success=False), PAIRS)).all()  # BA failed
    few = _half_sample_problem(0.5, seed=1, half_samples=MIN_HALF_SAMPLES - 1)
    assert np.isnan(half_sample_variances(few, PAIRS)).all()  # too few halves
    assert _half_sample_problem(0.5, seed=1, half_samples=0).half_sample_extrinsics is None
    assert half_sample_variances(few, np.zeros((0, 2), np.int64)).shape == (0, 5)
    # a frame BA did not place (lost): its pairs get no variance, the others do
    ba4 = _half_sample_problem(0.5, S=4, seed=2, lost=(3,), half_samples=8)
    v = half_sample_variances(ba4, np.array([(0, 1), (1, 2), (0, 3), (2, 3)]))
    assert np.isfinite(v[:2]).all() and np.isnan(v[2:]).all()


def test_half_sample_variances_scatter_less_between_draws_the_more_halves():
    """The mean of ``B`` squared deviations has about ``B`` degrees of freedom: between draws of the halves
    its log scatters about ``sqrt(2 / B)``, so 32 halves scatter about half as much as 8 (0.67 x here: the
    halves are drawn from one pool of tracks; the reason :data:`HALF_SAMPLES` is 32), around the same value
    (the log of a mean of fewer squares lies lower by Jensen's inequality, about ``1 / B``)."""
    from geocond_core.control.half_samples import HALF_SAMPLES

    def draws(b):
        return np.log(np.stack([half_sample_variances(_half_sample_problem(0.5, seed=1, half_samples=b,
                                                                           half_sample_seed=s), PAIRS)
                                for s in range(12)]))

    few, many = draws(8), draws(HALF_SAMPLES)
    assert HALF_SAMPLES == 32
    spread_few, spread_many = np.median(few.std(0)), np.median(many.std(0))
    assert 0.2 < spread_few < 0.8 and spread_many < 0.8 * spread_few
    assert abs(np.median(few.mean(0) - many.mean(0))) < 0.3
