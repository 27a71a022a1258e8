"""Batches of S keyframes from a stream (the ``batcher`` node's step 5), ROS-free.

:class:`BatchWindow`: batch ``b`` holds keyframes ``b * stride .. b * stride + size - 1``
(``stride < size`` overlaps, ``stride = size`` disjoint, ``stride > size`` skips keyframes).
:class:`EvictionWindow`: a bounded :class:`geocond_core.experiments.streaming.FrameBuffer` of ``size``
frames whose eviction policy drops one frame on overflow; the buffer (arrival order) is a batch
when it first fills and then after every ``stride`` further keyframes (``fifo`` reproduces
:class:`BatchWindow` for ``stride <= size``). Both take keyframes through ``add(item, frame_id)``
and return the items of a completed batch, else ``None``; items are opaque.
"""

from __future__ import annotations

from collections import deque
from typing import Any

__all__ = ["BatchWindow", "EvictionWindow"]


class BatchWindow:
    """Groups consecutive keyframes into batches of ``size`` whose starts are ``stride`` apart.

    :meth:`add` takes keyframe ``n`` (0, 1, 2, ...) and returns the items of a batch when
    keyframe ``n`` completes one (batch ``b`` = keyframes ``b*stride .. b*stride+size-1``), else
    ``None``. At most ``size`` items are held.
    """

    def __init__(self, size: int, stride: int) -> None:
        if int(size) < 2:
            raise ValueError(f"batch_size: must be >= 2, got {size}")
        if int(stride) < 1:
            raise ValueError(f"stride: must be >= 1, got {stride}")
        self.size, self.stride = int(size), int(stride)
        self.frames: deque[tuple[int, Any]] = deque()
        self.count = 0
        self.next_start = 0

    def add(self, item: Any, frame_id: int | None = None) -> list[Any] | None:
        """Add the next keyframe's ``item`` (``frame_id`` unused: same signature as :class:`EvictionWindow`)."""
        idx = self.count
        self.count += 1
        if idx < self.next_start:
            return None  # between batches (stride > size)
        self.frames.append((idx, item))
        if len(self.frames) < self.size:
            return None
        batch = [it for _, it in self.frames]
        self.next_start += self.stride
        while self.frames and self.frames[0][0] < self.next_start:
            self.frames.popleft()
        return batch

    def reset(self) -> None:
        """Forget the held frames; the next keyframe starts a new batch."""
        self.frames.clear()
        self.next_start = self.count


class EvictionWindow:
    """Batches from a bounded, policy-evicted frame buffer (module docstring).

    ``policy`` / ``options``: :func:`geocond_core.experiments.streaming.make_eviction_policy` arguments; the
    buffer (:class:`geocond_core.experiments.streaming.FrameBuffer`) holds ``size`` frames.
    """

    def __init__(self, size: int, stride: int, policy: str, options: dict[str, Any] | None = None) -> None:
        from geocond_core.control.frame_buffer import FrameBuffer

        if int(size) < 2:
            raise ValueError(f"batch_size: must be >= 2, got {size}")
        if int(stride) < 1:
            raise ValueError(f"stride: must be >= 1, got {stride}")
        self.size, self.stride = int(size), int(stride)
        self.buffer = FrameBuffer(self.size, policy, **(options or {}))
        self.items: dict[int, Any] = {}
        self._since: int | None = None  # keyframes since the last batch (None: none emitted yet)

    @property
    def evicted(self) -> int:
        return len(self.buffer.evicted)

    def add(self, item: Any, frame_id: int | None = None) -> list[Any] | None:
        """Push keyframe ``frame_id`` (required) with ``item``; returns a batch's items or ``None``."""
        if frame_id is None:
            raise ValueError("frame_id: EvictionWindow needs the keyframe's id")
        fid = int(frame_id)
        victim = self.buffer.push(fid)
        self.items[fid] = item
        if victim is not None:
            self.items.pop(victim, None)
        if len(self.buffer) < self.size:
            return None
        if self._since is not None:
            self._since += 1
            if self._since < self.stride:
                return None
        self._since = 0
        return [self.items[f] for f in self.buffer.frame_ids]

    def observe_edge(self, frame_i: int, frame_j: int, **scores: float) -> None:
        """Scores of an edge between two buffered frames (others are ignored)."""
        if frame_i != frame_j:
            self.buffer.observe_edge(int(frame_i), int(frame_j), **scores)

    def reset(self) -> None:
        """Forget the buffered frames (a new stream)."""
        from geocond_core.control.frame_buffer import FrameBuffer

        self.buffer = FrameBuffer(self.size, self.buffer.policy)
        self.items.clear()
        self._since = None
