"""Teachers: orbit variance (closed forms and on the backbone), ground-truth pose error and
failure labels, cycle residuals (closed forms and on independently estimated edges)."""

from __future__ import annotations

import numpy as np
import pytest

from geocond_core.backbones.classical import ClassicalBackbone
from geocond_core.geometry import (
    axis_angle_to_matrix,
    make_se3,
    relative_poses,
    rotation_error_deg,
    translation_angle_deg,
)
from geocond_core.data.synth import render_scene
from geocond_core.learn.teachers import (
    all_pairs,
    cycle_residuals,
    failure_labels,
    gt_pose_error,
    orbit_variance,
    orbit_variance_from_extrinsics,
    pairwise_edges,
)


def _random_poses(S, seed=0):
    rng = np.random.default_rng(seed)
    return np.stack([make_se3(axis_angle_to_matrix(rng.normal(size=3), rng.uniform(0, 60)), rng.normal(size=3))
                     for _ in range(S)])


# --------------------------------------------------------------------------- orbit variance
def test_orbit_variance_closed_form():
    E = _random_poses(4)
    runs = np.stack([E, E, E])
    np.testing.assert_array_equal(orbit_variance_from_extrinsics(runs), np.zeros((4, 4)))
    # conjugating every pose by C = [Rz | 0] conjugates every relative pose, t_ij -> Rz t_ij
    theta = 12.0
    Rz = axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]), theta)
    C = make_se3(Rz, np.zeros(3))
    Eb = C @ E @ np.linalg.inv(C)
    Ec = C @ Eb @ np.linalg.inv(C)
    P = all_pairs(4)
    ta = relative_poses(E, P)[:, :3, 3]
    tb = relative_poses(Eb, P)[:, :3, 3]
    expected = translation_angle_deg(ta, tb)  # <= theta, = theta when t is orthogonal to z
    u2 = orbit_variance_from_extrinsics(np.stack([E, Eb]))
    np.testing.assert_allclose(u2[P[:, 0], P[:, 1]], expected, atol=1e-9)
    np.testing.assert_allclose(u2, u2.T)
    tc = relative_poses(Ec, P)[:, :3, 3]
    u3 = orbit_variance_from_extrinsics(np.stack([E, Eb, Ec]))
    exp3 = (expected + translation_angle_deg(ta, tc) + translation_angle_deg(tb, tc)) / 3
    np.testing.assert_allclose(u3[P[:, 0], P[:, 1]], exp3, atol=1e-9)
    # a lost frame charges undefined_deg against every other run
    lost = np.zeros((3, 4), bool)
    lost[1, 2] = True
    u = orbit_variance_from_extrinsics(np.stack([E, E, E]), lost)
    assert u[0, 2] == pytest.approx(2 * 180.0 / 3) and u[0, 1] == 0.0


def test_orbit_variance_scale_and_gauge_invariant():
    E = _random_poses(5, seed=3)
    G = _random_poses(1, seed=9)[0]
    E2 = E @ np.linalg.inv(G)  # another world frame
    E2[:, :3, 3] *= 3.7  # another scale
    np.testing.assert_allclose(orbit_variance_from_extrinsics(np.stack([E, E2])), 0.0, atol=1e-6)


@pytest.fixture(scope="module")
def backbone():
    return ClassicalBackbone()


@pytest.fixture(scope="module")
def seqs():
    return {k: render_scene(*k) for k in [("indoor", 5, "forward", 0), ("indoor", 5, "tiny_baseline", 0),
                                          ("object", 5, "orbit", 0)]}


def test_permutations_change_output_less_when_first_frame_is_kept(backbone, seqs):
    P = all_pairs(5)
    keep = [[0, 2, 1, 4, 3], [0, 4, 3, 2, 1], [0, 3, 1, 4, 2]]
    change = [[1, 0, 2, 3, 4], [2, 4, 3, 0, 1], [4, 1, 2, 0, 3]]
    d_keep, d_change = [], []
    for seq in seqs.values():
        imgs = list(seq.images)
        feats = backbone.extract(imgs)
        base = backbone.run(imgs, seq.K, features=feats).prediction
        tb = relative_poses(base.extrinsics, P)[:, :3, 3]
        for perms, out in ((keep, d_keep), (change, d_change)):
            for perm in perms:
                p = np.array(perm)
                pr = backbone.run([imgs[a] for a in p], seq.K[p], features=[feats[a] for a in p]).prediction
                E = np.empty_like(pr.extrinsics)
                E[p] = pr.extrinsics  # back to the original indexing
                out.append(np.mean(translation_angle_deg(relative_poses(E, P)[:, :3, 3], tb)))
    assert np.mean(d_change) > 0.0
    assert np.mean(d_keep) < np.mean(d_change)


def test_orbit_variance_on_backbone(backbone, seqs):
    seq = seqs[("indoor", 5, "tiny_baseline", 0)]
    ov = orbit_variance(backbone, list(seq.images), seq.K, num_permutations=6, seed=0)
    assert ov.u.shape == (5, 5) and ov.permutations.shape == (6, 5)
    np.testing.assert_array_equal(ov.permutations[0], np.arange(5))
    assert len({tuple(p) for p in ov.permutations}) == 6
    np.testing.assert_allclose(ov.u, ov.u.T)
    assert (np.diag(ov.u) == 0).all()
    off = ov.u[~np.eye(5, dtype=bool)]
    assert (off > 0).all()  # permuting the tuple changes every relative translation
    # run 0 is the plain forward pass; the recomputation from the stored runs agrees
    np.testing.assert_array_equal(ov.extrinsics[0], backbone(list(seq.images), seq.K).extrinsics)
    np.testing.assert_allclose(orbit_variance_from_extrinsics(ov.extrinsics, ov.lost), ov.u)
    # low parallax is less stable than a well-conditioned orbit
    good = seqs[("object", 5, "orbit", 0)]
    ov_good = orbit_variance(backbone, list(good.images), good.K, num_permutations=4, seed=1)
    assert np.median(ov_good.u[~np.eye(5, dtype=bool)]) < np.median(off)
    with pytest.raises(ValueError, match="num_permutations"):
        orbit_variance(backbone, list(seq.images), seq.K, num_permutations=1)


# --------------------------------------------------------------------------- ground truth
def test_gt_pose_error_closed_form():
    E = _random_poses(5, seed=1)
    G = _random_poses(1, seed=4)[0]
    gauge = E @ np.linalg.inv(G)
    gauge[:, :3, 3] *= 0.3
    np.testing.assert_allclose(gt_pose_error(gauge, E), 0.0, atol=1e-5)
    theta = 7.0
    k = 2
    pred = E.copy()
    pred[k] = make_se3(axis_angle_to_matrix(np.array([0.3, -1.0, 0.5]), theta), np.zeros(3)) @ E[k]
    P = all_pairs(5)
    e, dR, dt = gt_pose_error(pred, E, P, return_components=True)
    has_k = (P == k).any(1)
    np.testing.assert_allclose(e[has_k], theta, atol=1e-8)
    np.testing.assert_allclose(dR[has_k], theta, atol=1e-8)
    np.testing.assert_allclose(e[~has_k], 0.0, atol=1e-6)
    # pairs (k, j): camera k rotated about its centre keeps t_kj, so d_t = 0 there
    np.testing.assert_allclose(dt[P[:, 0] == k], 0.0, atol=1e-6)


def test_gt_pose_error_lost_and_pure_rotation():
    E = _random_poses(4, seed=2)
    lost = np.array([False, False, True, False])
    e = gt_pose_error(E, E, lost=lost)
    P = all_pairs(4)
    assert (e[(P == 2).any(1)] == 180.0).all() and (e[~(P == 2).any(1)] < 1e-5).all()
    # pure rotation ground truth: no translation direction, e = d_R
    R = [axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), a) for a in (0.0, 10.0, 25.0)]
    Gt = np.stack([make_se3(r, np.zeros(3)) for r in R])
    pred = Gt.copy()
    pred[1] = make_se3(axis_angle_to_matrix(np.array([1.0, 0.0, 0.0]), 5.0), [0.1, 0.0, 0.0]) @ Gt[1]
    e, dR, dt = gt_pose_error(pred, Gt, return_components=True)  # pairs (0,1), (0,2), (1,2)
    assert np.isnan(dt).all()  # whatever the predicted translation
    np.testing.assert_allclose(e, dR)
    np.testing.assert_allclose(e, [5.0, 0.0, 5.0], atol=1e-8)


def test_failure_labels():
    e = np.array([0.0, 29.9, 30.0, 30.1, 180.0, np.nan])
    np.testing.assert_array_equal(failure_labels(e), [False, False, False, True, True, True])
    np.testing.assert_array_equal(failure_labels(e, tau=5.0), [False, True, True, True, True, True])


# --------------------------------------------------------------------------- cycle residuals
def _gt_edges(N, seed=0):
    E = _random_poses(N, seed)
    P = all_pairs(N)
    return P, relative_poses(E, P)[:, :3, :3]


def test_cycle_residuals_zero_on_ground_truth_and_large_on_corrupted_edge():
    N = 6
    P, R = _gt_edges(N)
    c, n = cycle_residuals(P, R, N, return_counts=True)
    np.testing.assert_allclose(c, 0.0, atol=1e-6)
    assert (n == N - 2).all()
    theta = 20.0
    bad = 4
    Rb = R.copy()
    Rb[bad] = axis_angle_to_matrix(np.array([1.0, 2.0, 0.5]), theta) @ R[bad]
    c = cycle_residuals(P, Rb, N)
    np.testing.assert_allclose(c[bad], theta, atol=1e-8)  # every triangle of that edge is off by theta
    i, j = P[bad]
    touching = ((P == i) | (P == j)).any(1) & (np.arange(len(P)) != bad)
    np.testing.assert_allclose(c[touching], theta / (N - 2), atol=1e-8)  # 1 bad triangle of N - 2
    np.testing.assert_allclose(c[~touching & (np.arange(len(P)) != bad)], 0.0, atol=1e-6)


def test_cycle_residuals_convention_and_orientation():
    """Edges may be given in either orientation; the loop is R_ki R_jk R_ij for T_ij = T_j T_i^-1."""
    N = 4
    P, R = _gt_edges(N, seed=5)
    flip = np.array([1, 0, 1, 0, 0, 1], bool)
    P2 = np.where(flip[:, None], P[:, ::-1], P)
    R2 = np.where(flip[:, None, None], np.swapaxes(R, -1, -2), R)
    np.testing.assert_allclose(cycle_residuals(P2, R2, N), 0.0, atol=1e-6)
    # the paper's product R_ij R_jk R_ki in *our* convention does not close: guard the order
    Rij, Rjk, Rik = R[0], R[3], R[1]  # edges (0,1), (1,2), (0,2)
    assert np.linalg.norm(Rij @ Rjk @ Rik.T - np.eye(3)) > 1e-3


def test_cycle_residuals_missing_triangles_and_invalid_edges():
    P = np.array([[0, 1], [1, 2], [0, 2], [2, 3]])
    E = _random_poses(4)
    R = relative_poses(E, P)[:, :3, :3]
    c, n = cycle_residuals(P, R, 4, return_counts=True)
    assert np.isnan(c[3]) and n[3] == 0  # (2, 3) lies on no triangle
    np.testing.assert_allclose(c[:3], 0.0, atol=1e-6)
    c, n = cycle_residuals(P, R, 4, valid=np.array([True, False, True, True]), return_counts=True)
    assert np.isnan(c).all() and (n == 0).all()
    with pytest.raises(ValueError, match="more than once"):
        cycle_residuals(np.array([[0, 1], [1, 0]]), np.stack([np.eye(3)] * 2), 2)
    with pytest.raises(ValueError, match="rotations"):
        cycle_residuals(P, R[:2], 4)
    with pytest.raises(ValueError, match="node ids"):
        cycle_residuals(P, R, 3)


def test_cycle_residuals_on_independent_backbone_edges(backbone, seqs):
    seq = seqs[("object", 5, "orbit", 0)]
    edges = pairwise_edges(backbone, list(seq.images), seq.K)
    assert edges.valid.all() and (edges.num_inliers > 50).all()
    Rg = relative_poses(seq.cam_from_world, edges.pairs)[:, :3, :3]
    assert np.median(rotation_error_deg(edges.rotations, Rg)) < 1.0
    np.testing.assert_allclose(np.linalg.norm(edges.translations, axis=1), 1.0)
    c = cycle_residuals(edges.pairs, edges.rotations, 5, valid=edges.valid)
    assert np.nanmax(c) < 1.0
    corrupted = edges.rotations.copy()
    corrupted[2] = axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), 25.0) @ corrupted[2]
    cc = cycle_residuals(edges.pairs, corrupted, 5, valid=edges.valid)
    assert cc[2] > 20.0 and np.argmax(cc) == 2


def test_pairwise_edges_from_result_equals_independent_estimation(backbone, seqs):
    from geocond_core.learn.teachers import pairwise_edges_from_result

    seq = seqs[("indoor", 5, "forward", 0)]
    res = backbone.run(list(seq.images), seq.K)
    a = pairwise_edges_from_result(res)
    b = pairwise_edges(backbone, list(seq.images), seq.K, features=res.features)
    np.testing.assert_array_equal(a.valid, b.valid)
    np.testing.assert_allclose(a.rotations, b.rotations, atol=1e-12)
    np.testing.assert_allclose(a.translations, b.translations, atol=1e-12)
    # reversed orientation gives the inverse relative pose
    r = pairwise_edges_from_result(res, np.array([[3, 1]]))
    k = int(np.flatnonzero((a.pairs == [1, 3]).all(1))[0])
    np.testing.assert_allclose(r.rotations[0], a.rotations[k].T, atol=1e-12)
    np.testing.assert_allclose(r.translations[0], -a.rotations[k].T @ a.translations[k], atol=1e-12)


def test_orbit_variance_vanishes_for_an_equivariant_backbone():
    """A backbone that is exact up to its (order-dependent) gauge has zero orbit variance; a
    wrong permutation mapping would show up as non-zero spread."""
    from geocond_core.prediction import Prediction

    gt = _random_poses(5, seed=11)
    H, W = 24, 32
    K = np.array([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]])

    def oracle(images, intrinsics, frame_ids):
        E = gt[np.asarray(frame_ids)]
        E = E @ np.linalg.inv(E[0])  # anchored on the first frame of the tuple
        E[:, :3, 3] *= 1.0 + 0.1 * int(frame_ids[0])  # order-dependent scale
        S = len(images)
        return Prediction.from_arrays(E, intrinsics, np.ones((S, H, W)), frame_ids=frame_ids)

    imgs = [np.zeros((H, W, 3), np.uint8)] * 5
    ov = orbit_variance(oracle, imgs, K, num_permutations=6, seed=3)
    assert ov.results is None
    np.testing.assert_allclose(ov.u, 0.0, atol=1e-6)
    assert not (ov.permutations[1:] == np.arange(5)).all(1).any()
