"""The accumulated edge graph of a stream, and its rule: one rotation measurement per pair, the lowest ``u``.

Pairs are unordered: ``(i, j)`` and ``(j, i)`` are the same pair, stored as ``i < j`` with the
rotation inverted (``R_ji = R_ij^T``; camera-from-world convention, ``R_ij`` maps camera-i
coordinates to camera j). The rule (:func:`is_better`): an occurrence replaces the kept one when
its score is strictly lower, so the first one is kept on ties; a NaN score is never chosen.
:class:`EdgeGraph` applies it as edges arrive (the ``pose_graph`` node), :func:`lowest_per_pair`
to a finished edge stream (:mod:`geocond_core.evaluation.run_summary`); both give the same choice.
Full-pose measurements (:meth:`EdgeGraph.full_arrays`) are kept one per pair *and batch*: every
batch's pose carries its own scale, and fusing each batch's estimate of a pair is what the fusion
experiment measures (:mod:`geocond_core.experiments.fusion`; keeping only the lowest-``u`` one raises
GeoCond's median ATE there: ``geocond covariance fusion --one-per-pair``, README).
Which of an edge's two poses the graph takes, feed-forward or refined, is :func:`fuses_refined`.
"""

from __future__ import annotations

import numpy as np

__all__ = ["INT64_MAX", "EdgeGraph", "fuses_refined", "is_better", "joining_edges", "lowest_per_pair", "pair_key"]

#: Largest frame id of the core (frame ids are int64 arrays).
INT64_MAX = 2**63 - 1


def _check_ids(i: int, j: int) -> None:
    """``ValueError`` for a frame id outside the int64 range of core frame ids."""
    if not (0 <= int(i) <= INT64_MAX and 0 <= int(j) <= INT64_MAX):
        raise ValueError(f"frame ids ({i}, {j}) outside the int64 range of core frame ids")


def pair_key(i: int, j: int) -> tuple[int, int]:
    """The unordered pair ``(min, max)`` of two frame ids."""
    i, j = int(i), int(j)
    return (i, j) if i <= j else (j, i)


def is_better(new: float, old: float | None) -> bool:
    """Whether an occurrence with score ``new`` replaces the kept one of score ``old`` (``None``:
    nothing kept yet): strictly lower wins, the first is kept on ties, NaN never wins."""
    return new == new and (old is None or new < old)


def fuses_refined(refined: np.ndarray | bool, decision: np.ndarray | int, *, use_refined: bool = True,
                  mode: str = "rotation") -> np.ndarray:
    """Whether the ``pose_graph`` node fuses an edge's refined pose instead of its feed-forward one
    (``(P,)`` bool, or a 0-d array for scalars): ``use_refined`` and the edge was ``refined``, and in
    ``mode`` ``"rotation"`` only where its ``decision`` is REFINE (a KEEP edge that bundle adjustment
    also refined keeps its feed-forward rotation); the ``full`` / ``sfm`` modes fuse the pose the
    edge's covariance describes, refined whenever refined. The run summary's GeoCond methods follow
    the same rule (:func:`geocond_core.evaluation.run_summary.summarize_run`)."""
    from geocond_core.control.decisions import REFINE

    refined = np.asarray(refined, bool)
    return np.asarray(bool(use_refined) & refined & ((np.asarray(decision) == REFINE) | (mode != "rotation")))


def lowest_per_pair(frame_ids: np.ndarray, score: np.ndarray) -> np.ndarray:
    """Indices (ascending) of the lowest-``score`` occurrence of every unordered pair of
    ``frame_ids`` ``(P, 2)`` (:func:`is_better`); a score of ``+inf`` marks an occurrence that is
    out (pruned, flagged) and never chosen, so a pair with only such occurrences has none."""
    score = np.asarray(score, np.float64)
    best: dict[tuple[int, int], int] = {}
    for k, (i, j) in enumerate(np.asarray(frame_ids).tolist()):
        s = score[k]
        if s == np.inf:
            continue
        key = pair_key(i, j)
        if is_better(s, score[best[key]] if key in best else None):
            best[key] = k
    return np.array(sorted(best.values()), np.int64)


def joining_edges(frame_ids: np.ndarray, kept: np.ndarray, score: np.ndarray) -> np.ndarray:
    """Indices (ascending) of the edges that join the connected components of the ``kept`` edges
    into as few components as the whole graph has: Kruskal over the other edges in order of
    increasing ``score`` (ties: the first), an edge taken when its frames lie in different
    components. The taken edges form a forest between the components, so they close no cycle:
    added to a rotation average of the kept edges they place the frames the kept edges leave
    unconnected and do not move the others.

    Args:
        frame_ids: ``(P, 2)`` frame ids of every edge; ``kept``: indices of the kept edges;
        score: ``(P,)`` the order in which candidates are tried (NaN / inf: never taken).
    """
    fid = np.asarray(frame_ids, np.int64).reshape(-1, 2)
    parent: dict[int, int] = {}

    def root(x: int) -> int:
        parent.setdefault(x, x)
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for k in np.asarray(kept, np.int64).tolist():
        a, b = root(int(fid[k, 0])), root(int(fid[k, 1]))
        if a != b:
            parent[a] = b
    taken = []
    sc = np.asarray(score, np.float64)
    is_kept = np.zeros(len(fid), bool)
    is_kept[np.asarray(kept, np.int64)] = True
    for k in np.argsort(sc, kind="stable").tolist():
        if is_kept[k] or not np.isfinite(sc[k]):
            continue
        a, b = root(int(fid[k, 0])), root(int(fid[k, 1]))
        if a != b:
            parent[a] = b
            taken.append(k)
    return np.array(sorted(taken), np.int64)


class EdgeGraph:
    """The accumulated graph: ``(i, j) -> (R_ij (3,3), weight, u)`` with ``i < j``, and the
    full-pose measurements ``(i, j, batch) -> (i, j, T_ij, covariance, batch, weight, u)``.

    An edge seen again replaces the kept one when its ``u`` is lower (:func:`is_better`); for a
    full-pose measurement, one of the same pair from the same batch.
    ``window`` > 0 keeps only the ``window`` most recently touched frames (and the edges
    between them); 0 keeps every frame. Pruned edges may be kept apart as join candidates
    (:meth:`add_candidate`, the same rule per pair): ``arrays(join=True)`` adds those that join
    the kept edges' components (:func:`joining_edges`), which places frames the kept edges leave
    unconnected without moving the others.
    """

    def __init__(self, window: int = 0) -> None:
        self.window = int(window)
        self.edges: dict[tuple[int, int], tuple[np.ndarray, float, float]] = {}
        self.candidates: dict[tuple[int, int], tuple[np.ndarray, float]] = {}
        self.full: dict[tuple[int, int, int], tuple] = {}
        self.node_order: dict[int, int] = {}
        self._tick = 0

    def add_candidate(self, i: int, j: int, R_ij: np.ndarray, u: float) -> bool:
        """Keep a pruned edge as a join candidate (lowest ``u`` per pair); returns whether it was
        accepted. Refused: a self-edge, a non-finite rotation or ``u``, a pair whose candidate has a
        ``u`` at most as low. Frame ids as :meth:`add`; the frames count as touched for the window."""
        _check_ids(i, j)
        if i == j or not np.isfinite(R_ij).all() or not np.isfinite(u):
            return False
        return self._keep(self.candidates, i, j, R_ij, float(u), (float(u),), u_at=1)

    def add(self, i: int, j: int, R_ij: np.ndarray, weight: float, u: float, full: tuple | None = None) -> bool:
        """Insert or improve an edge; returns whether it was accepted.

        Refused (``False``): a self-edge, a non-finite rotation or weight, ``weight <= 0``, and an
        edge whose pair already holds one with ``u`` at most as high. ``full``:
        ``(T_ij (4,4), covariance (6,6) ROS order, batch_id)`` of the edge as received (``i -> j``,
        not inverted), kept for full-pose fusion (:meth:`full_arrays`) under its pair and batch: then
        refused only where that batch already gave the pair a ``u`` at most as high (the rotation store
        keeps its rule either way).

        Raises ``ValueError`` for a frame id outside the int64 range of core frame ids (e.g. a
        journal line written by a version that did not check)."""
        _check_ids(i, j)
        if i == j or not np.isfinite(R_ij).all() or not np.isfinite(weight) or weight <= 0:
            return False
        rotation = (float(weight), float(u))
        if full is None:
            return self._keep(self.edges, i, j, R_ij, float(u), rotation, u_at=2)
        key = (*pair_key(i, j), int(full[2]))
        old = self.full.get(key)
        if not is_better(float(u), None if old is None else old[6]):
            return False
        self.full[key] = (int(i), int(j), np.asarray(full[0], np.float64), np.asarray(full[1], np.float64),
                          int(full[2]), float(weight), float(u))
        if not self._keep(self.edges, i, j, R_ij, float(u), rotation, u_at=2):
            self._touch(pair_key(i, j))
        return True

    def _keep(self, store: dict, i: int, j: int, R_ij: np.ndarray, u: float, rest: tuple, *, u_at: int) -> bool:
        """Put ``(R_ij as i < j, *rest)`` into ``store`` under the pair's key when ``u`` beats the kept
        entry's (its item ``u_at``; :func:`is_better`); then the pair's frames count as touched and
        the window applies. Returns whether it was put."""
        if i > j:
            R_ij = np.asarray(R_ij).T
        key = pair_key(i, j)
        old = store.get(key)
        if not is_better(u, None if old is None else old[u_at]):
            return False
        store[key] = (np.asarray(R_ij, np.float64), *rest)
        self._touch(key)
        return True

    def _touch(self, key: tuple[int, int]) -> None:
        """The pair's frames are the most recently touched; then the window applies."""
        for n in key:
            self._tick += 1
            self.node_order[n] = self._tick
        self._apply_window()

    def _apply_window(self) -> None:
        if self.window <= 0 or len(self.node_order) <= self.window:
            return
        keep = set(sorted(self.node_order, key=self.node_order.get)[-self.window:])
        self.node_order = {n: t for n, t in self.node_order.items() if n in keep}
        self.edges = {k: v for k, v in self.edges.items() if k[0] in keep and k[1] in keep}
        self.candidates = {k: v for k, v in self.candidates.items() if k[0] in keep and k[1] in keep}
        self.full = {k: v for k, v in self.full.items() if k[0] in keep and k[1] in keep}

    def arrays(self, join: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(node_ids (N,), edges (P,2), R (P,3,3), weights (P,))`` in sorted node order; ``join``:
        after the kept edges (sorted), the join candidates that join their components (lowest ``u``
        first, :func:`joining_edges`), weight ``max(exp(-u), 1e-12)`` (forest edges: any positive
        weight gives the same estimate)."""
        keys = sorted(self.edges)
        R = [self.edges[k][0] for k in keys]
        w = [self.edges[k][1] for k in keys]
        if join and self.candidates:
            cand = [k for k in sorted(self.candidates) if k not in self.edges]
            fid = np.array(keys + cand, np.int64).reshape(-1, 2)
            u = np.array([np.inf] * len(keys) + [self.candidates[k][1] for k in cand])
            for k in joining_edges(fid, np.arange(len(keys)), u).tolist():
                key = cand[k - len(keys)]
                keys.append(key)
                R.append(self.candidates[key][0])
                w.append(max(float(np.exp(-self.candidates[key][1])), 1e-12))
        nodes = np.array(sorted({n for k in keys for n in k}), np.int64)
        if not keys:
            return nodes, np.zeros((0, 2), np.int64), np.zeros((0, 3, 3)), np.zeros(0)
        return nodes, np.array(keys, np.int64), np.stack(R), np.array(w)

    def full_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Full-pose measurements, one per pair and batch: ``(frame_ids (P,2) as received, T (P,4,4),
        covariance (P,6,6), batch ids (P,), weights (P,))`` in sorted ``(i, j, batch)`` order."""
        ex = [self.full[k] for k in sorted(self.full)]
        if not ex:
            return (np.zeros((0, 2), np.int64), np.zeros((0, 4, 4)), np.zeros((0, 6, 6)), np.zeros(0, np.int64),
                    np.zeros(0))
        return (np.array([(e[0], e[1]) for e in ex], np.int64), np.stack([e[2] for e in ex]),
                np.stack([e[3] for e in ex]), np.array([e[4] for e in ex], np.int64), np.array([e[5] for e in ex]))
