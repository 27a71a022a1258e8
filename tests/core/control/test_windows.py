"""geocond_core.control.windows: batch windows and the eviction window against brute force."""

from __future__ import annotations

import pytest

from geocond_core.control.windows import BatchWindow, EvictionWindow


@pytest.mark.parametrize("size,stride", [(2, 1), (3, 2), (5, 2), (3, 3), (2, 4)])
def test_window_matches_brute_force(size, stride):
    n = 23
    w = BatchWindow(size, stride)
    got = [b for b in (w.add(k) for k in range(n)) if b is not None]
    expected = [list(range(s, s + size)) for s in range(0, n - size + 1, stride)]
    assert got == expected
    assert len(w.frames) <= size


def test_window_reset_starts_a_new_batch_at_the_next_keyframe():
    w = BatchWindow(3, 2)
    assert [w.add(k) for k in range(4)] == [None, None, [0, 1, 2], None]
    w.reset()
    assert [w.add(k) for k in range(4, 8)] == [None, None, [4, 5, 6], None]


@pytest.mark.parametrize("size,stride", [(2, 1), (3, 2), (5, 2), (4, 4)])
def test_fifo_eviction_reproduces_the_window(size, stride):
    plain, fifo = BatchWindow(size, stride), EvictionWindow(size, stride, "fifo")
    for k in range(20):
        assert fifo.add(k, 100 + k) == plain.add(k)


def test_uncertainty_eviction_drops_the_frame_with_uncertain_edges():
    w = EvictionWindow(3, 1, "uncertainty")
    assert [w.add(f"f{k}", k) for k in range(3)] == [None, None, ["f0", "f1", "f2"]]
    for i, j, u in ((0, 1, 5.0), (1, 2, 5.0), (0, 2, 0.1)):
        w.observe_edge(i, j, u=u)
    assert w.add("f3", 3) == ["f0", "f2", "f3"]  # frame 1 has the highest mean u
    assert w.buffer.evicted == [1] and w.evicted == 1
    with pytest.raises(ValueError, match="eviction policy"):
        EvictionWindow(3, 1, "most_pretty")


def test_window_rejects_bad_parameters():
    with pytest.raises(ValueError, match="batch_size"):
        BatchWindow(1, 1)
    with pytest.raises(ValueError, match="stride"):
        BatchWindow(3, 0)
    with pytest.raises(ValueError, match="batch_size"):
        EvictionWindow(1, 1, "fifo")
    with pytest.raises(ValueError, match="frame_id"):
        EvictionWindow(3, 1, "fifo").add("x")


def test_eviction_window_reset_forgets_the_stream_and_keeps_the_policy():
    w = EvictionWindow(2, 2, "fifo")
    assert [w.add(k, k) for k in range(4)] == [None, [0, 1], None, [2, 3]]
    w.reset()
    assert w.items == {} and len(w.buffer) == 0
    assert [w.add(k, k) for k in range(10, 13)] == [None, [10, 11], None]  # a new stream: first fill publishes
