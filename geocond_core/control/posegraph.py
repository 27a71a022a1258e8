"""Weighted rotation averaging on gtsam: chordal + LM, Shonan, GNC-TLS; edge pruning and trees.

Given relative rotations on the edges of a view graph, recover one global rotation per node
(paper Sec. 4.5, Eq. ``w_ij = exp(-gamma u_ij)``)::

    min_{R_i}  sum_{(i,j) in E}  w_ij d_R(R_j R_i^T, R_ij)^2

Conventions (binding, see ``docs/conventions.md``):

* Inputs follow the project's camera-from-world convention: the relative pose of edge ``(i, j)``
  is ``T_ij = T_j inv(T_i)``, so its rotation is ``R_ij = R_j R_i^T`` with ``R_i``
  camera-from-world.
* gtsam (``BetweenFactorRot3``, ``ShonanAveraging3``) works with world-from-camera rotations
  ``R_wi = R_i^T`` and a measurement ``R_wi^T R_wj`` between keys ``i, j``. Hence the gtsam
  measurement of edge ``(i, j)`` is ``R_wi^T R_wj = R_i R_j^T = R_ij^T`` (:func:`gtsam_measurement`).
* Outputs: :attr:`RotationAveragingResult.rotations` are **world-from-camera** ``R_wi``
  ``(N, 3, 3)``; :attr:`RotationAveragingResult.rotations_cw` gives camera-from-world ``R_i``.
* Gauge: the solution is defined up to a global rotation per connected component. In every
  component, the node that comes first in the node order (``node_ids`` if given, else the sorted
  unique ids in ``edges``) is set to the identity (``R_wi = I``).
* Angles are degrees at every public interface.

Weights are relative: an edge of weight ``w`` gets an isotropic noise model with
``sigma = 1 / sqrt(w / w_max)`` (radians; Shonan accepts only isotropic models), where ``w_max``
is the largest weight among the used edges, so all solvers are invariant to a global scale of
the weights. ``w == 0`` prunes the edge (it is left out). Relative weights below ``1e-12`` are
raised to ``1e-12`` to keep the normal equations well conditioned.

Node ids are arbitrary int64; they are re-indexed to gtsam keys ``0..n-1`` per connected
component (``scipy.sparse.csgraph.connected_components`` on the used edges). A disconnected
graph is solved component by component and reported as such (:attr:`n_components`,
:attr:`labels`); a node without any used edge forms a singleton component, keeps the identity
and has a NaN residual. With ``on_disconnected="raise"`` a disconnected graph is an error.

Solvers:

* ``"chordal_lm"``: chordal relaxation (Martinec & Pajdla, CVPR 2007; Carlone et al., ICRA 2015:
  weighted linear least squares on ``R_j = R_ij R_i`` with the anchor fixed, rows projected to
  SO(3)) followed by Levenberg-Marquardt on ``BetweenFactorRot3`` (geodesic cost).
* ``"shonan"``: Shonan rotation averaging (Dellaert et al., ECCV 2020), certifiably optimal for
  the chordal cost: the Riemannian staircase of ``ShonanAveraging3.run`` (p = 3..10) from the
  chordal initialisation. Where the certificate fails at p = 10 (very inconsistent data) the
  last level is rounded and :attr:`certified` is False instead of raising.
* ``"gnc_tls"``: graduated non-convexity with a truncated-least-squares loss (Yang et al., RA-L
  2020) on top of LM, from the chordal initialisation. An edge of relative weight ``w`` is an
  inlier when its residual is below ``gnc_threshold_deg / sqrt(w)``; edges whose final GNC
  weight is below 0.5 are reported in :attr:`rejected`.

Also: :func:`weights_from_uncertainty`, :func:`prune_by_threshold`,
:func:`uncertainty_spanning_tree` (minimum total ``u`` spanning forest, Kruskal),
:func:`random_spanning_tree` (baseline) and :func:`global_rotation_error_deg` (gauge-aligned
errors against ground truth).

Fair accounting (:func:`fair_rotation_errors`, :func:`coverage_summary`): methods that prune
edges can leave frames without a usable edge, and a per-component gauge alignment would then
score each method on different frames. Every method is therefore scored on the *same* frames:
all nodes of the graph of every candidate edge. Within each *group* (by default a connected
component of that full graph, e.g. one camera stream) a node is *localised* when it lies in the
largest component of the edges the method used (at least 2 nodes; ties: the component holding
the earliest node); those nodes are gauge-aligned together against ground truth with a robust
gauge (:func:`robust_gauge_errors`), every other node counts :data:`UNLOCALISED_DEG` = 180 deg. Reported: the median over all nodes and the
coverage, the fraction of nodes within :data:`COVERAGE_DEG` = 5 and 10 deg.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

import gtsam
import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import splu

from geocond_core.checks import check_rotations
from geocond_core.geometry import project_to_so3, rotation_error_deg

__all__ = ["SOLVERS", "RotationAveragingResult", "average_rotations", "weights_from_uncertainty", "prune_by_threshold", "uncertainty_spanning_tree", "random_spanning_tree", "gtsam_measurement", "chordal_rotations"]

SOLVERS = ("chordal_lm", "shonan", "gnc_tls")
Solver = Literal["chordal_lm", "shonan", "gnc_tls"]

#: Orthonormality tolerance of input rotations: max |R^T R - I| and |det R - 1|.
_MIN_REL_WEIGHT = 1e-12
_SHONAN_P_MAX = 10
_PRIOR_SIGMA = 1e-3  # gauge prior on the anchor (radians), relative to edge sigmas >= 1


@dataclass(frozen=True, eq=False)
class RotationAveragingResult:
    """Global rotations of one rotation-averaging solve (all components).

    Shapes: ``N`` nodes, ``P`` input edges (in input order).
    """

    node_ids: np.ndarray  # (N,) int64, node order (anchor = first node of each component)
    rotations: np.ndarray  # (N, 3, 3) float64 world-from-camera R_wi; identity for singletons
    node_residual_deg: np.ndarray  # (N,) mean d_R(R_ij, R_j R_i^T) over the node's used edges; NaN if none
    edge_residual_deg: np.ndarray  # (P,) d_R(R_ij, R_j R_i^T) of every edge (pruned ones too, for reference)
    labels: np.ndarray  # (N,) int64 component of each node, 0.. in order of each component's first node
    n_components: int
    used: np.ndarray  # (P,) bool, edges that entered the solve (w > 0)
    rejected: np.ndarray  # (P,) bool, used edges the robust solver rejected (always False otherwise)
    gnc_weights: np.ndarray  # (P,) final GNC weights in [0, 1] (1 for non-robust solvers, 0 for pruned)
    solver: str
    solve_time_s: float  # wall time of graph building + optimisation + residuals (validation excluded)
    certified: bool | None = None  # shonan: global-optimality certificate held in every component; else None

    @property
    def pruned(self) -> np.ndarray:
        """(P,) bool, edges left out (``w == 0``)."""
        return ~self.used

    @property
    def rotations_cw(self) -> np.ndarray:
        """(N, 3, 3) camera-from-world rotations ``R_i = R_wi^T`` (project convention)."""
        return np.swapaxes(self.rotations, -1, -2)

    @property
    def connected(self) -> bool:
        """True when all nodes form a single component."""
        return self.n_components == 1

    @property
    def component_sizes(self) -> np.ndarray:
        """(n_components,) number of nodes per component."""
        return np.bincount(self.labels, minlength=self.n_components)


# --------------------------------------------------------------------------- validation
def check_edges(edges: object) -> np.ndarray:
    e = np.asarray(edges)
    if e.ndim != 2 or e.shape[1] != 2:
        raise ValueError(f"edges: expected shape (P, 2), got {tuple(e.shape)}")
    if e.size and not np.issubdtype(e.dtype, np.integer):
        if not np.all(np.isfinite(e)) or np.any(e != np.round(e)):
            raise ValueError("edges: node ids must be integers")
    e = e.astype(np.int64)
    loops = np.flatnonzero(e[:, 0] == e[:, 1])
    if loops.size:
        raise ValueError(f"edges: self-loop at edge {int(loops[0])} (node {int(e[loops[0], 0])})")
    return e


def _check_vector(name: str, a: object, P: int) -> np.ndarray:
    v = np.asarray(a, dtype=np.float64)
    if v.shape != (P,):
        raise ValueError(f"{name}: expected shape ({P},), got {tuple(v.shape)}")
    bad = np.flatnonzero(np.isnan(v))
    if bad.size:
        raise ValueError(f"{name}: NaN at edge {int(bad[0])}")
    return v


def _check_rotations(R: object, P: int) -> np.ndarray:
    R = check_rotations("relative_rotations", R, (P, 3, 3), item="edge")
    return project_to_so3(R) if P else R


# --------------------------------------------------------------------------- weights, pruning, trees
def weights_from_uncertainty(u: np.ndarray, gamma: float = 1.0) -> np.ndarray:
    """Edge weights ``w = exp(-gamma u)`` ``(P,)`` from uncertainties ``u`` ``(P,)`` (paper Sec. 3).

    ``gamma >= 0`` sets how sharply uncertain edges are down-weighted (``gamma = 0``: uniform).
    ``u = +inf`` gives ``w = 0`` (edge pruned), overflow is clipped to the largest float; NaN is
    an error.
    """
    u = np.asarray(u, dtype=np.float64)
    if u.ndim != 1:
        raise ValueError(f"u: expected shape (P,), got {tuple(u.shape)}")
    if np.any(np.isnan(u)):
        raise ValueError(f"u: NaN at edge {int(np.flatnonzero(np.isnan(u))[0])}")
    if not np.isfinite(gamma) or gamma < 0:
        raise ValueError(f"gamma: must be finite and >= 0, got {gamma}")
    with np.errstate(over="ignore", invalid="ignore"):
        w = np.exp(-gamma * np.where(np.isposinf(u), 0.0, u))
    return np.where(np.isposinf(u), 0.0, np.minimum(w, np.finfo(np.float64).max))


def prune_by_threshold(u: np.ndarray, threshold: float) -> np.ndarray:
    """Keep mask ``(P,)`` bool: ``u <= threshold`` (NaN ``u`` is pruned).

    Multiply weights by it (``w * keep``) to prune the other edges before :func:`average_rotations`.
    """
    u = np.asarray(u, dtype=np.float64)
    if u.ndim != 1:
        raise ValueError(f"u: expected shape (P,), got {tuple(u.shape)}")
    if np.isnan(threshold):
        raise ValueError("threshold: NaN")
    with np.errstate(invalid="ignore"):
        return u <= threshold


def _kruskal(edges: np.ndarray, order: np.ndarray) -> np.ndarray:
    """Spanning-forest mask of ``edges`` ``(P, 2)`` adding edges in ``order`` (Kruskal, union-find)."""
    _, idx = np.unique(edges, return_inverse=True)
    idx = idx.reshape(edges.shape)
    parent = list(range(int(idx.max()) + 1 if idx.size else 0))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    keep = np.zeros(len(edges), dtype=bool)
    for k in order.tolist():
        a, b = find(int(idx[k, 0])), find(int(idx[k, 1]))
        if a != b:
            parent[a] = b
            keep[k] = True
    return keep


def uncertainty_spanning_tree(edges: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Minimum-total-``u`` spanning forest of the graph; returns the edge mask ``(P,)`` bool.

    Kruskal's algorithm (Cormen et al., *Introduction to Algorithms*, Sec. 23.2): one tree of
    ``n_c - 1`` edges per connected component. Edges with ``u = +inf`` or NaN are never used
    (they count as absent); ties are broken by input order (deterministic); parallel edges are
    allowed (the cheaper one wins).
    """
    e = check_edges(edges)
    u = np.asarray(u, dtype=np.float64)
    if u.shape != (len(e),):
        raise ValueError(f"u: expected shape ({len(e)},), got {tuple(u.shape)}")
    ok = np.flatnonzero(~np.isnan(u) & ~(np.isinf(u) & (u > 0)))
    order = ok[np.argsort(u[ok], kind="stable")]
    return _kruskal(e, order)


def random_spanning_tree(edges: np.ndarray, seed: int | np.random.Generator | None = None) -> np.ndarray:
    """Random spanning forest (baseline for :func:`uncertainty_spanning_tree`): edge mask ``(P,)``.

    Kruskal on a uniformly random edge order, i.e. the minimum spanning forest for i.i.d. random
    edge weights (a random tree, not uniform over all spanning trees).
    """
    e = check_edges(edges)
    rng = np.random.default_rng(seed)
    return _kruskal(e, rng.permutation(len(e)))


# --------------------------------------------------------------------------- conventions
def gtsam_measurement(relative_rotations: np.ndarray) -> np.ndarray:
    """gtsam measurement ``R_wi^T R_wj`` ``(*, 3, 3)`` of edges with ``R_ij = R_j R_i^T`` (camera-from-world).

    With ``R_wi = R_i^T`` (world-from-camera): ``R_wi^T R_wj = R_i R_j^T = R_ij^T``.
    """
    return np.swapaxes(np.asarray(relative_rotations, dtype=np.float64), -1, -2)


def chordal_rotations(
    n: int, edges: np.ndarray, relative_rotations: np.ndarray, weights: np.ndarray, anchor: int = 0
) -> np.ndarray:
    """Weighted chordal relaxation: camera-from-world ``R_i`` ``(n, 3, 3)`` from local keys ``0..n-1``.

    Minimises ``sum_k w_k ||R_j - R_ij R_i||_F^2`` over unconstrained 3x3 matrices with
    ``R_anchor = I`` (sparse normal equations, one sparse LU for the three columns) and projects each
    block to SO(3) (Martinec & Pajdla, CVPR 2007). The graph must be connected.
    """
    P = len(edges)
    i, j = edges[:, 0], edges[:, 1]
    sw = np.sqrt(weights)
    # Residual rows: 3 per edge, r = sqrt(w) (X_j - R_ij X_i) with X_i the 3x3 block of node i.
    rows = (3 * np.arange(P)[:, None] + np.arange(3)[None, :])  # (P, 3)
    r_id = rows.ravel()
    c_id = (3 * j[:, None] + np.arange(3)[None, :]).ravel()
    v_id = np.repeat(sw, 3)
    r_R = np.repeat(rows[:, :, None], 3, axis=2).ravel()
    c_R = np.repeat((3 * i[:, None] + np.arange(3)[None, :])[:, None, :], 3, axis=1).ravel()
    v_R = (-sw[:, None, None] * relative_rotations).ravel()
    A = sp.csc_matrix(
        (np.concatenate([v_id, v_R]), (np.concatenate([r_id, r_R]), np.concatenate([c_id, c_R]))),
        shape=(3 * P, 3 * n),
    )
    free = np.ones(3 * n, dtype=bool)
    free[3 * anchor : 3 * anchor + 3] = False
    Af, Aa = A[:, free], A[:, ~free]
    b = -(Aa @ np.eye(3))  # (3P, 3): anchor block = I moved to the right-hand side
    N = Af.T @ Af
    rhs = np.asarray(Af.T @ b)
    X = np.empty((3 * n, 3))
    X[~free] = np.eye(3)
    # Sparse LU with a symmetric ordering and diagonal pivots (N is SPD). A dense LAPACK Cholesky
    # is faster on an idle machine but wakes multithreaded BLAS, which degrades ~20x when another
    # process competes for the cores.
    lu = splu(N.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    X[free] = lu.solve(rhs)
    return project_to_so3(X.reshape(n, 3, 3))


# --------------------------------------------------------------------------- gtsam solvers
def _noise(sigma: float, cache: dict[float, gtsam.noiseModel.Base] | None = None) -> gtsam.noiseModel.Base:
    """Isotropic 3-D noise model (shared between edges of equal sigma through ``cache``)."""
    if cache is None:
        return gtsam.noiseModel.Isotropic.Sigma(3, float(sigma))
    m = cache.get(sigma)
    if m is None:
        m = cache[sigma] = gtsam.noiseModel.Isotropic.Sigma(3, float(sigma))
    return m


def _values(R_w: np.ndarray) -> gtsam.Values:
    vals = gtsam.Values()
    for k, R in enumerate(R_w):
        vals.insert(k, gtsam.Rot3(R))
    return vals


def _read(vals: gtsam.Values, n: int) -> np.ndarray:
    return np.stack([vals.atRot3(k).matrix() for k in range(n)])


def _lm_params(max_iterations: int, rel_tol: float = 1e-5, abs_tol: float = 1e-9) -> gtsam.LevenbergMarquardtParams:
    p = gtsam.LevenbergMarquardtParams()
    p.setRelativeErrorTol(rel_tol)
    p.setAbsoluteErrorTol(abs_tol)
    p.setOrderingType("METIS")  # view graphs are dense-ish: METIS beats COLAMD here
    p.setMaxIterations(max_iterations)
    return p


def _shonan_staircase(
    shonan: gtsam.ShonanAveraging3, R0_w: np.ndarray, threshold: float, p_max: int = _SHONAN_P_MAX
) -> tuple[gtsam.Values, bool]:
    """Riemannian staircase p = 3..p_max (as ``ShonanAveraging3.run``), returning the rounded Rot3
    values and whether the minimum-eigenvalue certificate of global optimality held. Unlike
    ``run`` it does not throw when the certificate fails at ``p_max``: it rounds the last level."""
    Q = gtsam.Values()
    for k, R in enumerate(R0_w):
        Q.insert(k, gtsam.SOn.FromMatrix(R))
    for p in range(3, p_max + 1):
        Qp = shonan.tryOptimizingAt(p, Q)
        lam, vec = shonan.computeMinEigenVector(Qp)
        if lam > threshold:
            return shonan.roundSolution(Qp), True
        if p < p_max:
            Q = shonan.initializeWithDescent(p + 1, Qp, vec, lam)
    return shonan.roundSolution(Qp), False


def _between_graph(edges: np.ndarray, meas: np.ndarray, sigmas: np.ndarray) -> gtsam.NonlinearFactorGraph:
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorRot3(0, gtsam.Rot3(), _noise(_PRIOR_SIGMA)))  # gauge, factor 0
    cache: dict[float, gtsam.noiseModel.Base] = {}
    for (a, b), M, s in zip(edges.tolist(), meas, sigmas.tolist()):
        graph.add(gtsam.BetweenFactorRot3(a, b, gtsam.Rot3(M), _noise(s, cache)))
    return graph


def _solve_component(
    n: int,
    edges: np.ndarray,
    R_rel: np.ndarray,
    w_rel: np.ndarray,
    solver: str,
    gnc_threshold_deg: float,
    max_iterations: int,
) -> tuple[np.ndarray, np.ndarray, bool | None]:
    """World-from-camera rotations ``(n, 3, 3)`` (anchor 0 = I), GNC weights ``(P_c,)``, Shonan certificate."""
    R0_cw = chordal_rotations(n, edges, R_rel, w_rel)
    R0_w = np.swapaxes(R0_cw, -1, -2)
    meas = gtsam_measurement(R_rel)
    sigmas = 1.0 / np.sqrt(w_rel)
    gw = np.ones(len(edges))
    certified: bool | None = None
    if solver == "chordal_lm":
        graph = _between_graph(edges, meas, sigmas)
        vals = gtsam.LevenbergMarquardtOptimizer(graph, _values(R0_w), _lm_params(max_iterations)).optimize()
    elif solver == "gnc_tls":
        graph = _between_graph(edges, meas, sigmas)
        params = gtsam.GncLMParams(_lm_params(max_iterations))
        params.setLossType(gtsam.GncLossType.TLS)
        params.setKnownInliers([0])  # the gauge prior
        opt = gtsam.GncLMOptimizer(graph, _values(R0_w), params)
        c = np.radians(gnc_threshold_deg)
        opt.setInlierCostThresholds(0.5 * c * c)  # gtsam compares 0.5 ||whitened r||^2
        vals = opt.optimize()
        gw = np.asarray(opt.getWeights(), dtype=np.float64)[1:]
    elif solver == "shonan":
        ms = gtsam.BinaryMeasurementsRot3()
        cache: dict[float, gtsam.noiseModel.Base] = {}
        for (a, b), M, s in zip(edges.tolist(), meas, sigmas.tolist()):
            ms.append(gtsam.BinaryMeasurementRot3(a, b, gtsam.Rot3(M), _noise(s, cache)))
        # the certificate needs an accurate stationary point: tighter LM tolerances than chordal_lm
        params = gtsam.ShonanAveragingParameters3(_lm_params(max_iterations, 1e-8, 1e-12))
        shonan = gtsam.ShonanAveraging3(ms, params)
        vals, certified = _shonan_staircase(shonan, R0_w, params.getOptimalityThreshold())
    else:  # pragma: no cover - checked by the caller
        raise ValueError(solver)
    R_w = project_to_so3(_read(vals, n))
    return R_w[0].T @ R_w, gw, certified  # re-anchor exactly: R_w0 = I


def average_rotations(
    edges: np.ndarray,
    relative_rotations: np.ndarray,
    weights: np.ndarray | None = None,
    *,
    solver: Solver = "chordal_lm",
    node_ids: np.ndarray | None = None,
    gnc_threshold_deg: float = 20.0,
    max_iterations: int = 100,
    on_disconnected: Literal["split", "raise"] = "split",
) -> RotationAveragingResult:
    """Weighted rotation averaging of relative rotations on a view graph (see the module docstring).

    Args:
        edges: ``(P, 2)`` int node ids ``(i, j)`` (arbitrary int64, no self-loops; parallel
            edges allowed).
        relative_rotations: ``(P, 3, 3)`` ``R_ij = R_j R_i^T`` (camera-from-world ``R_i``), i.e.
            the rotation of ``T_ij = T_j inv(T_i)``; orthonormal within :data:`geocond_core.checks.ROTATION_TOL`.
        weights: ``(P,)`` relative weights ``>= 0`` (e.g. :func:`weights_from_uncertainty`);
            ``0`` prunes the edge; ``None`` = uniform.
        solver: ``"chordal_lm"``, ``"shonan"`` or ``"gnc_tls"``.
        node_ids: ``(N,)`` unique int ids defining the node order (gauge anchor = first node of
            each component) and allowing isolated nodes; must contain every id in ``edges``.
            Default: sorted unique ids of ``edges``.
        gnc_threshold_deg: GNC-TLS inlier residual (degrees) for an edge of maximal weight; an
            edge of relative weight ``w`` has threshold ``gnc_threshold_deg / sqrt(w)``.
        max_iterations: LM iterations (inner iterations for GNC and Shonan).
        on_disconnected: ``"split"`` solves each connected component separately (reported in
            the result); ``"raise"`` raises ``ValueError`` if the used edges do not connect all nodes.

    Returns:
        :class:`RotationAveragingResult` (rotations world-from-camera).
    """
    e = check_edges(edges)
    P = len(e)
    R_rel = _check_rotations(relative_rotations, P)
    w = np.ones(P) if weights is None else _check_vector("weights", weights, P)
    if np.any(w < 0) or not np.all(np.isfinite(w)):
        k = int(np.flatnonzero((w < 0) | ~np.isfinite(w))[0])
        raise ValueError(f"weights: must be finite and >= 0, got {w[k]} at edge {k}")
    if solver not in SOLVERS:
        raise ValueError(f"solver: expected one of {SOLVERS}, got {solver!r}")
    if not (np.isfinite(gnc_threshold_deg) and 0 < gnc_threshold_deg <= 180):
        raise ValueError(f"gnc_threshold_deg: must be in (0, 180], got {gnc_threshold_deg}")
    if int(max_iterations) != max_iterations or max_iterations < 1:
        raise ValueError(f"max_iterations: must be an integer >= 1, got {max_iterations}")
    if on_disconnected not in ("split", "raise"):
        raise ValueError(f"on_disconnected: expected 'split' or 'raise', got {on_disconnected!r}")
    if node_ids is None:
        nodes = np.unique(e)
    else:
        nodes = np.asarray(node_ids)
        if nodes.ndim != 1 or (nodes.size and not np.issubdtype(nodes.dtype, np.integer)):
            raise ValueError(f"node_ids: expected (N,) integers, got shape {nodes.shape} dtype {nodes.dtype}")
        nodes = nodes.astype(np.int64)
        if len(np.unique(nodes)) != len(nodes):
            raise ValueError("node_ids: ids must be unique")
        missing = np.setdiff1d(e, nodes)
        if missing.size:
            raise ValueError(f"node_ids: edge node {int(missing[0])} is not in node_ids")
    N = len(nodes)
    if N == 0:
        raise ValueError("edges: empty graph (no nodes)")

    t0 = time.perf_counter()
    # Re-index ids to 0..N-1 in node order.
    sorter = np.argsort(nodes, kind="stable")
    idx = sorter[np.searchsorted(nodes, e, sorter=sorter)] if P else e
    used = w > 0
    ue = idx[used]
    adj = sp.coo_matrix((np.ones(len(ue)), (ue[:, 0], ue[:, 1])), shape=(N, N))
    n_comp, raw = connected_components(adj, directed=False)
    # Relabel components in order of their first node.
    _, first = np.unique(raw, return_index=True)
    relabel = np.empty(n_comp, dtype=np.int64)
    relabel[np.argsort(first)] = np.arange(n_comp)
    labels = relabel[raw]
    if n_comp > 1 and on_disconnected == "raise":
        sizes = np.bincount(labels)
        raise ValueError(f"edges: graph has {n_comp} connected components (sizes {sizes.tolist()})")

    R_w = np.tile(np.eye(3), (N, 1, 1))
    gnc_w = np.where(used, 1.0, 0.0)
    certified: bool | None = None
    w_rel = np.zeros(P)
    if used.any():
        w_rel[used] = np.maximum(w[used] / w[used].max(), _MIN_REL_WEIGHT)
    edge_comp = labels[idx[:, 0]] if P else np.zeros(0, dtype=np.int64)
    for c in range(n_comp):
        members = np.flatnonzero(labels == c)  # ascending = node order, members[0] is the anchor
        if len(members) < 2:
            continue
        ks = np.flatnonzero(used & (edge_comp == c))
        local = np.full(N, -1, dtype=np.int64)
        local[members] = np.arange(len(members))
        Rc, gw, cert = _solve_component(
            len(members), local[idx[ks]], R_rel[ks], w_rel[ks], solver, gnc_threshold_deg, max_iterations
        )
        R_w[members] = Rc
        gnc_w[ks] = np.clip(gw, 0.0, 1.0)
        if cert is not None:
            certified = cert if certified is None else (certified and cert)

    # Residuals: d_R(R_ij, R_j R_i^T) with camera-from-world R_i = R_wi^T.
    R_cw = np.swapaxes(R_w, -1, -2)
    if P:
        pred = R_cw[idx[:, 1]] @ R_w[idx[:, 0]]
        res = rotation_error_deg(R_rel, pred)
    else:
        res = np.zeros(0)
    ru, iu = res[used], idx[used]
    cnt = np.bincount(iu.ravel(), minlength=N)
    tot = np.bincount(iu.ravel(), weights=np.repeat(ru, 2), minlength=N)
    with np.errstate(invalid="ignore", divide="ignore"):
        node_res = np.where(cnt > 0, tot / np.maximum(cnt, 1), np.nan)
    rejected = used & (gnc_w < 0.5) if solver == "gnc_tls" else np.zeros(P, dtype=bool)
    dt = time.perf_counter() - t0

    return RotationAveragingResult(
        node_ids=nodes,
        rotations=R_w,
        node_residual_deg=node_res,
        edge_residual_deg=res,
        labels=labels,
        n_components=int(n_comp),
        used=used,
        rejected=rejected,
        gnc_weights=gnc_w,
        solver=solver,
        solve_time_s=dt,
        certified=certified,
    )


# --------------------------------------------------------------------------- evaluation


# --------------------------------------------------------------------------- fair accounting


