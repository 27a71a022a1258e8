"""``pose_graph``: accumulate reliability-weighted edges, publish global rotations.

Usage::

    python -m geocond_ros.nodes.pose_graph [--solver chordal_lm] [--window 0] [--ros-args ...]

Subscribes to ``msg_defs/EdgeReliabilityArray``. Each edge ``(frame_i, frame_j)`` enters the graph
with its feed-forward relative rotation (the refined one for REFINE edges that were refined) and
weight ``w = exp(-gamma u)``; PRUNE / REQUEST_VIEWS edges are kept out. An edge seen again in a
later batch is replaced when the new one has a lower uncertainty (the graph and this rule, the
run summary's too: :class:`geocond_core.control.edge_graph.EdgeGraph`). ``window`` > 0 keeps the
newest ``window`` frames only (sliding window); 0 keeps all. Once the arrays that have arrived are
in the graph, the weighted rotation averaging of :mod:`geocond_core.control.posegraph` runs (``solver``:
chordal_lm, shonan, gnc_tls) and the node publishes ``msg_defs/PoseGraphEstimate`` and a
``geometry_msgs/PoseArray`` (orientation = world-from-camera rotation; positions are zero: only
rotations are averaged).

**Under load** nothing is dropped: the subscription callback only decodes and inserts edges (about
a millisecond), and the solve runs on a worker thread, so the DDS reader queue (where an overrun
would overwrite arrays unseen) is drained while a solve runs. Each solve covers every array
received before it started; arrays that arrive during a solve are *coalesced* into the next
estimate (one estimate for several arrays; counted as ``coalesced`` on ``/diagnostics``).
``latency`` is measured from the receipt of the oldest array an estimate covers to its
publication. The outputs are latest-state topics, published reliable and *transient local*
(:func:`geocond_ros.qos.latched_qos`, depth ``qos_depth``): a viewer or SLAM back-end that subscribes
with transient-local durability after a solve still gets the newest estimate, Path and pose
(a volatile subscriber matches too and gets what is published after it joined). With ``window`` = 0 the solve time grows with
the graph; a streaming deployment bounds it with ``window``.

``mode``: ``rotation`` (default) is the above. ``full`` fuses whole poses
(:func:`geocond_core.control.fusion.fuse`): the same weighted rotation averaging, then 1DSfM (MFAS)
filtering of the translation directions, ``gtsam.TranslationRecovery``, and a Pose3 factor graph
whose noise models are the edges' published covariances (``T_true = T_est Exp(xi)``, ROS order
permuted to gtsam's; a batch's ``E`` edges among ``n`` frames derive from one backbone pass, so
their covariances count ``E / (n - 1)`` times wider there: ``fusion.tuple_inflation``), each batch's
translation scale a variable. Where overlapping batches both estimate a pair, each estimate is a
measurement of its own (one per pair and batch, the lowest ``u`` should a batch repeat a pair:
:meth:`~geocond_core.control.edge_graph.EdgeGraph.full_arrays`), as in the fusion experiment; the
rotation mode keeps one per pair. ``sfm`` stops after the
translation recovery. Both publish positions in the PoseArray and the trajectory as a
``nav_msgs/Path`` on ``path_topic`` (frames in id order; the largest connected component; scale
and origin are the gauge of the solve: first frame at the origin, the first batch's scale).
``full`` also publishes the newest fused frame (highest id) with its marginal covariance as a
``geometry_msgs/PoseWithCovarianceStamped`` on ``pose_topic`` (ROS order about the world frame's
axes, relative to the first frame, the batch scales marginalised: ``fuse``'s ``covariance_of``).
``fusion_robust:=gnc`` makes every step robust: the rotation averaging runs as ``gnc_tls`` (whatever
``solver`` says) and ``gtsam.GncLMOptimizer`` picks the Pose3 graph's inliers.

``join_components`` (rotation mode): PRUNE / REQUEST_VIEWS edges are kept apart as join
candidates (lowest ``u`` per pair, feed-forward rotation), and each solve adds the ones that join
the kept edges' connected components, lowest ``u`` first
(:meth:`geocond_core.control.edge_graph.EdgeGraph.arrays`): they form a forest, so frames that
only pruned edges reach get a rotation and the others keep theirs (the ``geocond_joined`` method
of the pose-graph reports measures it).

With ``journal`` set, every accepted edge (and join candidate) is appended to that file (one JSON
line, flushed) and the graph is restored from it at start-up, so a restarted node loses no accepted edge.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from geocond_core.control.edge_graph import EdgeGraph, fuses_refined  # EdgeGraph: also imported from here (benchmarks)
from geocond_ros.nodes import Limit, run_node
from geocond_ros.nodes.params import AUTOSTART, DIAGNOSTICS_PERIOD, MANAGED, QOS_DEPTH, Param, Parameters

NODE_NAME = "pose_graph"

MODES = ("rotation", "full", "sfm")
#: Every parameter, declared once (rclpy declaration, start-up validation and command-line flag);
#: ``solver`` is checked against :data:`geocond_core.control.posegraph.SOLVERS` when the node starts.
SPEC = Parameters([
    Param("edges_topic", "/geocond/edges", "Input msg_defs/EdgeReliabilityArray topic."),
    Param("estimate_topic", "/geocond/pose_graph", "Output msg_defs/PoseGraphEstimate topic."),
    Param("poses_topic", "/geocond/poses", "Output geometry_msgs/PoseArray topic (for viewers)."),
    Param("solver", "chordal_lm", "Rotation averaging solver: chordal_lm, shonan or gnc_tls.", flag=True),
    Param("window", 0, "Keep the newest N frames (0 = keep every frame).", Limit(0, 10_000_000), flag=True),
    Param("use_weights", True, "Weight edges by exp(-gamma u) from the edge array (False = uniform)."),
    Param("use_refined", True, "Use the refined rotation of REFINE edges that were refined."),
    Param("join_components", False, "rotation mode: keep PRUNE / REQUEST_VIEWS edges as join candidates and add, at "
                                    "each solve, the lowest-u ones that join the kept edges' components (a forest: "
                                    "frames the kept edges leave unconnected get a rotation, the others do not move)."),
    Param("journal", "", "Append-only JSON-lines file of accepted edges; restored at start-up ('' = off).", flag=True),
    Param("frame_id", "world", "frame_id of the published estimate."),
    QOS_DEPTH(10, "KEEP_LAST depth of the publishers (reliable, transient local: a transient-local subscriber that "
                  "joins late gets the newest qos_depth estimates; 1 = the latest only)."),
    Param("input_depth", 100, "KEEP_LAST depth of the edge-array subscription (reliable; arrays are small, a deep "
                              "reader queue absorbs bursts while a solve holds the interpreter).", Limit(1, 100_000)),
    DIAGNOSTICS_PERIOD,
    Param("mode", "rotation", "rotation: rotation averaging only (positions zero); full: rotations, MFAS-filtered "
                              "translation recovery and a Pose3 graph with the edges' covariances and per-batch "
                              "scales; sfm: without the Pose3 graph (geocond_core.control.fusion).",
          Limit(choices=MODES), flag=True),
    Param("fusion_robust", "none", "full / sfm modes: none, or gnc (truncated least squares on the Pose3 graph, and "
                                   "the rotation step by gnc_tls whatever solver says).",
          Limit(choices=("none", "gnc"))),
    Param("path_topic", "/geocond/path", "Output nav_msgs/Path of the fused trajectory (full / sfm modes)."),
    Param("pose_topic", "/geocond/pose", "Output geometry_msgs/PoseWithCovarianceStamped: the newest fused frame and "
                                         "its marginal covariance (full mode; the solve's gauge)."),
    MANAGED,
    AUTOSTART,
])
#: parameter -> (default, description), and the valid values checked at start-up (exit 2 naming the first bad one)
PARAMETERS: dict[str, tuple[Any, str]] = SPEC.table
LIMITS: dict[str, Limit] = SPEC.limits


def _node_class(managed: bool = False) -> type:
    """The node class; ``managed``: a lifecycle node (:mod:`geocond_ros.nodes.base`)."""
    from geometry_msgs.msg import Pose, PoseArray, Quaternion
    from rclpy.serialization import deserialize_message

    from geocond_core.geometry import matrix_to_quat
    from geocond_core.control.posegraph import SOLVERS, average_rotations
    from geocond_core.control.decisions import PRUNE, REQUEST_VIEWS
    from geocond_ros.conversions import MessageError, edge_frame_ids, transform_to_matrix
    from geocond_ros.nodes.base import node_base, wait_idle
    from geocond_ros.qos import latched_qos, output_qos
    from msg_defs.msg import EdgeReliabilityArray, PoseGraphEstimate

    def _read_edge(e: Any, f: str, field: str, weight: float | None = None) -> tuple[int, int, float, np.ndarray]:
        """``(i, j, u, T_ij from e.<field>)`` of edge ``e`` (named ``f``); ``MessageError`` naming the field
        for bad frame ids, a non-finite ``u``, a ``weight`` (when given) not finite and > 0, a bad pose."""
        i, j = edge_frame_ids(e, f)
        u = float(e.uncertainty)
        if not np.isfinite(u):
            raise MessageError(f"{f}.uncertainty: {u} is not finite")
        if weight is not None and not (np.isfinite(weight) and weight > 0):
            raise MessageError(f"{f}.weight: {weight} is not finite and > 0")
        return i, j, u, transform_to_matrix(getattr(e, field), name=f"{f}.{field}")

    class PoseGraphNode(node_base(managed)):
        """The pose-graph node; managed, deactivate publishes the estimate of every array received
        first, cleanup drops the graph (a journal restores it at the next configure)."""

        NAME, PARAMETERS = NODE_NAME, SPEC

        def prepare(self) -> None:
            self.journal = None
            self.pending = 0  # decoded arrays not yet covered by a published estimate
            self.solving = False  # the solver thread holds arrays it has not published yet
            self.lock = threading.Lock()  # the graph and the pending counters: callback vs solver thread
            self.wake = threading.Event()

        def drain(self) -> None:
            wait_idle(self.lock, lambda: not self.pending and not self.solving, 300.0, "the pose-graph solve")

        def release(self) -> None:
            if self.journal is not None:
                self.journal.close()
            self.journal = self.graph = None

        def configure(self) -> None:
            p = self.params
            if p["solver"] not in SOLVERS:
                raise ValueError(f"solver: must be one of {SOLVERS}, got {p['solver']!r}")
            self.graph = EdgeGraph(int(p["window"]))
            qos = latched_qos(int(p["qos_depth"]))  # latest-state topics: late joiners get the estimate
            self.pub_est = self.create_publisher(PoseGraphEstimate, p["estimate_topic"], qos)
            self.pub_poses = self.create_publisher(PoseArray, p["poses_topic"], qos)
            self.pub_path = None
            if p["mode"] != "rotation":
                from nav_msgs.msg import Path as PathMsg

                self.pub_path = self.create_publisher(PathMsg, p["path_topic"], qos)
            self.pub_pose = None
            if p["mode"] == "full":
                from geometry_msgs.msg import PoseWithCovarianceStamped

                self.pub_pose = self.create_publisher(PoseWithCovarianceStamped, p["pose_topic"], qos)
            self.create_subscription(EdgeReliabilityArray, p["edges_topic"], self._on_edges,
                                     output_qos(int(p["input_depth"])), raw=True)
            if p["journal"]:
                self.journal = self._open_journal(Path(p["journal"]))
            self.last_stamp = None
            self.pending_since = 0.0  # perf_counter() at the receipt of the oldest pending array
            self.coalesced = 0
            self.health.set_value("coalesced", "0")

        def _open_journal(self, path: Path):
            restored = 0
            if path.is_file():
                for n, line in enumerate(path.read_text().splitlines()):
                    try:
                        rec = json.loads(line)
                        full = None
                        if "T" in rec and self.params["mode"] != "rotation":
                            full = (np.array(rec["T"], float).reshape(4, 4), np.array(rec["cov"], float).reshape(6, 6),
                                    int(rec["batch"]))
                        R = np.array(rec["R"], float).reshape(3, 3)
                        if rec.get("candidate"):
                            ok = self.graph.add_candidate(int(rec["i"]), int(rec["j"]), R, float(rec["u"]))
                        else:
                            ok = self.graph.add(int(rec["i"]), int(rec["j"]), R, float(rec["w"]), float(rec["u"]), full)
                        restored += int(ok)
                    except (ValueError, KeyError, TypeError):
                        self.health.rejected(f"journal {path}: line {n + 1} unreadable (torn write?)")
            self.health.set_value("restored_edges", str(restored))
            if restored:
                print(f"{NODE_NAME}: restored {restored} edges from {path}", flush=True)
            path.parent.mkdir(parents=True, exist_ok=True)
            return open(path, "a", encoding="utf-8")

        def _on_edges(self, data: bytes) -> None:
            t0 = time.perf_counter()
            self.health.received()
            try:
                msg = deserialize_message(bytes(data), EdgeReliabilityArray)
            except Exception as exc:  # noqa: BLE001
                self.health.rejected(f"EdgeReliabilityArray: undecodable CDR ({exc})")
                return
            with self.lock:
                try:
                    self._add_edges(msg)
                except Exception as exc:  # noqa: BLE001 - a bug must not kill the node; count it
                    self.health.rejected(f"EdgeReliabilityArray (batch {msg.batch_id}): processing failed "
                                         f"({type(exc).__name__}: {exc})")
                    return
                self.last_stamp = msg.header.stamp
                if self.pending == 0:
                    self.pending_since = t0
                self.pending += 1
            self.wake.set()

        def _add_edges(self, msg: Any) -> None:
            accepted = 0
            join = self._joins()
            for k, e in enumerate(msg.edges):
                if e.decision in (PRUNE, REQUEST_VIEWS):
                    if join:
                        accepted += self._add_candidate(e, f"EdgeReliabilityArray.edges[{k}]")
                    continue
                # rotation: refined for REFINE edges; full / sfm: the pose the covariance describes (refined if refined)
                use_ref = fuses_refined(bool(e.refined), int(e.decision), use_refined=self.params["use_refined"],
                                        mode=self.params["mode"])
                field = "refined_j_from_i" if use_ref else "ff_j_from_i"
                f = f"EdgeReliabilityArray.edges[{k}]"
                w = float(e.weight) if self.params["use_weights"] else 1.0
                try:
                    i, j, u, T = _read_edge(e, f, field, w)
                except MessageError as exc:
                    self.health.rejected(str(exc))
                    continue
                full = None
                if self.params["mode"] != "rotation":
                    cov = np.asarray(e.covariance, np.float64).reshape(6, 6)
                    if not (np.isfinite(cov).all() and np.all(np.linalg.eigvalsh(0.5 * (cov + cov.T)) > 0)):
                        self.health.rejected(f"{f}.covariance: not finite and positive definite")
                        continue
                    full = (T, cov, int(msg.batch_id))
                if self.graph.add(i, j, T[:3, :3], w, u, full):
                    accepted += 1
                    if self.journal is not None:
                        rec = {"i": i, "j": j, "u": u, "w": w, "R": T[:3, :3].ravel().tolist()}
                        if full is not None:
                            rec |= {"T": T.ravel().tolist(), "cov": full[1].ravel().tolist(), "batch": full[2]}
                        self.journal.write(json.dumps(rec) + "\n")
            if self.journal is not None and accepted:
                self.journal.flush()
                os.fsync(self.journal.fileno())

        def _joins(self) -> bool:
            """Whether pruned edges join components (``join_components``, rotation mode only)."""
            return bool(self.params["join_components"]) and self.params["mode"] == "rotation"

        def _add_candidate(self, e: Any, f: str) -> int:
            """A pruned edge as a join candidate (feed-forward rotation); 1 when the graph took it."""
            try:
                i, j, u, T = _read_edge(e, f, "ff_j_from_i")
            except MessageError as exc:
                self.health.rejected(str(exc))
                return 0
            if not self.graph.add_candidate(i, j, T[:3, :3], u):
                return 0
            if self.journal is not None:
                self.journal.write(json.dumps({"i": i, "j": j, "u": u, "R": T[:3, :3].ravel().tolist(),
                                               "candidate": True}) + "\n")
            return 1

        def _solve_and_publish(self) -> None:
            """Solve the graph as it is now and publish; covers every pending array (solver thread)."""
            with self.lock:
                t0, n, stamp = self.pending_since, self.pending, self.last_stamp
                self.pending = 0
                nodes, edges, R, w = self.graph.arrays(join=self._joins())
            if n > 1:
                self.coalesced += n - 1
                self.health.set_value("coalesced", str(self.coalesced))
            if len(edges) == 0:
                return
            if self.params["mode"] != "rotation":
                self._fuse_and_publish(stamp, t0)
                return
            res = average_rotations(edges, R, w, solver=self.params["solver"], node_ids=nodes)
            header = self.get_clock().now().to_msg()
            est = PoseGraphEstimate(solver=res.solver, solve_time=float(res.solve_time_s),
                                    edges_used=int(res.used.sum()), edges_pruned=int((~res.used).sum()))
            est.header.stamp = stamp if stamp is not None else header
            est.header.frame_id = self.params["frame_id"]
            est.frame_ids = [int(n) for n in res.node_ids]
            q = matrix_to_quat(res.rotations)
            est.world_from_camera = [Quaternion(x=float(a[0]), y=float(a[1]), z=float(a[2]), w=float(a[3])) for a in q]
            est.node_residual_deg = [float(x) if np.isfinite(x) else 0.0 for x in res.node_residual_deg]
            est.component = [int(c) for c in res.labels]
            arr = PoseArray(header=est.header)
            arr.poses = [Pose(orientation=o) for o in est.world_from_camera]
            self.pub_est.publish(est)
            self.pub_poses.publish(arr)
            self.health.published(2)
            self.health.record_latency(time.perf_counter() - t0)
            self.health.set_value("nodes", str(len(nodes)))
            self.health.set_value("edges", str(len(edges)))
            self.health.set_value("components", str(res.n_components))

        def fusion_rotation_solver(self) -> str:
            """The rotation step of full / sfm fusion: ``gnc_tls`` with ``fusion_robust:=gnc`` (robust at every
            step), else ``solver`` (``shonan`` runs as ``chordal_lm`` here)."""
            if self.params["fusion_robust"] == "gnc":
                return "gnc_tls"
            return self.params["solver"] if self.params["solver"] != "shonan" else "chordal_lm"

        def _fuse_and_publish(self, stamp: Any, t0: float) -> None:
            """Full-pose fusion (mode full / sfm) -> PoseGraphEstimate, PoseArray with positions, nav_msgs/Path."""
            from geometry_msgs.msg import Point, PoseStamped, PoseWithCovarianceStamped
            from nav_msgs.msg import Path as PathMsg

            from geocond_core.control.fusion import fuse

            with self.lock:
                fids, T, cov, batch, w = self.graph.full_arrays()
            if len(fids) == 0:
                return
            ts = time.perf_counter()
            newest = int(np.max(fids))
            res = fuse(fids, T, batch, w, cov, mode=self.params["mode"], robust=self.params["fusion_robust"],
                       rotation_solver=self.fusion_rotation_solver(), covariance_of=[newest])
            solve_s = time.perf_counter() - ts
            ids = res.node_ids[res.fused]
            T_cw = res.cam_from_world[res.fused]
            R_wc = np.swapaxes(T_cw[:, :3, :3], 1, 2)
            centres = res.centres[res.fused]
            q = matrix_to_quat(R_wc)
            header = self.get_clock().now().to_msg()
            est = PoseGraphEstimate(solver=f"{self.params['mode']}:{self.fusion_rotation_solver()}",
                                    solve_time=float(solve_s),
                                    edges_used=int((res.used & res.direction_inlier).sum()),
                                    edges_pruned=int(len(fids) - (res.used & res.direction_inlier).sum()))
            est.header.stamp = stamp if stamp is not None else header
            est.header.frame_id = self.params["frame_id"]
            est.frame_ids = [int(n) for n in ids]
            est.world_from_camera = [Quaternion(x=float(a[0]), y=float(a[1]), z=float(a[2]), w=float(a[3])) for a in q]
            est.node_residual_deg = [0.0] * len(ids)
            est.component = [0] * len(ids)
            poses = [Pose(position=Point(x=float(c[0]), y=float(c[1]), z=float(c[2])), orientation=o)
                     for c, o in zip(centres, est.world_from_camera)]
            arr = PoseArray(header=est.header, poses=poses)
            path = PathMsg(header=est.header, poses=[PoseStamped(header=est.header, pose=ps) for ps in poses])
            self.pub_est.publish(est)
            self.pub_poses.publish(arr)
            self.pub_path.publish(path)
            published = 3
            if self.pub_pose is not None and newest not in res.pose_covariance:
                self.health.set_value("pose", f"frame {newest}: no marginal covariance (not fused, or gtsam found "
                                              "the system indeterminate); not published")
            elif self.pub_pose is not None:
                self.health.set_value("pose", f"frame {newest}" + (
                    f" (a fused piece's scale is unobservable: marginals under a weak prior, std {res.scale_prior:g}, "
                    "on the batch log-scales)" if res.scale_prior else "") + (
                    f" (the edges disagree more than their covariances say: marginals scaled by the variance factor "
                    f"{res.covariance_scale:.3g}, global test)" if res.covariance_scale != 1.0 else ""))
                k = int(np.flatnonzero(ids == newest)[0])
                msg = PoseWithCovarianceStamped(header=est.header)
                msg.pose.pose = poses[k]
                msg.pose.covariance = [float(v) for v in res.pose_covariance[newest].ravel()]
                self.pub_pose.publish(msg)
                published += 1
            self.health.published(published)
            self.health.record_latency(time.perf_counter() - t0)
            self.health.set_value("nodes", str(len(ids)))
            self.health.set_value("edges", str(len(fids)))
            if res.redundancy > 0:  # full mode: the joint solve's a-posteriori variance factor (chi2 / r)
                self.health.set_value("variance_factor", f"{res.variance_factor:.3g} on {res.redundancy:g} redundant dof")

        def _solver(self) -> None:
            while True:
                self.wake.wait(0.1)
                self.wake.clear()
                with self.lock:
                    pending = self.pending
                    self.solving = bool(pending)
                if not pending:
                    if self.stop:
                        return
                    continue
                try:
                    self._solve_and_publish()
                except Exception as exc:  # noqa: BLE001 - a bug must not kill the node; count it
                    self.health.rejected(f"pose graph solve failed ({type(exc).__name__}: {exc})")
                finally:
                    with self.lock:
                        self.solving = False

        def serve(self) -> int:
            solver = threading.Thread(target=self._solver, name="pose-graph-solver", daemon=True)
            solver.start()
            self.spin_until_stopped()
            solver.join(timeout=30.0)  # publish the estimate of what was received
            return 0

        def close(self) -> None:
            if self.journal is not None:
                self.journal.close()

    return PoseGraphNode


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The pose-graph node's flags (all optional overrides of the ROS parameters) and ``--ros-args``."""
    SPEC.add_arguments(parser)


def run(args: argparse.Namespace) -> int:
    """Run the pose-graph node with parsed ``args`` until SIGINT / SIGTERM; returns the exit status."""
    return run_node(NODE_NAME, _node_class, args, SPEC.cli, start_errors=(ValueError, OSError),
                    ready=lambda n: f"solver {n.params['solver']}")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m geocond_ros.nodes.pose_graph",
                                     description="Weighted rotation averaging over reliability-scored edges.")
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
