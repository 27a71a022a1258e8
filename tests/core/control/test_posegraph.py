"""Tests of geocond_core.control.posegraph: conventions against ground truth, weighting, robustness, graphs."""

from __future__ import annotations

import itertools

import gtsam
import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from geocond_core import geometry as g
from geocond_core.control import posegraph as pg
from geocond_core.evaluation import rotation_errors as re_


def _graph(rng: np.random.Generator, N: int, P: int) -> np.ndarray:
    """Connected simple graph on nodes 0..N-1: a random tree plus random extra edges, (P, 2)."""
    pairs = {(int(rng.integers(k)), k) for k in range(1, N)}
    while len(pairs) < P:
        a, b = sorted(rng.choice(N, 2, replace=False).tolist())
        if (a, b) not in pairs and (b, a) not in pairs:
            pairs.add((a, b))
    e = np.array(sorted(pairs), dtype=np.int64)
    flip = rng.random(len(e)) < 0.5  # both edge directions occur
    e[flip] = e[flip, ::-1]
    return e


def _scene(rng: np.random.Generator, N: int, P: int):
    """Ground-truth camera-from-world extrinsics, edges and exact relative rotations R_ij = R_j R_i^T."""
    T = g.make_se3(g.so3_exp(rng.normal(size=(N, 3)) * 2.0), rng.normal(size=(N, 3)))
    e = _graph(rng, N, P)
    R_rel = g.relative_poses(T, e)[:, :3, :3]  # rotation of T_ij = T_j inv(T_i)
    return T, e, R_rel


def _perturb(rng: np.random.Generator, R: np.ndarray, sigma_deg: np.ndarray) -> np.ndarray:
    """Left-multiply by isotropic random rotations with per-axis std sigma/sqrt(3) (rms angle ~ sigma)."""
    rv = rng.normal(size=(len(R), 3)) * np.radians(np.asarray(sigma_deg, dtype=np.float64))[..., None] / np.sqrt(3)
    return g.so3_exp(rv) @ R


# --------------------------------------------------------------------------- convention
def test_gtsam_measurement_convention_matches_between_factor():
    rng = np.random.default_rng(0)
    T, e, R_rel = _scene(rng, 8, 14)
    R_w = np.swapaxes(T[:, :3, :3], -1, -2)  # world-from-camera
    meas = pg.gtsam_measurement(R_rel)
    np.testing.assert_allclose(meas, np.swapaxes(R_w[e[:, 0]], -1, -2) @ R_w[e[:, 1]], atol=1e-12)
    vals = gtsam.Values()
    for k, R in enumerate(R_w):
        vals.insert(k, gtsam.Rot3(R))
    noise = gtsam.noiseModel.Isotropic.Sigma(3, 1.0)
    for (a, b), M, Mbad in zip(e.tolist(), meas, R_rel):
        assert gtsam.BetweenFactorRot3(a, b, gtsam.Rot3(M), noise).error(vals) < 1e-20
        assert gtsam.BetweenFactorRot3(a, b, gtsam.Rot3(Mbad), noise).error(vals) > 1e-6  # R_ij itself is wrong


@pytest.mark.parametrize("solver", pg.SOLVERS)
def test_each_solver_recovers_ground_truth_from_exact_edges(solver):
    rng = np.random.default_rng(1)
    N = 30
    T, e, R_rel = _scene(rng, N, 90)
    ids = rng.choice(10**12, size=N, replace=False).astype(np.int64)  # arbitrary int64 ids
    order = rng.permutation(N)  # node order != id order
    res = pg.average_rotations(ids[e], R_rel, solver=solver, node_ids=ids[order])
    assert res.connected and res.n_components == 1 and res.solver == solver
    np.testing.assert_array_equal(res.node_ids, ids[order])
    R_cw_gt = T[order, :3, :3]
    err = re_.global_rotation_error_deg(res.rotations_cw, R_cw_gt, frame="camera_from_world")
    assert err.max() < 1e-6
    # gauge: the first node of the node order is the identity; then rotations match exactly
    np.testing.assert_allclose(res.rotations[0], np.eye(3), atol=1e-12)
    G = R_cw_gt[0]  # R_est,cw = R_gt,cw G^T with R_est,cw[0] = I
    np.testing.assert_allclose(res.rotations_cw, R_cw_gt @ G.T, atol=1e-8)
    assert res.edge_residual_deg.max() < 1e-6 and res.node_residual_deg.max() < 1e-6
    assert not res.rejected.any() and res.used.all() and res.solve_time_s > 0
    assert res.certified is (True if solver == "shonan" else None)
    # the transposed (wrong-convention) input does not recover the truth
    bad = pg.average_rotations(ids[e], np.swapaxes(R_rel, -1, -2), solver=solver, node_ids=ids[order])
    assert np.median(re_.global_rotation_error_deg(bad.rotations_cw, R_cw_gt, frame="camera_from_world")) > 5.0


def test_chordal_relaxation_is_exact_on_noiseless_edges():
    rng = np.random.default_rng(2)
    T, e, R_rel = _scene(rng, 12, 30)
    R = pg.chordal_rotations(12, e, R_rel, rng.uniform(0.1, 1.0, len(e)), anchor=0)
    np.testing.assert_allclose(R, T[:, :3, :3] @ T[0, :3, :3].T, atol=1e-9)


@pytest.mark.parametrize("solver", pg.SOLVERS)
def test_tree_measurements_are_fit_exactly(solver):
    # a spanning tree has no redundancy: any (noisy) measurements are reproduced exactly
    rng = np.random.default_rng(3)
    T, e, R_rel = _scene(rng, 10, 9)
    res = pg.average_rotations(e, _perturb(rng, R_rel, np.full(9, 30.0)), solver=solver)
    assert res.edge_residual_deg.max() < 1e-5


# --------------------------------------------------------------------------- weighting and robustness
@pytest.mark.parametrize("solver", pg.SOLVERS)
def test_true_sigma_weights_beat_uniform_on_heteroscedastic_edges(solver):
    for seed in range(3):
        rng = np.random.default_rng(100 + seed)
        T, e, R_rel = _scene(rng, 30, 100)
        sigma = np.where(rng.random(len(e)) < 0.3, 20.0, 1.0)  # degrees
        noisy = _perturb(rng, R_rel, sigma)
        w = pg.weights_from_uncertainty(2.0 * np.log(sigma), gamma=1.0)  # = 1 / sigma^2
        np.testing.assert_allclose(w, 1.0 / sigma**2)
        gt = T[:, :3, :3]
        kw = dict(frame="camera_from_world")
        uni = pg.average_rotations(e, noisy, solver=solver)
        wtd = pg.average_rotations(e, noisy, w, solver=solver)
        e_uni = np.median(re_.global_rotation_error_deg(uni.rotations_cw, gt, **kw))
        e_wtd = np.median(re_.global_rotation_error_deg(wtd.rotations_cw, gt, **kw))
        assert e_wtd < 0.5 * e_uni, (seed, e_wtd, e_uni)
        # relative weights: a global scale changes nothing
        big = pg.average_rotations(e, noisy, 1e3 * w, solver=solver)
        np.testing.assert_allclose(big.rotations, wtd.rotations, atol=1e-6)


def test_gnc_rejects_planted_outlier_edge():
    rng = np.random.default_rng(4)
    T, e, R_rel = _scene(rng, 20, 70)
    noisy = _perturb(rng, R_rel, np.full(len(e), 1.0))
    k = 17
    noisy[k] = g.axis_angle_to_matrix(rng.normal(size=3), 120.0) @ noisy[k]  # planted outlier
    gt = T[:, :3, :3]
    gnc = pg.average_rotations(e, noisy, solver="gnc_tls", gnc_threshold_deg=10.0)
    lm = pg.average_rotations(e, noisy, solver="chordal_lm")
    assert np.flatnonzero(gnc.rejected).tolist() == [k]
    assert gnc.gnc_weights[k] < 0.5 and np.delete(gnc.gnc_weights, k).min() > 0.5
    err_gnc = re_.global_rotation_error_deg(gnc.rotations_cw, gt, frame="camera_from_world")
    err_lm = re_.global_rotation_error_deg(lm.rotations_cw, gt, frame="camera_from_world")
    assert err_gnc.max() < 2.0 and err_gnc.max() < err_lm.max()
    # near truth = the non-robust solution without the outlier edge
    keep = np.ones(len(e))
    keep[k] = 0.0
    clean = pg.average_rotations(e, noisy, keep, solver="chordal_lm")
    assert re_.global_rotation_error_deg(gnc.rotations, clean.rotations).max() < 0.05
    assert gnc.edge_residual_deg[k] > 90.0
    assert not lm.rejected.any()


# --------------------------------------------------------------------------- graph structure
def test_disconnected_graph_is_reported_as_components():
    rng = np.random.default_rng(5)
    T, e1, R1 = _scene(rng, 6, 10)
    e2 = e1 + 6
    T2 = g.make_se3(g.so3_exp(rng.normal(size=(6, 3))), np.zeros((6, 3)))
    R2 = g.relative_poses(T2, e1)[:, :3, :3]
    e = np.concatenate([e1, e2]) * 7 + 3  # arbitrary ids
    R_rel = np.concatenate([R1, R2])
    nodes = np.concatenate([np.arange(12) * 7 + 3, [999]])  # plus an isolated node
    for solver in pg.SOLVERS:
        res = pg.average_rotations(e, R_rel, solver=solver, node_ids=nodes)
        assert res.n_components == 3 and not res.connected
        np.testing.assert_array_equal(res.labels, [0] * 6 + [1] * 6 + [2])
        np.testing.assert_array_equal(res.component_sizes, [6, 6, 1])
        gt = np.concatenate([T[:, :3, :3], T2[:, :3, :3], np.eye(3)[None]])
        err = re_.global_rotation_error_deg(res.rotations_cw, gt, res.labels, frame="camera_from_world")
        assert np.nanmax(err) < 1e-6 and np.isnan(err[12])
        # each component has its own gauge: its first node is the identity
        for anchor in (0, 6, 12):
            np.testing.assert_allclose(res.rotations[anchor], np.eye(3), atol=1e-12)
        assert np.isnan(res.node_residual_deg[12]) and np.nanmax(res.node_residual_deg) < 1e-6
    # aligning across components as one graph would be wrong: their gauges are unrelated
    assert np.nanmax(re_.global_rotation_error_deg(res.rotations_cw[:12], gt[:12], frame="camera_from_world")) > 1.0
    with pytest.raises(ValueError, match="3 connected components"):
        pg.average_rotations(e, R_rel, node_ids=nodes, on_disconnected="raise")


def test_pruned_edges_are_left_out():
    rng = np.random.default_rng(6)
    T, e, R_rel = _scene(rng, 15, 40)
    junk = g.so3_exp(rng.normal(size=(10, 3)) * 2.0)  # garbage on extra (parallel) edges
    e_all = np.concatenate([e, e[:10]])
    R_all = np.concatenate([R_rel, junk])
    w = np.concatenate([rng.uniform(0.5, 1.0, 40), np.zeros(10)])
    for solver in pg.SOLVERS:
        res = pg.average_rotations(e_all, R_all, w, solver=solver)
        np.testing.assert_array_equal(res.used, w > 0)
        np.testing.assert_array_equal(res.pruned, w == 0)
        ref = pg.average_rotations(e, R_rel, w[:40], solver=solver)
        np.testing.assert_allclose(res.rotations, ref.rotations, atol=1e-9)
        assert res.edge_residual_deg[:40].max() < 1e-6 and res.edge_residual_deg[40:].min() > 1.0
        assert res.node_residual_deg.max() < 1e-6  # residuals only over used edges
    # pruning can disconnect: this is reported, not solved as one graph
    star = np.array([[0, 1], [0, 2], [0, 3]])
    res = pg.average_rotations(star, np.tile(np.eye(3), (3, 1, 1)), [1.0, 0.0, 1.0])
    assert res.n_components == 2 and res.labels.tolist() == [0, 0, 1, 0]


def _is_forest(edges: np.ndarray, mask: np.ndarray) -> tuple[bool, int]:
    nodes, idx = np.unique(edges, return_inverse=True)
    idx = idx.reshape(edges.shape)
    n = len(nodes)

    def ncomp(m: np.ndarray) -> int:
        a = coo_matrix((np.ones(m.sum()), (idx[m, 0], idx[m, 1])), shape=(n, n))
        return connected_components(a, directed=False)[0]

    c_all = ncomp(np.ones(len(edges), dtype=bool))
    spanning = ncomp(mask) == c_all and mask.sum() == n - c_all  # acyclic and spanning
    return bool(spanning), c_all


def test_uncertainty_spanning_tree_is_minimal_against_brute_force():
    rng = np.random.default_rng(7)
    for trial in range(5):
        e = _graph(rng, 6, 10) * 10 + 5
        u = rng.random(10)
        m = pg.uncertainty_spanning_tree(e, u)
        ok, c = _is_forest(e, m)
        assert ok and c == 1 and m.sum() == 5
        best = min(
            u[list(s)].sum()
            for s in itertools.combinations(range(10), 5)
            if _is_forest(e, np.isin(np.arange(10), s))[0]
        )
        assert u[m].sum() == pytest.approx(best, abs=1e-12)
    # forest on a disconnected graph with a parallel edge and a forbidden (inf) edge
    e = np.array([[0, 1], [1, 2], [0, 2], [0, 1], [5, 6], [6, 7], [5, 7]])
    u = np.array([0.5, 0.2, 0.3, 0.1, np.inf, 1.0, 2.0])
    m = pg.uncertainty_spanning_tree(e, u)
    assert np.flatnonzero(m).tolist() == [1, 3, 5, 6]
    assert _is_forest(e, m) == (True, 2)


def test_random_spanning_tree_is_a_seeded_spanning_forest():
    rng = np.random.default_rng(8)
    e = np.concatenate([_graph(rng, 12, 30), _graph(rng, 5, 7) + 100])
    trees = [pg.random_spanning_tree(e, seed=s) for s in range(10)]
    for m in trees:
        assert _is_forest(e, m) == (True, 2) and m.sum() == 12 - 1 + 5 - 1
    np.testing.assert_array_equal(pg.random_spanning_tree(e, seed=3), trees[3])
    assert len({m.tobytes() for m in trees}) > 5


def test_weights_and_pruning_helpers():
    u = np.array([0.0, 1.0, 2.0, np.inf])
    np.testing.assert_allclose(pg.weights_from_uncertainty(u, 0.5), [1.0, np.exp(-0.5), np.exp(-1.0), 0.0])
    np.testing.assert_allclose(pg.weights_from_uncertainty(u, 0.0), [1.0, 1.0, 1.0, 0.0])
    assert np.isfinite(pg.weights_from_uncertainty(np.array([-1e4]), 1.0)).all()
    with pytest.raises(ValueError, match="u: NaN"):
        pg.weights_from_uncertainty(np.array([0.0, np.nan]))
    with pytest.raises(ValueError, match="gamma"):
        pg.weights_from_uncertainty(u, -1.0)
    np.testing.assert_array_equal(pg.prune_by_threshold(np.array([0.1, 0.5, 0.9, np.nan]), 0.5), [1, 1, 0, 0])


def test_global_rotation_error_aligns_the_gauge():
    rng = np.random.default_rng(9)
    gt = g.so3_exp(rng.normal(size=(7, 3)))
    G = g.so3_exp(rng.normal(size=3))
    assert re_.global_rotation_error_deg(G @ gt, gt).max() < 1e-6  # world-from-camera: left gauge
    assert re_.global_rotation_error_deg(gt @ G, gt, frame="camera_from_world").max() < 1e-6
    assert re_.global_rotation_error_deg(gt @ G, gt).max() > 1.0  # wrong side is not a gauge
    # a single wrong node among many: its error is close to the perturbation
    est = gt.copy()
    est[3] = g.axis_angle_to_matrix(np.array([0.0, 0, 1]), 10.0) @ gt[3]
    err = re_.global_rotation_error_deg(G @ est, gt)
    assert err[3] == pytest.approx(10.0 * 6 / 7, abs=0.3) and np.delete(err, 3).max() < 2.0


def test_input_validation_names_the_field():
    R = np.tile(np.eye(3), (2, 1, 1))
    e = np.array([[0, 1], [1, 2]])
    with pytest.raises(ValueError, match="edges"):
        pg.average_rotations(np.zeros((2, 3), dtype=int), R)
    with pytest.raises(ValueError, match="self-loop"):
        pg.average_rotations(np.array([[0, 1], [2, 2]]), R)
    with pytest.raises(ValueError, match="relative_rotations: expected shape"):
        pg.average_rotations(e, R[:1])
    with pytest.raises(ValueError, match="relative_rotations: edge 1 is not a rotation"):
        pg.average_rotations(e, np.stack([np.eye(3), 2 * np.eye(3)]))
    with pytest.raises(ValueError, match="weights"):
        pg.average_rotations(e, R, [1.0, -1.0])
    with pytest.raises(ValueError, match="solver"):
        pg.average_rotations(e, R, solver="ceres")
    with pytest.raises(ValueError, match="node_ids: edge node 2"):
        pg.average_rotations(e, R, node_ids=[0, 1])
    with pytest.raises(ValueError, match="node_ids: ids must be unique"):
        pg.average_rotations(e, R, node_ids=[0, 1, 2, 2])
    with pytest.raises(ValueError, match="max_iterations"):
        pg.average_rotations(e, R, max_iterations=0)
    with pytest.raises(ValueError, match="gnc_threshold_deg"):
        pg.average_rotations(e, R, solver="gnc_tls", gnc_threshold_deg=0.0)
    with pytest.raises(ValueError, match="u: expected shape"):
        pg.uncertainty_spanning_tree(e, [0.1])


def test_fair_rotation_errors_same_nodes_unlocalised_180_and_robust_gauge():
    from geocond_core.geometry import axis_angle_to_matrix
    from geocond_core.evaluation.rotation_errors import coverage_summary, fair_rotation_errors

    rng = np.random.default_rng(5)
    N = 6
    R_cw = axis_angle_to_matrix(rng.normal(size=(N, 3)), rng.uniform(10, 80, N))
    edges = np.array([(i, j) for i in range(N) for j in range(i + 1, N)])
    R_rel = np.stack([R_cw[j] @ R_cw[i].T for i, j in edges])
    gt_w = np.swapaxes(R_cw, -1, -2)
    nodes = np.arange(N)
    touching5 = (edges == 5).any(1)
    bad = R_rel.copy()
    bad[touching5] = axis_angle_to_matrix(np.tile([1.0, 0, 0], (int(touching5.sum()), 1)),
                                          np.full(int(touching5.sum()), 90.0)) @ bad[touching5]
    # node 5's edges pruned: it is charged 180, the others are exact
    e = fair_rotation_errors(edges, bad, np.where(touching5, 0.0, 1.0), gt_w, nodes)
    np.testing.assert_allclose(e[:5], 0.0, atol=1e-6)
    assert e[5] == 180.0
    s = coverage_summary(e)
    assert s["n"] == N and s["localised"] == 5 / 6 and s["within_5"] == 5 / 6
    # node 5 kept but placed 90 deg off by a tree of its bad edges: the robust gauge does not let it
    # tilt the well-placed nodes' errors
    w = np.where(touching5, 0.0, 1.0)
    w[np.flatnonzero(touching5)[0]] = 1.0
    e2 = fair_rotation_errors(edges, bad, w, gt_w, nodes)
    np.testing.assert_allclose(e2[:5], 0.0, atol=1e-6)
    assert abs(e2[5] - 90.0) < 1e-4
    # nothing used: every node unlocalised
    assert (fair_rotation_errors(edges, R_rel, np.zeros(len(edges)), gt_w, nodes) == 180.0).all()
