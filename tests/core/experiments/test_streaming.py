"""Tests of geocond_core.experiments.streaming: bounded buffer, eviction policies, selection helpers."""

from __future__ import annotations

import json

import numpy as np
import pytest

from geocond_core.experiments.curation import fit_failure_calibration
from geocond_core.experiments.streaming import StreamingConfig, streaming_experiment
from geocond_core.control.frame_buffer import POLICY_NAMES, FrameBuffer, largest_gap, make_eviction_policy, offline_min_u_selection, run_buffer
from geocond_core.reports.streaming import write_streaming_report
from geocond_core.learn.train import TrainConfig, train_head
from synthetic_table import synthetic_table


def _random_scores(M: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)

    def sym():
        A = rng.random((M, M))
        return (A + A.T) / 2

    return {k: sym() for k in ("u", "native", "p_geocond", "p_native", "overlap")}


# --------------------------------------------------------------------------- buffer invariants
@pytest.mark.parametrize("name", [n for n in POLICY_NAMES if n != "reservoir"])
@pytest.mark.parametrize("capacity", [1, 2, 5])
def test_buffer_is_bounded_and_never_drops_the_newest(name, capacity):
    M = 60
    sc = _random_scores(M, seed=capacity)
    kw = {"k": 3} if name == "uniform" else {}
    buf = FrameBuffer(capacity, name, **kw)
    for t in range(M):
        evicted = buf.push(t, {g: {k: v[t, g] for k, v in sc.items()} for g in buf.frame_ids})
        assert len(buf) <= capacity
        assert buf.newest == t and t in buf
        assert evicted != t
        assert (evicted is None) == (t < capacity)
    assert buf.n_seen == M and len(buf.evicted) == M - capacity
    # edges of evicted frames are forgotten
    assert all(i in buf and j in buf for i, j in buf._edges)


def test_uncertainty_eviction_is_the_argmax_of_mean_u():
    M, cap = 40, 6
    sc = _random_scores(M, seed=1)
    u = sc["u"]
    buf = FrameBuffer(cap, "uncertainty")
    for t in range(M):
        before = list(buf.frame_ids) + [t]
        evicted = buf.push(t, {g: {"u": u[t, g]} for g in buf.frame_ids})
        if len(before) > cap:
            mean_u = [np.mean([u[f, g] for g in before if g != f]) for f in before[:-1]]
            assert evicted == before[int(np.argmax(mean_u))]


def test_native_fusion_and_overlap_policies_follow_their_scores():
    for name, key, reduce in (("native", "native", np.mean), ("overlap", "overlap", np.max)):
        buf = FrameBuffer(3, name)
        S = {(0, 1): 0.1, (0, 2): 0.9, (1, 2): 0.2, (0, 3): 0.8, (1, 3): 0.3, (2, 3): 0.1}
        for t in range(4):
            buf.push(t, {g: {key: S[(g, t)]} for g in buf.frame_ids})
        # frame scores over the 4 frames before eviction: 0 -> {0.1, 0.9, 0.8}, 1 -> {0.1, 0.2, 0.3}, 2 -> {.9,.2,.1}
        scores = {f: reduce([v for (a, b), v in S.items() if f in (a, b)]) for f in (0, 1, 2)}
        assert buf.evicted == [max(scores, key=scores.get)]
    buf = FrameBuffer(2, "fusion")
    buf.push(0)
    buf.push(1, {0: {"p_geocond": 0.2, "p_native": 0.2}})
    buf.push(2, {0: {"p_geocond": 0.9, "p_native": 0.1}, 1: {"p_geocond": 0.1, "p_native": 0.9}})
    # means: frame 0 (0.2 + 0.5) / 2, frame 1 (0.2 + 0.5) / 2 -> tie, the first (oldest) wins
    assert buf.evicted == [0]


def test_frames_without_scores_are_kept_and_fifo_fallback():
    buf = FrameBuffer(2, "uncertainty")
    for t in range(3):
        buf.push(t)  # no scores at all: evict the oldest
    assert buf.evicted == [0]
    buf = FrameBuffer(2, "uncertainty")
    buf.push(10)
    buf.push(11)
    buf.push(12, {11: {"u": 5.0}})  # 10 has no scored edge: never preferred
    assert buf.evicted == [11]
    buf.observe_edge(10, 12, u=float("nan"))  # NaN scores are ignored
    assert np.isnan(buf.edge_score(10, 12, "u"))


def test_every_kth_keeps_the_multiples():
    M = 30
    kept = run_buffer("uniform", 11, {}, M, k=3)
    assert set(range(0, M, 3)) <= set(kept.tolist()) and M - 1 in kept
    assert largest_gap(kept, M) == pytest.approx(3 / 29)


def test_fifo_is_a_sliding_window():
    assert run_buffer("fifo", 4, {}, 10).tolist() == [6, 7, 8, 9]


def test_reservoir_is_a_uniform_sample():
    M, cap, runs = 20, 5, 4000
    counts = np.zeros(M)
    dropped_newest = 0
    for r in range(runs):
        buf = FrameBuffer(cap, "reservoir", seed=r)
        for t in range(M):
            if buf.push(t) == t:
                dropped_newest += 1
        counts[list(buf.frame_ids)] += 1
    np.testing.assert_allclose(counts / runs, cap / M, atol=0.03)
    assert dropped_newest > 0  # reservoir sampling must be allowed to reject the arrival


def test_buffer_rejects_misbehaving_policies_and_bad_input():
    class Newest:
        name, may_drop_newest = "bad", False

        def victim(self, buffer):
            return buffer.newest

    buf = FrameBuffer(1, Newest())
    buf.push(0)
    with pytest.raises(RuntimeError, match="newest"):
        buf.push(1)
    with pytest.raises(ValueError, match="capacity"):
        FrameBuffer(0)
    buf = FrameBuffer(3, "fifo")
    buf.push(1)
    with pytest.raises(ValueError, match="already buffered"):
        buf.push(1)
    with pytest.raises(ValueError, match="self-edge"):
        buf.observe_edge(1, 1, u=0.0)


def test_make_eviction_policy():
    assert make_eviction_policy("geocond").name == "uncertainty"
    assert make_eviction_policy("u").key == "u"
    assert make_eviction_policy("uniform", k=4).k == 4
    assert make_eviction_policy("reservoir").may_drop_newest
    assert not any(make_eviction_policy(n).may_drop_newest for n in POLICY_NAMES if n != "reservoir")
    with pytest.raises(ValueError, match="unknown name"):
        make_eviction_policy("newest")
    with pytest.raises(ValueError, match="unexpected parameters"):
        make_eviction_policy("fifo", k=2)
    with pytest.raises(ValueError, match="k: expected"):
        make_eviction_policy("uniform", k=0)


# --------------------------------------------------------------------------- helpers
def test_offline_min_u_finds_the_consistent_block():
    rng = np.random.default_rng(0)
    M = 12
    U = 3.0 + rng.random((M, M))
    block = [1, 4, 5, 9]
    U[np.ix_(block, block)] = 0.1 * rng.random((4, 4))
    U = (U + U.T) / 2
    assert offline_min_u_selection(U, 4).tolist() == block
    assert len(offline_min_u_selection(U, 7)) == 7
    with pytest.raises(ValueError, match="keep"):
        offline_min_u_selection(U, 0)


def test_largest_gap_closed_forms():
    assert largest_gap(range(10), 10) == pytest.approx(1 / 9)
    assert largest_gap([0, 9], 10) == pytest.approx(1.0)
    assert largest_gap([5], 11) == pytest.approx(0.5)
    assert largest_gap([3, 6], 10) == pytest.approx(3 / 9)
    assert largest_gap([], 10) == 1.0


# --------------------------------------------------------------------------- end to end
def test_streaming_experiment_runs_end_to_end(tmp_path):
    table = synthetic_table()
    model = train_head(table, TrainConfig(teacher="gt", max_epochs=20, patience=5)).model
    cal = fit_failure_calibration(model, table, tau_deg=10.0)
    cfg = StreamingConfig(family="indoor", n_streams=1, stream_length=6, width=160, height=120, discards=(0.5,))
    res = streaming_experiment(model, cal, cfg)
    assert set(res["policies"]) == {"uniform", "reservoir", "overlap", "native", "backbone_flag", "fusion",
                                    "uncertainty", "offline"}
    for pol, row in res["policies"].items():
        r = row["0.5"]
        assert r["kept"] == 3 and r["n_pairs"] == 3  # one 3-frame pass: 3 pairs
        assert 0 <= r["median_err"] <= 180 and 0 < r["gap"] <= 1
    assert res["full"]["n_pairs"] == 15
    paths = write_streaming_report(tmp_path, res)
    text = paths["report"].read_text()
    assert "GeoCond u-eviction" in text and "Backbone flag, then native" in text and paths["streaming"].stat().st_size > 0
    assert json.loads(paths["metrics"].read_text())["n_streams"] == 1
