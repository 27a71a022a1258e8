"""Tests of geocond_core.experiments.viewsets: edge weights, per-method solves, the pose-graph experiment."""

from __future__ import annotations

import json

import numpy as np
import pytest

from geocond_core.backbones.classical import ClassicalBackbone
from geocond_core.experiments.curation import fit_failure_calibration
from geocond_core.learn.features import all_pairs
from geocond_core.geometry import axis_angle_to_matrix, relative_poses, rotation_error_deg
from geocond_core.learn.teachers import pairwise_edges
from geocond_core.learn.train import TrainConfig, train_head
from geocond_core.experiments.viewsets import METHODS, PairPasses, ViewSet, ViewSetConfig, method_weights, pairwise_passes, posegraph_experiment, render_view_set, solve_view_set
from geocond_core.reports.viewsets import write_posegraph_report
from synthetic_table import synthetic_table


def _rand_rot(rng, n, deg):
    ax = rng.normal(size=(n, 3))
    return axis_angle_to_matrix(ax / np.linalg.norm(ax, axis=1, keepdims=True), np.full(n, deg))


def _synthetic_view_set(seed: int, n: int = 6, noise_deg: float = 2.0, outliers: int = 2, invalid: int = 1):
    """Known global rotations; edges with noise of random size, planted outliers, invalid edges."""
    rng = np.random.default_rng(seed)
    R = _rand_rot(rng, n, 90.0) @ _rand_rot(rng, n, 30.0)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = rng.normal(size=(n, 3))
    pairs = all_pairs(n)
    P = len(pairs)
    Rij = relative_poses(T, pairs)[:, :3, :3]
    sigma = noise_deg * rng.uniform(0.1, 3.0, P)  # heteroscedastic noise
    Rij = np.stack([axis_angle_to_matrix(a / np.linalg.norm(a), s) @ r
                    for a, s, r in zip(rng.normal(size=(P, 3)), np.abs(rng.normal(0, sigma)), Rij)])
    bad = rng.choice(P, outliers + invalid, replace=False)
    Rij[bad[:outliers]] = _rand_rot(rng, outliers, 70.0) @ Rij[bad[:outliers]]
    valid = np.ones(P, bool)
    valid[bad[outliers:]] = False
    Rij[~valid] = np.eye(3)
    rot_err = rotation_error_deg(Rij, relative_poses(T, pairs)[:, :3, :3])
    passes = PairPasses(pairs, np.zeros((P, 7)), np.zeros((P, 7)), Rij, np.zeros((P, 3)), valid,
                        np.full(P, 100), np.ones(P))
    u = np.log1p(rot_err) + 0.1 * rng.random(P)  # an informative score
    return ViewSet(seed, seed, np.arange(n), T, passes, np.where(valid, rot_err, 180.0), rot_err, u), bad[:outliers]


def test_method_weights_structure():
    vs, _ = _synthetic_view_set(0)
    w = method_weights(vs, gamma_u=1.0, slope_native=2.0)
    assert set(w) == set(METHODS)
    v = vs.passes.valid
    for name, x in w.items():
        assert x.shape == v.shape and (x[~v] == 0).all() and (x >= 0).all(), name
    assert w["geocond_tree"].sum() == vs.n_nodes - 1 and w["random_tree"].sum() == vs.n_nodes - 1
    # exp(-gamma u), normalised: ratios are exp(-gamma (u_a - u_b))
    a, b = np.flatnonzero(v)[:2]
    assert w["geocond"][a] / w["geocond"][b] == pytest.approx(np.exp(-(vs.u[a] - vs.u[b])))
    assert w["geocond"].max() == pytest.approx(1.0)
    np.testing.assert_array_equal(w["native"][v], 1.0)  # native score is constant (zeros) here
    with pytest.raises(ValueError, match="score the view set"):
        method_weights(ViewSet(0, 0, vs.frames, vs.gt_cam_from_world, vs.passes, vs.rot_err, vs.pose_err,
                               np.full(len(v), np.nan)), 1.0, 1.0)


@pytest.mark.parametrize("seed", range(4))
def test_oracle_and_informative_weights_beat_uniform_on_known_noise(seed):
    vs, _ = _synthetic_view_set(seed)
    errs = solve_view_set(vs, method_weights(vs, gamma_u=2.0, slope_native=1.0))
    assert all(e.shape == (vs.n_nodes,) and np.isfinite(e).all() for e in errs.values())
    assert errs["oracle"].mean() < errs["uniform"].mean()
    assert errs["geocond"].mean() < errs["uniform"].mean()
    assert errs["gnc"].mean() < errs["uniform"].mean()  # the 70-degree outliers are rejected
    assert errs["gnc_geocond"].mean() <= errs["gnc"].mean() + 0.5


def test_pairwise_passes_are_the_independent_two_view_edges():
    cfg = ViewSetConfig(family="indoor", n_sets=1, n_views=4, frames_per_scene=6, width=160, height=120, seed=3)
    seq, frames, _ = render_view_set(cfg, 0)
    assert len(seq) == 4 and (np.diff(frames) > 0).all()
    bb = ClassicalBackbone()
    images = list(seq.images)
    passes = pairwise_passes(bb, images, seq.K)
    ref = pairwise_edges(bb, images, seq.K)
    np.testing.assert_array_equal(passes.valid, ref.valid)
    np.testing.assert_allclose(passes.rotations[ref.valid], ref.rotations[ref.valid], atol=1e-9)
    np.testing.assert_array_equal(passes.num_inliers, ref.num_inliers)
    assert passes.phi.shape == (6, 7) and np.isfinite(passes.phi).all() and np.isfinite(passes.psi).all()
    with pytest.raises(ValueError, match="pairs"):
        pairwise_passes(bb, images, seq.K, pairs=np.array([[1, 0]]))


def test_posegraph_experiment_end_to_end(tmp_path):
    table = synthetic_table()
    model = train_head(table, TrainConfig(teacher="gt", max_epochs=20, patience=5)).model
    cal = fit_failure_calibration(model, table, tau_deg=10.0)
    cfg = ViewSetConfig(family="indoor", n_sets=3, width=160, height=120, n_boot=50, seed=1)
    res = posegraph_experiment(model, cal, cfg)
    assert res["n_sets"] == 3 and res["n_nodes"] == 18
    assert res["gamma_u"] == pytest.approx(cal.geocond.a) and res["slope_native"] == pytest.approx(cal.native.a)
    for m in METHODS:
        r = res["methods"][m]
        # fair accounting: every method scored on all 18 nodes (unlocalised ones at 180 deg)
        assert r["low"] <= r["median"] <= r["high"] and r["n"] == 18
        assert 0.0 <= r["within_5"] <= r["within_10"] <= r["localised"] <= 1.0
    assert res["n_nodes_unconstrained"] == int(np.sum(res["_node_errors"]["uniform"] >= 180.0))
    assert res["methods"]["oracle"]["mean"] < res["methods"]["uniform"]["mean"]
    assert res["methods"]["gnc"]["median"] <= res["methods"]["uniform"]["median"] + 1e-9 or \
        res["methods"]["gnc"]["mean"] <= res["methods"]["uniform"]["mean"] + 1e-9
    paths = write_posegraph_report(tmp_path, res)
    text = paths["report"].read_text()
    assert "GeoCond-selected tree" in text and "oracle weights" in text
    assert json.loads(paths["metrics"].read_text())["n_sets"] == 3
    assert paths["posegraph"].stat().st_size > 0


def test_view_set_config_validation():
    with pytest.raises(ValueError, match="features"):
        ViewSetConfig(features="triple")
    with pytest.raises(ValueError, match="n_views"):
        ViewSetConfig(n_views=2)
    with pytest.raises(ValueError, match="gamma"):
        ViewSetConfig(gamma=-1.0)
