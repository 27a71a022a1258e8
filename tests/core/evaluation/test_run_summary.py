"""The run summary: errors against ground truth, policies, rotation averaging of the edge stream."""

from __future__ import annotations

import numpy as np

from geocond_core.geometry import axis_angle_to_matrix, make_se3
from geocond_core.control.decisions import KEEP, PRUNE, REFINE
from geocond_core.evaluation.run_summary import summarize_run


def _stream(seed: int = 0):
    rng = np.random.default_rng(seed)
    N = 8
    R = axis_angle_to_matrix(rng.normal(size=(N, 3)), rng.uniform(5, 60, N))
    gt = {i: make_se3(R[i], rng.normal(size=3)) for i in range(N)}
    pairs = np.array([(i, j) for i in range(N) for j in range(i + 1, min(N, i + 4))])
    T = np.stack([gt[j] @ np.linalg.inv(gt[i]) for i, j in pairs])
    return gt, pairs, T


def _edges(pairs, T, u, decision, refined_T=None):
    P = len(pairs)
    return {"batch_id": np.zeros(P, np.int64), "frame_ids": pairs, "T_ff": T,
            "T_refined": T if refined_T is None else refined_T, "refined": np.ones(P, bool), "u": u,
            "weight": np.where(decision == PRUNE, 0.0, np.exp(-u)), "decision": decision,
            "features": np.zeros((P, 7))}


def test_exact_edges_give_zero_errors():
    gt, pairs, T = _stream()
    s = summarize_run(_edges(pairs, T, np.zeros(len(pairs)), np.full(len(pairs), KEEP, np.uint8)), gt)
    assert s["median_err_ff"] < 1e-6
    assert s["auc30"]["ff"] == s["auc30"]["ba"] == s["auc30"]["gate"] == 100.0
    assert s["rotation_averaging_median_deg"]["uniform"] < 1e-4


def test_weights_remove_a_corrupted_edge():
    gt, pairs, T = _stream(1)
    bad = T.copy()
    bad[3, :3, :3] = axis_angle_to_matrix(np.array([1.0, 0, 0]), np.array(90.0)) @ bad[3, :3, :3]
    u = np.zeros(len(pairs))
    u[3] = 10.0
    decision = np.full(len(pairs), KEEP, np.uint8)
    decision[3] = PRUNE
    s = summarize_run(_edges(pairs, bad, u, decision), gt)
    ra = s["rotation_averaging_median_deg"]
    assert ra["uniform"] > 1.0 and ra["geocond"] < 1e-4
    assert s["ause"]["geocond"] < 1e-9  # u ranks the one bad edge first


def test_gate_uses_the_refined_pose_only_where_refine():
    gt, pairs, T = _stream(2)
    noisy = T.copy()
    noisy[:, :3, :3] = axis_angle_to_matrix(np.tile([0, 0, 1.0], (len(T), 1)), np.full(len(T), 40.0)) @ T[:, :3, :3]
    decision = np.full(len(pairs), KEEP, np.uint8)
    decision[::2] = REFINE
    s = summarize_run(_edges(pairs, noisy, np.zeros(len(pairs)), decision, refined_T=T), gt)
    assert s["auc30"]["ff"] == 0.0 and s["auc30"]["ba"] == 100.0
    assert abs(s["auc30"]["gate"] - 100.0 * (decision == REFINE).mean()) < 1e-9


def test_fair_accounting_same_frames_unlocalised_at_180_and_coverage():
    gt, pairs, T = _stream(3)
    u = np.zeros(len(pairs))
    decision = np.full(len(pairs), KEEP, np.uint8)
    touching7 = (pairs == 7).any(1)
    decision[touching7] = PRUNE  # GeoCond prunes every edge of frame 7: it is left unlocalised
    s = summarize_run(_edges(pairs, T, u, decision), gt)
    ra = s["rotation_averaging"]
    assert s["n_frames"] == 8 and all(r["n"] == 8 for r in ra.values())
    assert "uniform_unflagged" not in ra  # no lost flags given
    assert ra["uniform"]["within_5"] == 1.0 and ra["uniform"]["localised"] == 1.0
    assert ra["geocond"]["localised"] == 7 / 8 and ra["geocond"]["within_5"] == 7 / 8
    assert ra["geocond"]["mean"] > 180.0 / 8 - 1e-6  # the unlocalised frame is charged 180 deg
    assert ra["oracle"]["median"] < 1e-4
    # joining the components with the lowest-u pruned edge places frame 7 and moves nothing else
    assert ra["geocond_joined"]["localised"] == 1.0 and ra["geocond_joined"]["within_5"] == 1.0


def test_joined_components_keep_the_estimates_of_the_localised_frames():
    from geocond_core.evaluation.run_summary import pose_graph_errors

    gt, pairs, T = _stream(4)
    R = T[:, :3, :3].copy()
    touching7 = (pairs == 7).any(1)
    R[touching7] = axis_angle_to_matrix(np.array([0, 1.0, 0]), np.array(25.0)) @ R[touching7]  # bad edges to 7
    rng = np.random.default_rng(0)
    R[~touching7] = axis_angle_to_matrix(rng.normal(size=(int((~touching7).sum()), 3)),
                                         rng.uniform(0, 2, int((~touching7).sum()))) @ R[~touching7]  # noise
    u = np.where(touching7, 5.0 + np.arange(len(pairs)), 0.1)
    weight = np.where(touching7, 0.0, np.exp(-u))
    nodes, errs = pose_graph_errors(pairs, R, gt, u=u, weight=weight, native=np.zeros(len(pairs)))
    seven = nodes == 7
    assert errs["geocond"][seven] == 180.0 and errs["geocond_joined"][seven] < 60.0
    # a forest joining the components: every other frame keeps its estimate (same alignment gauge up to noise)
    np.testing.assert_allclose(errs["geocond_joined"][~seven], errs["geocond"][~seven], atol=0.5)


def test_backbone_flag_baseline_and_unflagged_scores():
    from geocond_core.evaluation.run_summary import backbone_flag_score

    gt, pairs, T = _stream(4)
    bad = T.copy()
    worst = np.flatnonzero((pairs == 5).any(1))  # frame 5 placed wrongly in batch 0, flagged lost there
    bad[worst, :3, :3] = axis_angle_to_matrix(np.tile([0, 1.0, 0], (len(worst), 1)), np.full(len(worst), 70.0)) \
        @ bad[worst, :3, :3]
    edges = _edges(pairs, bad, np.zeros(len(pairs)), np.full(len(pairs), KEEP, np.uint8))
    edges["features"][:, 6] = np.linspace(-1.0, -0.5, len(pairs))
    s = summarize_run(edges, gt, lost={0: {5: True}})
    assert s["n_flagged_edges"] == len(worst)
    assert s["ause"]["backbone_flag"] < 1e-9  # the flag ranks exactly the broken edges first
    assert s["ause_unflagged"]["n"] == len(pairs) - len(worst)
    ra = s["rotation_averaging"]
    assert ra["uniform_unflagged"]["localised"] == 7 / 8  # frame 5 has no unflagged edge
    assert ra["uniform"]["localised"] == 1.0 and ra["uniform"]["median"] > ra["uniform_unflagged"]["median"]
    score = backbone_flag_score(np.array([False, True, False]), np.array([0.9, -1.0, 0.1]))
    assert np.argsort(-score).tolist() == [1, 0, 2]


def test_geocond_fuses_the_nodes_rotation_and_the_baselines_every_refined_one():
    """GeoCond's methods fuse what the pose_graph node fuses (refined for refined REFINE edges, feed-forward
    for the rest, KEEP included: ``fuses_refined``); the baselines the refined rotation of every refined edge."""
    gt, pairs, T = _stream(5)
    noisy = T.copy()
    noisy[:, :3, :3] = axis_angle_to_matrix(np.tile([0, 0, 1.0], (len(T), 1)), np.full(len(T), 3.0)) @ T[:, :3, :3]
    noisy[::3, :3, :3] = T[::3, :3, :3]  # a third of the feed-forward rotations exact: the others 3 deg off
    P = len(pairs)
    refine_all = _edges(pairs, noisy, np.zeros(P), np.full(P, REFINE, np.uint8), refined_T=T)
    ra = summarize_run(refine_all, gt)["rotation_averaging_median_deg"]
    assert ra["geocond"] < 1e-4 and ra["uniform"] < 1e-4  # every edge refined and REFINE: exact for all
    keep_all = _edges(pairs, noisy, np.zeros(P), np.full(P, KEEP, np.uint8), refined_T=T)
    ra = summarize_run(keep_all, gt)["rotation_averaging_median_deg"]
    assert ra["geocond"] > 0.1  # KEEP: the node fuses the feed-forward rotations
    assert ra["uniform"] < 1e-4 and ra["native"] < 1e-4 and ra["oracle"] < 1e-4  # baselines: BA's where it ran
    keep_all["refined"][:] = False  # BA never ran: everybody fuses the feed-forward rotations
    ra = summarize_run(keep_all, gt)["rotation_averaging_median_deg"]
    assert ra["uniform"] > 0.1 and abs(ra["geocond"] - ra["uniform"]) < 1e-6
