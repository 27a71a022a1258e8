"""geocond_core.control.fusion (global-SfM route + Pose3 graph with per-tuple scales, Umeyama ATE) and the
pose_graph node's full mode over real DDS (nav_msgs/Path and PoseArray with positions)."""

from __future__ import annotations

import numpy as np
import pytest
from fusion_edges import random_walk, trajectory, window_edges

from geocond_core.control.fusion import fixed_sigma_covariance, fuse, linear_centres, recover_centres, world_directions
from geocond_core.geometry.alignment import align_sim3, ate_sim3, umeyama_sim3
from geocond_core.experiments.fusion import relative_length_std
from geocond_core.geometry import camera_centers, relative_poses, so3_exp


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(20, 3))
    R = so3_exp(np.array([0.3, -0.2, 0.5]))
    Y = 2.5 * X @ R.T + np.array([1.0, -2.0, 0.5])
    s, R_est, t = umeyama_sim3(X, Y)
    assert s == pytest.approx(2.5) and np.allclose(R_est, R) and np.allclose(t, [1.0, -2.0, 0.5])
    assert ate_sim3(X, Y) < 1e-12
    np.testing.assert_allclose(align_sim3(X, Y), Y, atol=1e-12)
    noisy = Y + rng.normal(scale=0.1, size=Y.shape)
    assert ate_sim3(X, noisy) == pytest.approx(np.sqrt(np.mean(np.sum((align_sim3(X, noisy) - noisy) ** 2, 1))))
    assert ate_sim3(X, Y + rng.normal(scale=0.1, size=Y.shape)) > 0.05
    with pytest.raises(ValueError):
        umeyama_sim3(X[:2], Y[:2])


def _directions(c: np.ndarray, keys: np.ndarray) -> np.ndarray:
    d = c[keys[:, 1]] - c[keys[:, 0]]
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def test_linear_centres_recover_noise_free_centres_up_to_a_similarity():
    rng = np.random.default_rng(1)
    c = rng.normal(size=(7, 3))
    keys = np.array([(a, b) for a in range(7) for b in range(7) if a < b and (b - a) <= 3])
    est = linear_centres(keys, _directions(c, keys), np.full(len(keys), 0.01), 9)
    assert np.isnan(est[7:]).all() and np.isfinite(est[:7]).all()
    assert ate_sim3(est[:7], c) < 1e-9
    d = _directions(est[:7], keys)
    assert np.all(np.einsum("pa,pa->p", d, _directions(c, keys)) > 0.999)  # not the mirrored solution


def test_recover_centres_is_deterministic_where_the_linear_start_degenerates():
    """Collinear directions leave nodes free to slide: the linear solution piles onto one node, and the
    seeded start takes over (before, gtsam's own random start made every call differ)."""
    c = np.column_stack([np.arange(6.0), np.zeros(6), np.zeros(6)])
    keys = np.array([(a, b) for a in range(6) for b in range(a + 1, min(a + 3, 6))])
    d = _directions(c, keys)
    runs = [recover_centres(keys, d, np.full(len(keys), 0.01), 6) for _ in range(3)]
    for r in runs[1:]:
        np.testing.assert_array_equal(r, runs[0])
    assert np.isfinite(runs[0]).all()


def test_linear_centres_of_a_long_chain_take_the_sparse_path():
    rng = np.random.default_rng(3)
    c = np.cumsum(rng.normal(size=(400, 3)), axis=0)  # 400 nodes: above the dense limit
    keys = np.array([(a, b) for a in range(400) for b in range(a + 1, min(a + 4, 400))])
    est = linear_centres(keys, _directions(c, keys), np.full(len(keys), 0.01), 400)
    assert ate_sim3(est, c) < 1e-6 * np.std(c)


def test_recover_centres_is_deterministic_whatever_ran_before():
    """gtsam's TranslationRecovery starts from a random point of a generator it keeps: the linear start makes
    the result the same on every call (another recovery in between used to change it)."""
    import gtsam

    rng = np.random.default_rng(2)
    c = rng.normal(size=(8, 3))
    keys = np.array([(a, b) for a in range(8) for b in range(8) if a < b and (b - a) <= 2])
    d = _directions(c, keys) + rng.normal(scale=0.02, size=(len(keys), 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    first = recover_centres(keys, d, np.full(len(keys), 0.02), 8)
    noise = gtsam.noiseModel.Isotropic.Sigma(2, 0.02)
    gtsam.TranslationRecovery().run([gtsam.BinaryMeasurementUnit3(int(a), int(b), gtsam.Unit3(v), noise)
                                     for (a, b), v in zip(keys, d)], 1.0)
    np.testing.assert_array_equal(recover_centres(keys, d, np.full(len(keys), 0.02), 8), first)
    assert ate_sim3(first, c) < 0.2 * np.std(c)
    assert np.linalg.norm(first[keys[0, 1]] - first[keys[0, 0]]) == pytest.approx(1.0, abs=1e-2)  # the gauge gtsam fixes (a soft prior)


def test_world_directions_point_from_j_to_i():
    T = trajectory(4)
    pairs = np.array([[0, 1], [1, 3]])
    Tr = relative_poses(T, pairs)
    R_wj = np.swapaxes(T[pairs[:, 1], :3, :3], 1, 2)
    c = camera_centers(T)
    d = world_directions(Tr, R_wj)
    ref = c[pairs[:, 0]] - c[pairs[:, 1]]
    np.testing.assert_allclose(d, ref / np.linalg.norm(ref, axis=1, keepdims=True), atol=1e-12)


@pytest.mark.parametrize("mode", ["sfm", "full"])
def test_noise_free_edges_with_per_tuple_scales_give_thetrajectory(mode):
    T = trajectory()
    f, Tr, tid, scales = window_edges(T, np.random.default_rng(1))
    r = fuse(f, Tr, tid, None, fixed_sigma_covariance(len(f)), mode=mode)
    assert r.fused.all()
    assert ate_sim3(r.centres, camera_centers(T)[r.node_ids]) < 1e-6
    if mode == "full":  # recovered tuple scales are the generating ones up to the global gauge
        est = np.array([r.scales[k] for k in sorted(r.scales)])
        ratio = est * scales
        np.testing.assert_allclose(ratio / ratio[0], 1.0, rtol=1e-5)


def test_joint_solve_reaches_the_minimum_along_a_long_stream():
    """80 frames in 38 windows, each in a scale of its own: the scale drift along the chain is the joint
    graph's soft direction, where Levenberg-Marquardt's damping creeps (10 iterations leave the path
    bent) and Gauss-Newton steps, the default, reach the minimum."""
    T = random_walk(80, seed=2)
    f, Tr, tid, _ = window_edges(T, np.random.default_rng(2), rot_noise=0.01, t_noise=0.01)
    cov = fixed_sigma_covariance(len(f), 0.05)
    gt = camera_centers(T)
    gn = fuse(f, Tr, tid, None, cov, mode="full")
    lm = fuse(f, Tr, tid, None, cov, mode="full", joint_solver="lm")
    ate_gn, ate_lm = ate_sim3(gn.centres, gt[gn.node_ids]), ate_sim3(lm.centres, gt[lm.node_ids])
    assert gn.fused.all() and ate_gn < 0.15 and ate_gn < 0.1 * ate_lm, (ate_gn, ate_lm)


def test_gauss_newton_returns_its_lowest_error_values_and_they_outlive_the_optimizer():
    """``_gauss_newton`` keeps the values of its best step: gtsam's ``values()`` is a reference into the
    optimizer's state that the next step frees, so the best step's values, kept past a step that did
    not lower the error, pointed at freed memory; read later they segfaulted (a refined rendered stream's
    fusion crashed this way) or read garbage. Here Newton's 2-cycle of ``r(x) = x^3 - 2x + 2`` from 0
    (0 -> 1 -> 0 -> ...): the best step is the first, and every later one frees it again."""
    import gtsam

    from geocond_core.control.fusion import _gauss_newton

    def residual(this, values, H):
        x = values.atDouble(this.keys()[0])
        if H is not None:
            H[0] = np.array([[3 * x * x - 2.0]])
        return np.array([x ** 3 - 2 * x + 2])

    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(1), [0], residual))
    init = gtsam.Values()
    init.insert(0, 0.0)
    best = _gauss_newton(graph, init, 6)
    churn = [gtsam.Values(init) for _ in range(100)]  # reuse freed memory, as later work would
    assert best.atDouble(0) == pytest.approx(1.0) and graph.error(best) == pytest.approx(0.5) and len(churn) == 100


def test_covariances_downweight_noisy_edges_and_mfas_drops_a_flipped_direction():
    rng = np.random.default_rng(2)
    T = trajectory()
    f, Tr, tid, _ = window_edges(T, rng, rot_noise=0.002, t_noise=0.005)
    noisy = rng.random(len(f)) < 0.3
    for k in np.flatnonzero(noisy):  # 30 % of the edges get a 10x larger direction error
        n = np.linalg.norm(Tr[k, :3, 3])
        Tr[k, :3, 3] += rng.normal(0, 0.1, 3) * n
    cov = fixed_sigma_covariance(len(f), 0.01)
    tn2 = np.sum(Tr[:, :3, 3] ** 2, 1)
    cov[:, :3, :3] *= np.where(noisy, 100.0, 1.0)[:, None, None] * tn2[:, None, None]
    gt = camera_centers(T)
    fixed = fuse(f, Tr, tid, None, fixed_sigma_covariance(len(f), 0.01), mode="full")
    ours = fuse(f, Tr, tid, None, cov, mode="full")
    assert ate_sim3(ours.centres, gt[ours.node_ids]) < 0.7 * ate_sim3(fixed.centres, gt[fixed.node_ids])
    # sign-flipped translations (a classic two-view failure): MFAS drops the one across 4 frames;
    # the one between neighbours passes MFAS's ordering test, and GNC rejects it in the Pose3 graph
    f2, T2, tid2, _ = window_edges(T, np.random.default_rng(3), rot_noise=0.001, t_noise=0.002)
    assert tuple(f2[3]) == (0, 4) and tuple(f2[7]) == (2, 3)
    T2[[3, 7], :3, 3] *= -1
    r = fuse(f2, T2, tid2, None, fixed_sigma_covariance(len(f2)), mode="full", robust="gnc")
    assert not r.direction_inlier[3] and r.direction_inlier.mean() > 0.8
    assert r.gnc_weight[7] < 0.5 and np.median(r.gnc_weight[r.direction_inlier]) > 0.5
    assert ate_sim3(r.centres, gt[r.node_ids]) < 0.1


def test_robust_fusion_averages_rotations_robustly():
    """robust="gnc" makes the rotation step robust too (gnc_tls): gross rotation outliers left in by a
    least-squares averaging bend every rotation, and GNC on the Pose3 graph then cannot recover."""
    T = trajectory(19)
    gt = camera_centers(T)
    f, Tr, tid, _ = window_edges(T, np.random.default_rng(5), rot_noise=0.005, t_noise=0.005)
    rng = np.random.default_rng(6)
    bad = rng.choice(len(f), size=len(f) // 12, replace=False)
    axes = rng.normal(size=(len(bad), 3))
    angles = rng.uniform(np.pi / 2, np.pi, len(bad))  # 90-180 deg rotation errors
    Tr[bad, :3, :3] = Tr[bad, :3, :3] @ so3_exp(axes / np.linalg.norm(axes, axis=1, keepdims=True) * angles[:, None])
    cov = fixed_sigma_covariance(len(f))
    robust = fuse(f, Tr, tid, None, cov, mode="full", robust="gnc")
    plain_rotations = fuse(f, Tr, tid, None, cov, mode="full", robust="gnc", rotation_solver="chordal_lm")
    ate = ate_sim3(robust.centres[robust.fused], gt[robust.node_ids[robust.fused]])
    ate_plain = ate_sim3(plain_rotations.centres[plain_rotations.fused],
                         gt[plain_rotations.node_ids[plain_rotations.fused]])
    assert robust.fused.all() and ate < 0.1 and ate < 0.3 * ate_plain
    good = np.setdiff1d(np.arange(len(f)), bad)
    assert np.mean(robust.gnc_weight[bad] < 0.5) > 0.9 and np.mean(robust.gnc_weight[good] > 0.5) > 0.9


def _fused_nees(noise: str, tuple_correlation: bool, draws: int = 40, error_factor: float = 1.0,
                global_test: float | None = 0.95, fits: list | None = None) -> dict[int, list[float]]:
    """NEES of fused poses 5 and 10 under ``pose_covariance`` over ``draws`` Monte Carlo draws (relative to
    the first node, in the anchor tuple's scale: the solve's gauge). Windows of 5 frames every 2, each
    in a random scale (the first in 1: the anchor), all 10 pairs; ``noise="edge"``: each edge drawn as
    ``T_est = T_true Exp(-xi)``, ``xi ~ N(0, sigma^2 I)`` (ROS order, tuple units); ``"frame"``: as a
    backbone errs, one draw per frame ``T_k' = T_k Exp(eta_k)`` (gtsam order, ``eta ~ N(0, sigma^2 I)``)
    and the edges built from those poses, each with its first-order marginal ``2 sigma^2 Ad Ad^T`` (the
    edges of a window then share their frames' errors). ``error_factor``: the errors are drawn that many
    times larger than the covariances say; ``fits`` collects each draw's ``(variance_factor, covariance_scale)``."""
    import gtsam

    from geocond_core.control.covariance import gtsam_permutation
    from geocond_core.geometry import invert_se3

    T = trajectory(11)
    Twc_g = invert_se3(T)
    pairs = np.array([(a, b) for a in range(5) for b in range(a + 1, 5)])
    sig, rng = 0.01, np.random.default_rng(0)
    sig_err = sig * error_factor
    perm = np.ix_(gtsam_permutation, gtsam_permutation)
    nees: dict[int, list[float]] = {5: [], 10: []}
    for _ in range(draws):
        f, Ts, tid, covs, scl = [], [], [], [], []
        for k, s0 in enumerate(range(0, len(T) - 4, 2)):
            w = np.arange(s0, s0 + 5)
            s = rng.uniform(0.5, 2.0) if k else 1.0
            Tw = T[w].copy()
            Tw[:, :3, 3] *= s  # the window in its own scale
            if noise == "edge":
                Tr = relative_poses(Tw, pairs)
                for m in range(len(Tr)):
                    xi = rng.normal(0, sig_err, 6)  # ROS order (rho, phi)
                    Tr[m] = Tr[m] @ np.linalg.inv(gtsam.Pose3.Expmap(np.r_[xi[3:], xi[:3]]).matrix())
                C = np.broadcast_to(np.eye(6) * sig**2, (len(pairs), 6, 6))
            else:
                Te = np.stack([Tk @ gtsam.Pose3.Expmap(rng.normal(0, sig_err, 6)).matrix() for Tk in Tw])
                Tr = relative_poses(Te, pairs)
                Ad = [gtsam.Pose3(Tw[i]).AdjointMap() for i in pairs[:, 0]]  # xi = Ad_{T_i} (eta_i - eta_j)
                C = np.stack([(2 * sig**2 * A @ A.T)[perm] for A in Ad])
            f.append(w[pairs]), Ts.append(Tr), tid.append(np.full(len(Tr), k)), covs.append(C), scl.append(s)
        r = fuse(np.concatenate(f), np.concatenate(Ts), np.concatenate(tid), None, np.concatenate(covs),
                 mode="full", covariance_of=[5, 10, 99], tuple_correlation=tuple_correlation, global_test=global_test)
        if fits is not None:
            fits.append((r.variance_factor, r.covariance_scale))
        assert set(r.pose_covariance) == {5, 10}  # 99 is not a node
        assert r.tuple_inflation == ({k: 2.5 for k in range(len(f))} if tuple_correlation else {})
        Twc_f = invert_se3(r.cam_from_world)
        G = Twc_f[0] @ np.linalg.inv(Twc_g[0])  # ground truth into the solve's gauge (node 0, anchor scale)
        k = r.scales[0] / scl[0]
        for n in nees:
            R_exp = G[:3, :3] @ Twc_g[n][:3, :3]
            t_exp = Twc_f[0][:3, 3] + k * G[:3, :3] @ (Twc_g[n][:3, 3] - Twc_g[0][:3, 3])
            e = np.r_[Twc_f[n][:3, 3] - t_exp, gtsam.Rot3.Logmap(gtsam.Rot3(Twc_f[n][:3, :3] @ R_exp.T))]
            C = r.pose_covariance[n]
            assert np.allclose(C, C.T) and np.all(np.linalg.eigvalsh(C) > 0)
            nees[n].append(float(e @ np.linalg.solve(C, e)))
    assert np.trace(r.pose_covariance[10][:3, :3]) > np.trace(r.pose_covariance[5][:3, :3])  # grows along the path
    return nees


@pytest.mark.parametrize("noise, tuple_correlation", [("edge", False), ("frame", True)])
def test_pose_covariances_are_consistent_with_the_fused_errors(noise, tuple_correlation):
    """The fused poses' NEES follows chi2(6) (median 5.35) when the joint solve's model of the edges is
    the one they were drawn from: independent edges without the tuple correction, a backbone's per-frame
    errors (every window's pairs built from its poses) with it (:func:`~geocond_core.control.fusion.tuple_inflation`).
    Marginals with the tuple scales held fixed (the route before the scales were variables) are far too
    small, and fail it."""
    fits: list = []
    for n, v in _fused_nees(noise, tuple_correlation, fits=fits).items():
        assert 3.5 < np.median(v) < 8.0 and np.mean(v) < 10.0, (n, np.median(v), np.mean(v))
    # the edges agree with their covariances: sigma0^2 about 1, and the global test rarely scales anything
    s2, scale = np.array(fits).T
    assert 0.8 < np.mean(s2) < 1.25 and np.mean(scale == 1.0) >= 0.85, (np.mean(s2), np.mean(scale == 1.0))


@pytest.mark.parametrize("noise, tuple_correlation", [("edge", False), ("frame", True)])
def test_the_global_test_scales_the_pose_covariances_of_edges_noisier_than_they_say(noise, tuple_correlation):
    """Errors drawn twice as large as the edges' covariances say: the fused poses' NEES is about four times
    chi2(6)'s without the global test; with it, the a-posteriori variance factor (about 4) scales the
    marginals back to chi2(6) (:func:`~geocond_core.control.fusion_marginals.variance_factor`)."""
    fits: list = []
    scaled = _fused_nees(noise, tuple_correlation, draws=20, error_factor=2.0, fits=fits)
    s2, scale = np.array(fits).T
    assert 3.0 < np.median(s2) < 5.5 and np.all(scale == s2), (np.median(s2), scale)
    plain = _fused_nees(noise, tuple_correlation, draws=20, error_factor=2.0, global_test=None)
    for n in scaled:
        assert np.median(plain[n]) > 15.0, (n, np.median(plain[n]))
        assert 3.5 < np.median(scaled[n]) < 8.0, (n, np.median(scaled[n]))


def test_pose_covariances_of_correlated_edges_taken_as_independent_are_too_small():
    """A backbone's per-frame errors fused as if its edges were independent: the pose covariances are
    too small by about ``E / (n - 1) = 2.5`` (NEES median well above chi2(6)'s 5.35); ``sfm`` mode has none."""
    for n, v in _fused_nees("frame", False, draws=20).items():
        assert np.median(v) > 9.0, (n, np.median(v))
    T = trajectory(11)
    f, Tr, tid, _ = window_edges(T, np.random.default_rng(4))
    assert fuse(f, Tr, tid, mode="sfm", covariance_of=[5]).pose_covariance == {}


def test_a_node_whose_marginal_is_indeterminate_gets_no_covariance_and_the_others_do():
    """The trusted edges of a rendered stream (``tests/core/control/data/outdoor_502_refined_edges.npz``:
    ``experiments.fusion.stream_edges("outdoor", 502, geocond_general, refine=True)``, GeoCond's
    equal-coverage covariances of ``geocond covariance fusion --refine``): frame 6 hangs on one edge
    of a tuple whose other edge GNC drops, so its distance and the tuple's scale barely separate and
    gtsam's marginal of that node raised where the graph itself factored (the fusion then failed and
    with it the pose_graph node's estimate). Now such a node is left out of ``pose_covariance``."""
    from pathlib import Path

    z = np.load(Path(__file__).parent / "data" / "outdoor_502_refined_edges.npz")
    ids = np.unique(z["frame_ids"])
    r = fuse(z["frame_ids"], z["T"], z["tuple_id"], z["weights"], z["covariance"], mode="full", robust="gnc",
             covariance_of=ids)
    assert {0, 1, 2, 3, 4} <= set(r.pose_covariance) <= set(int(n) for n in r.node_ids[r.fused])
    for C in r.pose_covariance.values():
        assert np.allclose(C, C.T) and np.all(np.linalg.eigvalsh(C) > 0)


def test_a_piece_whose_scale_is_free_gets_covariances_under_a_weak_scale_prior(monkeypatch):
    """The trusted edges of a rendered stream (``tests/core/control/data/outdoor_9_refined_edges.npz``:
    ``experiments.fusion.stream_edges("outdoor", 9, geocond_general, refine=True)``, GeoCond's covariances
    with the along-t std 0.051 and coverage factor 0.927 that ``geocond covariance fusion --refine`` fitted):
    the tuples over frames 0-6 and those over 6-15 share frame 6 only, so their relative scale is free
    and gtsam found the joint graph's marginals indeterminate: no frame got a covariance (and the
    pose_graph node published no ``/geocond/pose``), as on 6 of the 12 rendered test streams. The
    marginals are now taken under a weak prior on the tuple log-scales; the estimate is unchanged.
    Where a prior that weak leaves the system too ill-conditioned to factor (the baseline settings'
    sub-millimetre sigmas on 5 of those streams), the next, firmer one of ``FREE_SCALE_PRIOR_STDS``."""
    from pathlib import Path

    from geocond_core.control import fusion_marginals

    z = np.load(Path(__file__).parent / "data" / "outdoor_9_refined_edges.npz")
    ids = np.unique(z["frame_ids"])
    args = (z["frame_ids"], z["T"], z["tuple_id"], z["weights"], z["covariance"])
    r = fuse(*args, mode="full", robust="gnc", covariance_of=ids)
    assert r.scale_prior == fusion_marginals.FREE_SCALE_PRIOR_STDS[0] == 10
    assert set(r.pose_covariance) == set(int(n) for n in r.node_ids[r.fused]) and len(r.pose_covariance) >= 14
    for C in r.pose_covariance.values():
        assert np.allclose(C, C.T) and np.all(np.linalg.eigvalsh(C) > 0)
    np.testing.assert_array_equal(r.cam_from_world, fuse(*args, mode="full", robust="gnc").cam_from_world)
    monkeypatch.setattr(fusion_marginals, "FREE_SCALE_PRIOR_STDS", (1e9, 1.0))  # 1e9: no factorisation takes it
    r1 = fuse(*args, mode="full", robust="gnc", covariance_of=ids)
    assert r1.scale_prior == 1.0 and set(r1.pose_covariance) == set(r.pose_covariance)
    monkeypatch.setattr(fusion_marginals, "FREE_SCALE_PRIOR_STDS", (1e9,))
    assert fuse(*args, mode="full", robust="gnc", covariance_of=ids).pose_covariance == {}
    monkeypatch.undo()
    z = np.load(Path(__file__).parent / "data" / "outdoor_502_refined_edges.npz")
    r = fuse(z["frame_ids"], z["T"], z["tuple_id"], z["weights"], z["covariance"], mode="full", robust="gnc",
             covariance_of=np.unique(z["frame_ids"]))
    assert r.scale_prior == 0.0  # where the graph factors as it is, no prior


def test_relative_length_std_and_bad_input():
    T = trajectory()
    f, Tr, tid, _ = window_edges(T, np.random.default_rng(4))
    e = {"T": Tr, "tuple_id": tid, "frame_ids": f, "decision": np.zeros(len(f), np.uint8), "gt_cam_from_world": T}
    assert relative_length_std([e]) <= 1e-3  # exact lengths up to each tuple's scale
    with pytest.raises(ValueError, match="frame_ids"):
        fuse(f[:, :1], Tr, tid)
    with pytest.raises(ValueError, match="itself"):
        fuse(np.array([[1, 1]]), Tr[:1], tid[:1])
    with pytest.raises(ValueError, match="mode"):
        fuse(f, Tr, tid, mode="bogus")
    with pytest.raises(ValueError, match="joint_solver.*'dogleg'"):
        fuse(f, Tr, tid, joint_solver="dogleg")
