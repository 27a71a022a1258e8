"""Bundle adjustment: exact recovery on synthetic tracks, lower reprojection error on rendered
tuples, gauge / lost-frame handling, input errors; refine_edges with the half-sample variances
(the variances themselves: test_half_samples)."""

from __future__ import annotations

import numpy as np
import pytest

from geocond_core.backbones.classical import ClassicalBackbone
from geocond_core.geometry import axis_angle_to_matrix, make_se3
from geocond_core.control.half_samples import MIN_HALF_SAMPLES
from geocond_core.control.refine import bundle_adjust, bundle_adjust_tracks, mean_reprojection_error
from geocond_core.data.synth import render_scene
from geocond_core.learn.teachers import gt_pose_error
from synthetic_tracks import H, W, synthetic_tracks

def _perturb(E, X, rng, deg=1.0, trans=0.03, pts=0.05):
    E2 = E.copy()
    for s in range(1, E.shape[0]):
        dR = axis_angle_to_matrix(rng.normal(size=3), deg)
        E2[s] = make_se3(dR, rng.normal(0, trans, 3)) @ E[s]
    return E2, X + rng.normal(0, pts, X.shape)


def test_exact_tracks_are_recovered():
    E, K, kp, tr, ob, X = synthetic_tracks()
    rng = np.random.default_rng(1)
    E0, X0 = _perturb(E, X, rng)
    before = gt_pose_error(E0, E)
    ba = bundle_adjust_tracks(E0, K, kp, tr, ob, X0, (H, W), loss="trivial", max_iterations=100)
    assert ba.success and ba.num_frames == 5 and ba.num_removed_points == 0
    assert ba.reprojection_error_before > 1.0
    assert ba.reprojection_error_after < 1e-3
    np.testing.assert_allclose(ba.extrinsics[0], E0[0], atol=1e-12)  # gauge frame held constant
    e = gt_pose_error(ba.extrinsics, E)
    assert np.median(before) > 0.5 and e.max() < 1e-3
    np.testing.assert_allclose(ba.intrinsics, K)  # intrinsics fixed by default


def test_noisy_tracks_reduce_pose_error_and_reach_noise_floor():
    E, K, kp, tr, ob, X = synthetic_tracks(noise_px=0.5, seed=2)
    E0, X0 = _perturb(E, X, np.random.default_rng(3), deg=0.5)
    ba = bundle_adjust_tracks(E0, K, kp, tr, ob, X0, (H, W))
    assert ba.success
    # mean |N(0, 0.5^2 I_2)| = 0.5 * sqrt(pi / 2) = 0.63; BA fits a little of the noise
    assert 0.3 < ba.reprojection_error_after < 0.63
    assert np.median(gt_pose_error(ba.extrinsics, E)) < 0.3 * np.median(gt_pose_error(E0, E))


def test_relative_covariance_matches_monte_carlo():
    """BA's covariance of each relative pose (unit pixel noise, times sigma^2) against 80 noise draws of the
    same tracks: the rotation NEES (3 dof) and the direction NEES (2 dof, tangent basis at the estimate,
    :func:`~geocond_core.control.ba_covariance.ba_variances`' block) have the chi2 medians 2.37 and 1.39, for pairs with and without the gauge
    frame; the rotation rows are in rotation-vector units (Ceres' quaternion tangent is half of it)."""
    from geocond_core.control.covariance import error_vectors, tangent_basis

    sigma, S = 0.5, 3
    E, K, kp0, tr, ob, X = synthetic_tracks(S=S, n=200)
    rng = np.random.default_rng(7)
    nees = {(0, 2): ([], []), (1, 2): ([], [])}
    for _ in range(80):
        kp = [k + rng.normal(0, sigma, k.shape) for k in kp0]
        ba = bundle_adjust_tracks(E, K, kp, tr, ob, X, (H, W), loss="trivial", covariance=True)
        assert ba.success and ba.relative_covariance.shape == (S, S, 6, 6)
        for (i, j), (rot, dirn) in nees.items():
            T_est = ba.extrinsics[j] @ np.linalg.inv(ba.extrinsics[i])
            T_true = E[j] @ np.linalg.inv(E[i])
            C = ba.relative_covariance[i, j] * sigma**2
            d = -T_est[:3, :3] @ error_vectors(T_est[None], T_true[None])[0][0]  # R_est = Exp(d) R_true
            rot.append(d @ np.linalg.solve(C[:3, :3], d))
            t = T_est[:3, 3]
            B = tangent_basis(t)
            delta = error_vectors(T_est[None], T_true[None])[1][0]
            dirn.append(delta @ np.linalg.solve(B.T @ C[3:, 3:] @ B / (t @ t), delta))
    for rot, dirn in nees.values():
        assert 1.6 < np.median(rot) < 3.3 and 0.8 < np.median(dirn) < 2.2
    assert np.isnan(ba.relative_covariance[np.arange(S), np.arange(S)]).all()  # no pose relative to itself


def test_mean_reprojection_error_closed_form():
    E, K, kp, tr, ob, X = synthetic_tracks(S=3, n=50)
    assert mean_reprojection_error(E, K, kp, tr, ob, X) < 1e-9
    shifted = [k + np.array([3.0, 4.0]) for k in kp]  # every observation off by 5 px
    np.testing.assert_allclose(mean_reprojection_error(E, K, shifted, tr, ob, X), 5.0, rtol=1e-9)


def test_unregistered_frames_are_left_alone():
    E, K, kp, tr, ob, X = synthetic_tracks()
    E0, X0 = _perturb(E, X, np.random.default_rng(4))
    reg = np.array([True, True, False, True, True])
    ba = bundle_adjust_tracks(E0, K, kp, tr, ob, X0, (H, W), registered=reg)
    assert ba.success and ba.num_frames == 4
    np.testing.assert_array_equal(ba.extrinsics[2], E0[2])
    assert gt_pose_error(ba.extrinsics[reg], E[reg]).max() < 1e-3
    bad = bundle_adjust_tracks(E0, K, kp, tr, ob, X0, (H, W), registered=~np.eye(5, dtype=bool)[0])
    assert not bad.success and "fixed frame" in bad.message
    np.testing.assert_array_equal(bad.extrinsics, E0)


def test_points_thrown_behind_a_camera_are_removed():
    """A point placed behind the cameras reprojects mirrored; it is filtered, not trusted."""
    E, K, kp, tr, ob, X = synthetic_tracks(n=100)
    X0 = X.copy()
    X0[0] = -X0[0]  # through the origin: behind frame 0 and the others
    ba = bundle_adjust_tracks(E, K, kp, tr, ob, X0, (H, W))
    assert ba.success and ba.num_removed_points >= 1
    assert np.isnan(ba.points3d[0]).all()
    assert gt_pose_error(ba.extrinsics, E).max() < 1e-3


def test_a_pass_that_deletes_most_points_is_a_collapse_not_a_refinement():
    """More than ``max_removed_fraction`` of the points deleted: BA starts again with ``retry_loss``, and
    fails naming the collapse when there is none or that collapses too; the input poses come back."""
    E, K, kp, tr, ob, X = synthetic_tracks(n=100)
    X0 = X.copy()
    X0[:60] = -X0[:60]  # 60 of 100 points behind the cameras: deleted by the first pass whatever the loss
    ok = bundle_adjust_tracks(E, K, kp, tr, ob, X0, (H, W), max_removed_fraction=0.7)
    assert ok.success and ok.num_removed_points == 60 and ok.message == ""
    bad = bundle_adjust_tracks(E, K, kp, tr, ob, X0, (H, W), retry_loss=None)
    assert not bad.success and "removed 60 of the 100 points" in bad.message and "max_removed_fraction" in bad.message
    np.testing.assert_array_equal(bad.extrinsics, E)
    again = bundle_adjust_tracks(E, K, kp, tr, ob, X0, (H, W))
    assert not again.success and "huber loss" in again.message and "then with the cauchy loss" in again.message
    with pytest.raises(ValueError, match="max_removed_fraction"):
        bundle_adjust_tracks(E, K, kp, tr, ob, X0, (H, W), max_removed_fraction=1.5)
    with pytest.raises(ValueError, match="retry_loss"):
        bundle_adjust_tracks(E, K, kp, tr, ob, X0, (H, W), retry_loss="l2")


def test_a_rendered_tuple_that_collapses_with_huber_is_refined_with_the_cauchy_retry():
    """cov-16's indoor-0009, frames 6-10: on the host of 2026-12-22 LM with the Huber loss shrank the baseline
    to nothing and deleted 1668 of 1689 points (translation directions 167.5 deg off, median) and the Cauchy
    retry refined it; on the host of 2026-12-24 the Huber passes keep all but 29 (round-off decides which
    points a pass deletes). Either way the shipped bundle adjustment refines it: directions within 15 deg
    (median), from feed-forward ones beyond, by the retry where Huber collapses and as Huber's solve elsewhere."""
    from geocond_core.control.covariance import error_vectors
    from geocond_core.data.table_builder import BuildConfig, plan_scenes
    from geocond_core.geometry import relative_poses

    cfg = BuildConfig(families=("indoor", "object", "outdoor"), scenes=16, seed=1)
    plan = next(p for p in plan_scenes(cfg) if p.scene == "indoor-0009")
    seq = render_scene(plan.family, cfg.frames_per_scene, cfg.trajectory, plan.seed, cfg.width, cfg.height)
    w = np.arange(6, 11)
    res = ClassicalBackbone().run(list(seq.images[w]), seq.K[w], w)
    pairs = np.array([(i, j) for i in range(5) for j in range(i + 1, 5)])

    def direction_errors_deg(E):
        return np.degrees(np.linalg.norm(error_vectors(relative_poses(E, pairs),
                                                       relative_poses(seq.cam_from_world[w], pairs))[1], axis=1))

    ba = bundle_adjust(res)
    assert ba.success and ba.num_removed_points < 0.1 * (ba.num_points + ba.num_removed_points)
    assert np.median(direction_errors_deg(ba.extrinsics)) < 15.0 < np.median(direction_errors_deg(res.prediction.extrinsics))
    huber = bundle_adjust(res, retry_loss=None)
    if huber.success:  # no collapse on this host: the shipped BA is Huber's
        assert ba.message == "" and np.array_equal(ba.extrinsics, huber.extrinsics)
    else:
        assert huber.num_removed_points > 0.9 * (huber.num_points + huber.num_removed_points)
        assert "solved with the cauchy loss" in ba.message


def test_bad_input_raises():
    E, K, kp, tr, ob, X = synthetic_tracks(S=3, n=20)
    Ks = K.copy()
    Ks[:, 0, 1] = 1.0
    with pytest.raises(ValueError, match="skew"):
        bundle_adjust_tracks(E, Ks, kp, tr, ob, X, (H, W))
    with pytest.raises(ValueError, match="tracks"):
        bundle_adjust_tracks(E, K, kp, tr[:, :2], ob, X, (H, W))
    with pytest.raises(ValueError, match="points3d"):
        bundle_adjust_tracks(E, K, kp, tr, ob, X[:5], (H, W))
    with pytest.raises(ValueError, match="loss"):
        bundle_adjust_tracks(E, K, kp, tr, ob, X, (H, W), loss="l2")


# --------------------------------------------------------------------------- on the backbone
@pytest.fixture(scope="module")
def tuples():
    bb = ClassicalBackbone()
    out = []
    for fam, traj, seed in [("indoor", "forward", 2), ("object", "orbit", 1), ("outdoor", "forward", 1)]:
        seq = render_scene(fam, 5, traj, seed)
        out.append((seq, bb.run(list(seq.images), seq.K)))
    return out


def test_ba_lowers_reprojection_error_on_rendered_tuples(tuples):
    e_ff, e_ba = [], []
    for seq, res in tuples:
        ba = bundle_adjust(res)
        assert ba.success, ba.message
        assert ba.reprojection_error_after < ba.reprojection_error_before
        assert ba.num_observations > 100
        np.testing.assert_allclose(ba.extrinsics[0], np.eye(4), atol=1e-12)
        # the refined prediction: FF with extrinsics (= last iteration) replaced
        assert np.array_equal(ba.prediction.extrinsics, ba.extrinsics)
        assert np.array_equal(ba.prediction.iterations[0], res.prediction.iterations[0])
        # same scale convention as the FF output (median depth of frame 0 kept)
        t_ff = np.linalg.norm(res.prediction.extrinsics[1:, :3, 3], axis=1)
        t_ba = np.linalg.norm(ba.extrinsics[1:, :3, 3], axis=1)
        np.testing.assert_allclose(t_ba, t_ff, rtol=0.1)
        e_ff.append(gt_pose_error(res.prediction, seq.cam_from_world))
        e_ba.append(gt_pose_error(ba.prediction, seq.cam_from_world))
    assert np.median(np.concatenate(e_ba)) <= 2.0
    assert np.median(np.concatenate(e_ba)) <= np.median(np.concatenate(e_ff)) + 0.1


def test_ba_keeps_lost_frames_lost(tuples):
    seq, _ = tuples[1]
    imgs = list(seq.images)
    imgs[4] = np.zeros_like(imgs[4])
    res = ClassicalBackbone().run(imgs, seq.K)
    assert res.prediction.lost[4]
    ba = bundle_adjust(res)
    assert ba.success and ba.num_frames == 4
    np.testing.assert_array_equal(ba.extrinsics[4], np.eye(4))
    assert ba.prediction.lost[4]


def test_refine_edges_keeps_feed_forward_lengths_and_marks_what_ba_placed(tuples):
    from geocond_core.control.refine import refine_edges
    from geocond_core.geometry import relative_poses
    from geocond_core.learn.features import all_pairs

    seq, res = tuples[0]
    pred = res.prediction
    pairs = all_pairs(len(seq.images))
    T_ff = relative_poses(pred.extrinsics, pairs)
    T, refined, var, success, message = refine_edges(list(seq.images), seq.K, np.arange(len(seq.images)), pairs, T_ff,
                                                     covariance=True)
    assert success and message == "" and refined.any() and T.shape == T_ff.shape
    np.testing.assert_allclose(np.linalg.norm(T[:, :3, 3], axis=1), np.linalg.norm(T_ff[:, :3, 3], axis=1), rtol=1e-9)
    np.testing.assert_array_equal(T[~refined], T_ff[~refined])
    assert np.isfinite(var[refined]).all() and np.isnan(var[~refined]).all()
    T2, refined2, var2, *_ = refine_edges(list(seq.images), seq.K, np.arange(len(seq.images)), pairs, T_ff)
    np.testing.assert_array_equal(T2, T)
    np.testing.assert_array_equal(refined2, refined)
    assert np.isnan(var2).all()
    # nothing to match: BA fails, says why, and every edge keeps its feed-forward pose
    blank = refine_edges([np.zeros_like(im) for im in seq.images], seq.K, np.arange(len(seq.images)), pairs, T_ff,
                         covariance="half_sample")
    assert not blank.success and blank.message and not blank.refined.any()
    np.testing.assert_array_equal(blank.T_refined, T_ff)
    assert np.isnan(blank.ba_var).all()


def test_refine_edges_returns_half_sample_variances_of_the_refined_edges(tuples):
    from geocond_core.control.refine import refine_edges
    from geocond_core.geometry import relative_poses
    from geocond_core.learn.features import all_pairs

    seq, res = tuples[0]
    pairs = all_pairs(len(seq.images))
    T_ff = relative_poses(res.prediction.extrinsics, pairs)
    ids = np.arange(len(seq.images))
    T, refined, var, *_ = refine_edges(list(seq.images), seq.K, ids, pairs, T_ff, covariance="half_sample")
    assert refined.any() and np.isfinite(var[refined]).all() and (var[refined] > 0).all()
    assert np.isnan(var[~refined]).all()
    T_h, _, var_h, *_ = refine_edges(list(seq.images), seq.K, ids, pairs, T_ff, covariance="hessian")
    np.testing.assert_array_equal(T_h, T)
    assert not np.allclose(var_h[refined], var[refined])
    with pytest.raises(ValueError, match="covariance: expected one of"):
        refine_edges(list(seq.images), seq.K, ids, pairs, T_ff, covariance="jackknife")
    # fewer halves than a variance needs: the same refined poses, no variances
    T_few, refined_few, var_few, *_ = refine_edges(list(seq.images), seq.K, ids, pairs, T_ff, covariance="half_sample",
                                                   half_samples=MIN_HALF_SAMPLES - 1)
    np.testing.assert_array_equal(T_few, T)
    assert np.array_equal(refined_few, refined) and np.isnan(var_few).all()
