"""geocond_core.control.edge_graph: one lowest-u-per-pair rule for the live graph and the run summary."""

from __future__ import annotations

import numpy as np
import pytest

from geocond_core.control.edge_graph import INT64_MAX, EdgeGraph, fuses_refined, is_better, lowest_per_pair, pair_key
from geocond_core.geometry import so3_exp


def _stream(seed: int, n: int = 60, frames: int = 6):
    rng = np.random.default_rng(seed)
    fid = rng.integers(0, frames, (n, 2))
    fid = fid[fid[:, 0] != fid[:, 1]]
    u = rng.choice([0.1, 0.2, 0.3, 0.5], len(fid))  # few values: many ties
    return fid, u


def _brute(fid: np.ndarray, score: np.ndarray) -> list[int]:
    """The first occurrence of the minimum finite score of every pair, by search."""
    keep = []
    for key in {tuple(sorted(p)) for p in fid.tolist()}:
        idx = [k for k, p in enumerate(fid.tolist()) if tuple(sorted(p)) == key and score[k] < np.inf]
        if idx:
            keep.append(min(idx, key=lambda k: (score[k], k)))
    return sorted(keep)


@pytest.mark.parametrize("seed", range(5))
def test_lowest_per_pair_matches_brute_force(seed):
    fid, u = _stream(seed)
    score = np.where(np.random.default_rng(seed + 100).random(len(u)) < 0.2, np.inf, u)  # some out
    assert lowest_per_pair(fid, score).tolist() == _brute(fid, score)


@pytest.mark.parametrize("seed", range(5))
def test_live_graph_keeps_what_the_summary_keeps(seed):
    """The pose_graph node's incremental choice == the run summary's choice on the same stream."""
    fid, u = _stream(seed)
    rng = np.random.default_rng(seed)
    R = np.stack([so3_exp(rng.normal(size=3) * 0.3) for _ in range(len(fid))])
    g = EdgeGraph()
    for (i, j), r, uk in zip(fid.tolist(), R, u):
        g.add(i, j, r, float(np.exp(-uk)), float(uk))
    keep = lowest_per_pair(fid, u)
    assert sorted(g.edges) == sorted(pair_key(*fid[k]) for k in keep)
    for k in keep:
        i, j = fid[k]
        R_kept, w, u_kept = g.edges[pair_key(i, j)]
        assert u_kept == u[k] and w == pytest.approx(np.exp(-u[k]))
        assert np.allclose(R_kept, R[k] if i < j else R[k].T)  # stored i < j, a reversed edge inverted


def test_rule_ties_nan_and_refusals():
    assert is_better(0.1, None) and is_better(0.1, 0.2)
    assert not is_better(0.2, 0.2) and not is_better(0.3, 0.2)  # first one kept on ties
    assert not is_better(float("nan"), None) and not is_better(float("nan"), 0.2)
    g = EdgeGraph()
    eye = np.eye(3)
    assert g.add(1, 2, eye, 1.0, 0.5) and not g.add(2, 1, eye, 1.0, 0.5) and g.add(2, 1, eye, 1.0, 0.4)
    assert g.edges[(1, 2)][2] == 0.4
    assert not g.add(3, 3, eye, 1.0, 0.1)  # self edge
    assert not g.add(3, 4, eye, 0.0, 0.1)  # pruned (weight 0)
    assert not g.add(3, 4, np.full((3, 3), np.nan), 1.0, 0.1)
    assert not g.add(3, 4, eye, float("inf"), 0.1)
    with pytest.raises(ValueError, match="int64 range"):
        g.add(0, INT64_MAX + 1, eye, 1.0, 0.1)


def test_window_keeps_the_most_recently_touched_frames():
    g = EdgeGraph(window=3)
    eye = np.eye(3)
    for i, j in ((0, 1), (1, 2), (2, 3)):
        assert g.add(i, j, eye, 1.0, 0.1)
    assert set(g.node_order) == {1, 2, 3} and sorted(g.edges) == [(1, 2), (2, 3)]
    nodes, edges, R, w = g.arrays()
    assert nodes.tolist() == [1, 2, 3] and edges.tolist() == [[1, 2], [2, 3]] and R.shape == (2, 3, 3)
    assert w.tolist() == [1.0, 1.0]


def test_full_arrays_keep_the_edge_as_received():
    g = EdgeGraph()
    T = np.eye(4)
    T[:3, 3] = (1.0, 2.0, 3.0)
    cov = np.eye(6) * 0.01
    assert g.add(5, 4, T[:3, :3], 0.5, 0.2, (T, cov, 7))
    assert g.add(1, 2, np.eye(3), 1.0, 0.1)  # no full pose: not in full_arrays
    fids, Ts, covs, batch, w = g.full_arrays()
    assert fids.tolist() == [[5, 4]] and np.allclose(Ts[0], T) and np.allclose(covs[0], cov)
    assert batch.tolist() == [7] and w.tolist() == [0.5]
    empty = EdgeGraph().full_arrays()
    assert [a.shape for a in empty] == [(0, 2), (0, 4, 4), (0, 6, 6), (0,), (0,)]


def test_full_pose_measurements_are_kept_per_pair_and_batch():
    g = EdgeGraph()
    cov = np.eye(6) * 0.01
    T = [np.eye(4) for _ in range(4)]
    for k, Tk in enumerate(T):
        Tk[0, 3] = k + 1.0
    assert g.add(1, 2, np.eye(3), 1.0, 0.3, (T[0], cov, 0))
    assert g.add(2, 1, np.eye(3), 0.5, 0.5, (T[1], cov, 1))  # the same pair from another batch: kept too
    assert not g.add(1, 2, np.eye(3), 1.0, 0.4, (T[2], cov, 0))  # batch 0 already gave it a lower u
    assert g.add(1, 2, np.eye(3), 0.8, 0.2, (T[3], cov, 0))  # ... and now a lower one: replaces it
    fids, Ts, _, batch, w = g.full_arrays()
    assert fids.tolist() == [[1, 2], [2, 1]] and batch.tolist() == [0, 1] and w.tolist() == [0.8, 0.5]
    assert Ts[:, 0, 3].tolist() == [4.0, 2.0]
    assert list(g.edges) == [(1, 2)] and g.edges[(1, 2)][2] == 0.2  # the rotation store: lowest u per pair
    g = EdgeGraph(window=2)
    assert g.add(1, 2, np.eye(3), 1.0, 0.3, (T[0], cov, 0)) and g.add(1, 2, np.eye(3), 1.0, 0.1, (T[1], cov, 1))
    assert g.add(3, 4, np.eye(3), 1.0, 0.5, (T[2], cov, 1))  # frames 1, 2 leave the window, with both batches' edges
    fids, _, _, batch, _ = g.full_arrays()
    assert fids.tolist() == [[3, 4]] and batch.tolist() == [1]


def test_joining_edges_is_the_lowest_score_forest_between_the_kept_components():
    from geocond_core.control.edge_graph import joining_edges

    fid = np.array([[0, 1], [1, 2], [3, 4], [2, 3], [0, 3], [4, 5], [1, 3], [6, 7]])
    kept = np.array([0, 1, 2])  # components {0, 1, 2}, {3, 4}; 5, 6, 7 alone
    score = np.array([0, 0, 0, 2.0, 1.0, 3.0, 0.5, np.inf])
    # {0,1,2} - {3,4}: (1, 3) at 0.5 first, then (0, 3) and (2, 3) close cycles; (4, 5) joins 5; (6, 7) never (inf)
    assert joining_edges(fid, kept, score).tolist() == [5, 6]
    assert joining_edges(fid, np.zeros(0, np.int64), np.zeros(len(fid))).tolist() == [0, 1, 2, 3, 5, 7]
    assert joining_edges(np.zeros((0, 2), np.int64), np.zeros(0, np.int64), np.zeros(0)).tolist() == []



def test_join_candidates_place_unconnected_frames_without_moving_the_others():
    g = EdgeGraph()
    R = so3_exp(np.array([0.0, 0.1, 0.0]))
    assert g.add(0, 1, R, 0.9, 0.1) and g.add(1, 2, R, 0.9, 0.1)
    assert g.add_candidate(3, 2, R, 2.0)  # stored as (2, 3) with R^T
    assert not g.add_candidate(2, 3, R, 2.5)  # the lower u stays
    assert g.add_candidate(2, 3, R, 1.5) and g.candidates[(2, 3)][1] == 1.5
    assert g.add_candidate(0, 2, R, 0.5)  # its pair's frames are connected already: never joins
    assert not g.add_candidate(4, 4, R, 0.1) and not g.add_candidate(4, 5, R, float("nan"))
    nodes, edges, _, w = g.arrays()
    assert nodes.tolist() == [0, 1, 2] and edges.tolist() == [[0, 1], [1, 2]]
    nodes, edges, Rs, w = g.arrays(join=True)
    assert nodes.tolist() == [0, 1, 2, 3] and edges.tolist() == [[0, 1], [1, 2], [2, 3]]
    assert np.allclose(Rs[2], R) and w[2] == pytest.approx(np.exp(-1.5))
    w_small = EdgeGraph()
    w_small.add(0, 1, R, 0.9, 0.1)
    w_small.add_candidate(1, 2, R, 1e4)  # exp(-u) underflows: the forest edge keeps a positive weight
    assert w_small.arrays(join=True)[3][1] == 1e-12
    win = EdgeGraph(window=2)
    win.add(0, 1, R, 0.9, 0.1)
    win.add_candidate(1, 2, R, 1.0)  # touches 1 and 2: frame 0 leaves the window, with its edge
    assert win.edges == {} and list(win.candidates) == [(1, 2)]


def test_fuses_refined_follows_the_nodes_modes():
    from geocond_core.control.decisions import KEEP, PRUNE, REFINE

    refined = np.array([True, True, True, False])
    decision = np.array([REFINE, KEEP, PRUNE, REFINE], np.uint8)
    assert fuses_refined(refined, decision).tolist() == [True, False, False, False]
    assert fuses_refined(refined, decision, mode="full").tolist() == [True, True, True, False]
    assert not fuses_refined(refined, decision, use_refined=False, mode="full").any()
    assert bool(fuses_refined(True, int(REFINE))) and not bool(fuses_refined(True, int(KEEP)))
