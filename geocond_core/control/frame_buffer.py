"""A bounded frame buffer with uncertainty-driven eviction: which frames a streaming front-end keeps.

Paper supp. "Streaming frame reduction": frames arrive one at a time into a buffer of fixed
``capacity``; when a new frame arrives into a full buffer one frame is evicted. The GeoCond
policy evicts the frame with the highest *frame uncertainty*, the mean ``u_ij`` over its edges to
the other buffered frames (the newest included); the newest frame itself is never evicted, so
the stream is always represented up to its latest view.

:class:`FrameBuffer` stores, besides the frame ids, the pairwise scores it was given for pairs
of buffered frames (``u``, ``native``, ``p_geocond``, ``p_native``, ``overlap``, any name), and
forgets them with the frame. Policies (:func:`make_eviction_policy`, names in
:data:`POLICY_NAMES`; the ROS ``batcher`` node selects one by parameter):

=================  ===========================================================================
``uncertainty``    evict ``argmax_f mean_g u_fg`` (GeoCond; aliases ``geocond``, ``u``)
``native``         the same with the native-confidence score (higher = less confident)
``fusion``         the same with the mean of the two calibrated failure probabilities
                   ``(p_geocond + p_native) / 2``
``overlap``        evict the most redundant frame, ``argmax_f max_g overlap_fg`` (image overlap
                   proxy, e.g. essential-matrix inliers over the smaller keypoint count)
``uniform``        every ``k``-th frame: evict the most recent non-newest frame whose arrival
                   index is not a multiple of ``k`` (else the oldest)
``reservoir``      reservoir sampling (Vitter's Algorithm R, seeded): the only policy that may
                   drop the newest frame, as its definition requires
``fifo``           evict the oldest (sliding window)
=================  ===========================================================================

Score policies ignore edges they have no score for; a frame without any scored edge is never
preferred for eviction, and if no frame has a score the oldest is evicted.

The experiment that compares the policies is :mod:`geocond_core.experiments.streaming`.
"""

from __future__ import annotations

import math
import warnings
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Protocol, Sequence

import numpy as np


__all__ = ["POLICY_NAMES", "EvictionPolicy", "FrameBuffer", "ScorePolicy", "FusionPolicy", "OverlapPolicy", "EveryKthPolicy", "ReservoirPolicy", "FifoPolicy", "make_eviction_policy", "offline_min_u_selection", "largest_gap", "run_buffer"]


POLICY_NAMES = ("uncertainty", "native", "fusion", "overlap", "uniform", "reservoir", "fifo")


_ALIASES = {"geocond": "uncertainty", "u": "uncertainty"}


class EvictionPolicy(Protocol):
    """Chooses which buffered frame to evict when the buffer overflows."""

    name: str
    may_drop_newest: bool

    def victim(self, buffer: "FrameBuffer") -> int:
        """Frame id to evict from ``buffer`` (which holds ``capacity + 1`` frames, newest last)."""
        ...


class FrameBuffer:
    """A bounded buffer of frame ids with pairwise scores and a pluggable eviction policy.

    Args:
        capacity: maximum number of frames kept (>= 1).
        policy: an :class:`EvictionPolicy` or a name for :func:`make_eviction_policy`.
        **policy_kwargs: passed to :func:`make_eviction_policy` with a name.

    Frames are identified by hashable ints (e.g. stream indices or pose-graph ids); arrival
    indices count every pushed frame from 0.
    """

    def __init__(self, capacity: int, policy: EvictionPolicy | str = "uncertainty", **policy_kwargs: Any) -> None:
        if int(capacity) != capacity or capacity < 1:
            raise ValueError(f"capacity: expected an integer >= 1, got {capacity!r}")
        self.capacity = int(capacity)
        self.policy: EvictionPolicy = make_eviction_policy(policy, **policy_kwargs) if isinstance(policy, str) else policy
        self._frames: OrderedDict[int, int] = OrderedDict()  # id -> arrival index
        self._edges: dict[tuple[int, int], dict[str, float]] = {}
        self.n_seen = 0
        self.evicted: list[int] = []

    # ---- state
    @property
    def frame_ids(self) -> tuple[int, ...]:
        """Buffered frame ids in arrival order (newest last)."""
        return tuple(self._frames)

    @property
    def newest(self) -> int | None:
        return next(reversed(self._frames)) if self._frames else None

    def arrival(self, frame_id: int) -> int:
        """Arrival index (position in the stream) of a buffered frame."""
        return self._frames[frame_id]

    def __len__(self) -> int:
        return len(self._frames)

    def __contains__(self, frame_id: object) -> bool:
        return frame_id in self._frames

    # ---- edges
    @staticmethod
    def _key(i: int, j: int) -> tuple[int, int]:
        return (i, j) if i <= j else (j, i)

    def observe_edge(self, frame_i: int, frame_j: int, **scores: float) -> None:
        """Record (or update) scores of the edge between two buffered frames; others are ignored."""
        if frame_i == frame_j:
            raise ValueError(f"observe_edge: self-edge of frame {frame_i}")
        if frame_i not in self._frames or frame_j not in self._frames:
            return
        for k, v in scores.items():
            v = float(v)
            if math.isnan(v):
                continue
            self._edges.setdefault(self._key(frame_i, frame_j), {})[k] = v

    def edge_score(self, frame_i: int, frame_j: int, key: str) -> float:
        """Stored score ``key`` of an edge, NaN if unknown."""
        return self._edges.get(self._key(frame_i, frame_j), {}).get(key, float("nan"))

    def score_matrix(self, key: str | Callable[[Mapping[str, float]], float]) -> np.ndarray:
        """``(n, n)`` scores between buffered frames in :attr:`frame_ids` order (NaN: unknown/diagonal).

        ``key`` is a score name or a function of an edge's score dict (returning NaN if it cannot).
        """
        ids = self.frame_ids
        pos = {f: k for k, f in enumerate(ids)}
        S = np.full((len(ids), len(ids)), np.nan)
        for (i, j), d in self._edges.items():
            v = d.get(key, float("nan")) if isinstance(key, str) else float(key(d))
            S[pos[i], pos[j]] = S[pos[j], pos[i]] = v
        return S

    def frame_scores(self, key: str | Callable[[Mapping[str, float]], float], reduce: str = "mean") -> np.ndarray:
        """``(n,)`` per-frame ``mean`` (or ``max``) of ``key`` over its scored edges; NaN if none."""
        S = self.score_matrix(key)
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows give NaN, as documented
            return np.nanmean(S, axis=1) if reduce == "mean" else np.nanmax(S, axis=1)

    # ---- stream
    def push(self, frame_id: int, edges: Mapping[int, Mapping[str, float]] | None = None) -> int | None:
        """Add the newest frame with the scores of its edges to buffered frames; returns the evicted id.

        ``edges`` maps a buffered frame id to that edge's scores, e.g. ``{3: {"u": 0.4}}``.
        At most one frame is evicted, so ``len(buffer) <= capacity`` always holds afterwards.
        """
        if frame_id in self._frames:
            raise ValueError(f"push: frame {frame_id} is already buffered")
        self._frames[frame_id] = self.n_seen
        self.n_seen += 1
        for other, sc in (edges or {}).items():
            if other != frame_id:
                self.observe_edge(frame_id, other, **sc)
        if len(self._frames) <= self.capacity:
            return None
        victim = self.policy.victim(self)
        if victim not in self._frames:
            raise RuntimeError(f"policy {self.policy.name!r} chose frame {victim}, which is not buffered")
        if victim == frame_id and not self.policy.may_drop_newest:
            raise RuntimeError(f"policy {self.policy.name!r} tried to evict the newest frame")
        self._remove(victim)
        return victim

    def _remove(self, frame_id: int) -> None:
        del self._frames[frame_id]
        self._edges = {k: v for k, v in self._edges.items() if frame_id not in k}
        self.evicted.append(frame_id)


def _argmax_older(buffer: FrameBuffer, scores: np.ndarray) -> int:
    """Id of the highest-score frame among all but the newest; NaN never wins; all NaN: oldest."""
    ids = buffer.frame_ids[:-1]
    s = np.asarray(scores[:-1], np.float64)
    if not np.isfinite(s).any():
        return ids[0]
    return ids[int(np.argmax(np.where(np.isfinite(s), s, -np.inf)))]


@dataclass
class ScorePolicy:
    """Evict the non-newest frame with the highest mean edge score ``key`` (higher = worse)."""

    key: str = "u"
    name: str = "uncertainty"
    may_drop_newest: bool = False

    def victim(self, buffer: FrameBuffer) -> int:
        return _argmax_older(buffer, buffer.frame_scores(self.key))


@dataclass
class FusionPolicy:
    """Evict by the mean over edges of ``(p_geocond + p_native) / 2`` (calibrated probabilities)."""

    keys: tuple[str, str] = ("p_geocond", "p_native")
    name: str = "fusion"
    may_drop_newest: bool = False

    def victim(self, buffer: FrameBuffer) -> int:
        a, b = self.keys
        return _argmax_older(buffer, buffer.frame_scores(
            lambda d: 0.5 * (d[a] + d[b]) if a in d and b in d else float("nan")))


@dataclass
class OverlapPolicy:
    """Evict the most redundant non-newest frame: highest ``max_g overlap_fg``."""

    key: str = "overlap"
    name: str = "overlap"
    may_drop_newest: bool = False

    def victim(self, buffer: FrameBuffer) -> int:
        return _argmax_older(buffer, buffer.frame_scores(self.key, reduce="max"))


@dataclass
class EveryKthPolicy:
    """Uniform every-``k``-th subsampling as an eviction rule (see module docstring)."""

    k: int = 2
    name: str = "uniform"
    may_drop_newest: bool = False

    def __post_init__(self) -> None:
        if int(self.k) != self.k or self.k < 1:
            raise ValueError(f"k: expected an integer >= 1, got {self.k!r}")

    def victim(self, buffer: FrameBuffer) -> int:
        older = buffer.frame_ids[:-1]
        off = [f for f in older if buffer.arrival(f) % self.k != 0]
        return off[-1] if off else older[0]


@dataclass
class ReservoirPolicy:
    """Reservoir sampling (Vitter 1985, Algorithm R): a uniform random sample of the stream."""

    seed: int = 0
    name: str = "reservoir"
    may_drop_newest: bool = True

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)

    def victim(self, buffer: FrameBuffer) -> int:
        t = buffer.n_seen  # the newest is the t-th frame (1-based)
        ids = buffer.frame_ids
        if self._rng.random() < buffer.capacity / t:
            return ids[int(self._rng.integers(len(ids) - 1))]
        return ids[-1]


@dataclass
class FifoPolicy:
    """Evict the oldest frame (sliding window)."""

    name: str = "fifo"
    may_drop_newest: bool = False

    def victim(self, buffer: FrameBuffer) -> int:
        return buffer.frame_ids[0]


def make_eviction_policy(name: str, **kwargs: Any) -> EvictionPolicy:
    """Eviction policy by name (:data:`POLICY_NAMES`; aliases ``geocond``/``u`` = ``uncertainty``).

    Keyword arguments: ``k`` (``uniform``, default 2), ``seed`` (``reservoir``, default 0),
    ``key`` (score name of ``uncertainty``/``native``/``overlap``, defaults ``u``/``native``/
    ``overlap``), ``keys`` (the two probability names of ``fusion``).
    """
    n = _ALIASES.get(name, name)
    if n not in POLICY_NAMES:
        raise ValueError(f"eviction policy: unknown name {name!r}; expected one of {POLICY_NAMES} "
                         f"(or aliases {sorted(_ALIASES)})")
    allowed = {"uncertainty": {"key"}, "native": {"key"}, "overlap": {"key"}, "fusion": {"keys"}, "uniform": {"k"},
               "reservoir": {"seed"}, "fifo": set()}[n]
    extra = sorted(set(kwargs) - allowed)
    if extra:
        raise ValueError(f"eviction policy {n!r}: unexpected parameters {extra} (accepts {sorted(allowed)})")
    if n == "uncertainty":
        return ScorePolicy(key=kwargs.get("key", "u"), name="uncertainty")
    if n == "native":
        return ScorePolicy(key=kwargs.get("key", "native"), name="native")
    if n == "fusion":
        return FusionPolicy(keys=tuple(kwargs.get("keys", ("p_geocond", "p_native"))))
    if n == "overlap":
        return OverlapPolicy(key=kwargs.get("key", "overlap"))
    if n == "uniform":
        return EveryKthPolicy(k=int(kwargs.get("k", 2)))
    if n == "reservoir":
        return ReservoirPolicy(seed=int(kwargs.get("seed", 0)))
    return FifoPolicy()


def offline_min_u_selection(u: np.ndarray, keep: int) -> np.ndarray:
    """Offline ceiling: greedily drop the frame of highest mean ``u`` to the remaining frames.

    ``u``: ``(M, M)`` symmetric pairwise uncertainties (diagonal ignored, NaN = unknown);
    returns the ``keep`` kept indices, sorted. Backward elimination approximates the
    ``keep``-subset of minimum mean pairwise ``u`` (an NP-hard subset problem).
    """
    U = np.asarray(u, np.float64)
    if U.ndim != 2 or U.shape[0] != U.shape[1]:
        raise ValueError(f"u: expected a square (M, M) matrix, got {U.shape}")
    M = U.shape[0]
    if not 1 <= keep <= M:
        raise ValueError(f"keep: expected 1 <= keep <= {M}, got {keep}")
    alive = np.ones(M, bool)
    U = U.copy()
    np.fill_diagonal(U, np.nan)
    while alive.sum() > keep:
        idx = np.flatnonzero(alive)
        sub = U[np.ix_(idx, idx)]
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            s = np.nanmean(sub, axis=1)
        s = np.where(np.isfinite(s), s, -np.inf)
        alive[idx[int(np.argmax(s))]] = False
    return np.flatnonzero(alive)


def largest_gap(kept: Sequence[int], stream_length: int) -> float:
    """Largest uncovered gap of kept stream positions, ends included, over ``stream_length - 1``."""
    k = np.sort(np.asarray(kept, np.int64))
    if stream_length < 2:
        raise ValueError(f"stream_length: expected >= 2, got {stream_length}")
    if k.size == 0:
        return 1.0
    if k[0] < 0 or k[-1] >= stream_length:
        raise ValueError(f"kept: positions must lie in [0, {stream_length})")
    b = np.concatenate([[0], k, [stream_length - 1]])
    return float(np.diff(b).max() / (stream_length - 1))


def run_buffer(policy: EvictionPolicy | str, capacity: int, scores: Mapping[str, np.ndarray], n_frames: int,
               **policy_kwargs: Any) -> np.ndarray:
    """Stream frames ``0 .. n_frames - 1`` through a :class:`FrameBuffer`; returns the kept positions.

    ``scores`` maps a score name to an ``(M, M)`` symmetric matrix; when frame ``t`` arrives, the
    scores of its edges to the buffered frames are handed to :meth:`FrameBuffer.push`.
    """
    buf = FrameBuffer(capacity, policy, **policy_kwargs)
    mats = {k: np.asarray(v, np.float64) for k, v in scores.items()}
    for k, v in mats.items():
        if v.shape != (n_frames, n_frames):
            raise ValueError(f"scores[{k!r}]: expected shape ({n_frames}, {n_frames}), got {v.shape}")
    for t in range(n_frames):
        edges = {g: {k: float(v[t, g]) for k, v in mats.items()} for g in buf.frame_ids}
        buf.push(t, edges)
    return np.sort(np.array(buf.frame_ids, np.int64))
