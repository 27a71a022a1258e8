"""``geocond demo``: the bundled bag through the live node graph, then the reliability table.

1. ``geocond launch --bag BAG --record OUT/outputs --exit-when-done`` (the supervised graph:
   predictor, pose_graph, bag_player, recorder; DDS on loopback), with ``config/demo.yaml``
   (the predictor runs bundle adjustment on every batch, so BA-always can be compared);
2. reads the recorded ``EdgeReliabilityArray`` messages and the bag's ground truth;
3. prints one line per batch (decisions of its edges, mean u, worst edge) and the quality
   summary (AUSE of GeoCond, native confidence and the backbone's own lost flag, GeoCond on the
   edges the backbone did not flag, AUC@30 FF / BA / gate, and rotation averaging of every method
   of :func:`geocond_core.evaluation.run_summary.pose_graph_comparison` on the same frames, unlocalised
   frames at 180 deg, with coverage within 5 / 10 deg), and writes ``OUT/report`` (report.md,
   metrics.json, edges.csv).

The same numbers come out of ``geocond eval BAG --refinement always`` without a ROS graph.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_BAG = ROOT / "bags" / "demo"
DEMO_CONFIG = ROOT / "config" / "demo.yaml"


def recorded_edges(out_bag: Path) -> list:
    """The ``EdgeReliabilityArray`` messages of a recorded bag, sorted by batch id (duplicates removed)."""
    from rclpy.serialization import deserialize_message

    from geocond_ros.bag import BagReader
    from msg_defs.msg import EdgeReliabilityArray

    arrays = {}
    for m in BagReader(out_bag).messages(["/geocond/edges"]):
        msg = deserialize_message(bytes(m.data), EdgeReliabilityArray)
        arrays.setdefault(int(msg.batch_id), msg)
    return [arrays[k] for k in sorted(arrays)]


def batch_table(run) -> list[str]:
    """One line per batch: frames, decision counts, mean u, the least reliable edge."""
    from geocond_core.control.decisions import DECISION_NAMES
    from geocond_core.evaluation.run_summary import edge_errors

    e = run.edges
    err = edge_errors(e["frame_ids"], e["T_ff"], run.gt)
    lines = [f"{'batch':>5} {'frames':<22} {'KEEP':>4} {'REF':>4} {'PRUNE':>5} {'VIEWS':>5} {'mean u':>6}  "
             f"{'least reliable edge (u, FF error)':<34}"]
    for b in np.unique(e["batch_id"]):
        m = e["batch_id"] == b
        frames = np.unique(e["frame_ids"][m])
        counts = [int((e["decision"][m] == c).sum()) for c in range(len(DECISION_NAMES))]
        k = np.flatnonzero(m)[np.argmax(e["u"][m])]
        worst = f"{e['frame_ids'][k, 0]}-{e['frame_ids'][k, 1]} u={e['u'][k]:.2f} err={err[k]:.1f} deg"
        span = f"{frames[0]}..{frames[-1]}"
        lines.append(f"{int(b):>5} {span:<22} {counts[0]:>4} {counts[1]:>4} {counts[2]:>5} "
                     f"{counts[3]:>5} {e['u'][m].mean():>6.2f}  {worst}")
    return lines


#: Marks a folder ``geocond demo`` created; only such a folder's own outputs are ever replaced.
MARKER = ".geocond-demo"
#: What a demo run writes inside OUT (removed before a new run of a marked folder).
_OWN = ("outputs", "logs", "report")


def check_inputs(args: argparse.Namespace) -> None:
    """Refuse a bad ``--bag`` / ``--config`` / ``--rate`` before any output is touched
    (:class:`geocond_core.errors.InputError` / :class:`geocond_ros.bag.BagError`)."""
    import math

    from geocond_core.errors import InputError
    from geocond_ros.bag import BagReader

    if not (isinstance(args.rate, (int, float)) and math.isfinite(args.rate) and args.rate >= 0):
        raise InputError(f"--rate: must be >= 0 (0 = as fast as the graph takes it), got {args.rate}")
    if not Path(args.config).is_file():
        raise InputError(f"--config: {args.config}: no such file")
    if not Path(args.bag).exists():
        raise InputError(f"--bag: {args.bag}: no such bag (a rosbag2 folder or an .mcap file)")
    BagReader(args.bag)  # opens the summary: a damaged or foreign file is refused here, not after OUT is emptied


def prepare_out(out: Path) -> None:
    """Make OUT ready: a new folder is created and marked; a folder this tool created (it holds
    :data:`MARKER`, or only ``outputs`` / ``logs`` / ``report`` as runs before the marker left it)
    has only those outputs replaced; an empty folder is adopted; any other existing path is
    refused -- nothing the tool did not create is ever deleted. A symbolic link
    at OUT or inside it is refused (:func:`geocond_core.safe_io.prepare_output_dir`)."""
    from geocond_core.errors import InputError
    from geocond_core.safe_io import prepare_output_dir

    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise InputError(f"--out: {out} is not a folder (or is a symbolic link); choose another --out")
    ours = out.is_dir() and ((out / MARKER).is_file() or {p.name for p in out.iterdir()} <= set(_OWN))
    if out.is_dir() and not ours:
        raise InputError(f"--out: {out} exists, is not empty and was not created by geocond demo; "
                         "nothing was changed (choose another --out or empty it)")
    if ours:
        for name in _OWN:
            p = out / name
            if p.is_symlink() or p.is_file():
                p.unlink()
            elif p.is_dir():
                shutil.rmtree(p)
    prepare_output_dir(out, "--out")
    (out / MARKER).write_text("created by geocond demo; its outputs/, logs/ and report/ are replaced by the next "
                              "run\n")


def run(args: argparse.Namespace) -> int:
    from geocond_ros.envcheck import EnvironmentMismatch, check_ros_start, one_line

    try:
        check_ros_start()
    except EnvironmentMismatch as exc:
        raise SystemExit(one_line(exc)) from exc  # geocond's main: "geocond demo: error: ..."
    from geocond_ros.edges import edges_from_message
    from geocond_ros.offline import (BagRun, concat_edges, format_summary, ground_truth_from_bag, lost_flags_from_bag,
                                     write_run_report)
    from geocond_core.evaluation.run_summary import summarize_run

    out = Path(args.out)
    check_inputs(args)
    prepare_out(out)
    rec = out / "outputs"
    cmd = [sys.executable, "-m", "geocond_ros.supervisor", "--bag", str(args.bag), "--config", str(args.config),
           "--record", str(rec), "--exit-when-done", "--rate", str(args.rate), "--log-dir", str(out / "logs"),
           "--status-period", "2"]
    print(f"geocond demo: replaying {args.bag} through the live graph (logs in {out / 'logs'})", flush=True)
    t0 = time.monotonic()
    rc = subprocess.call(cmd, cwd=ROOT)
    if rc != 0:
        print(f"geocond demo: the node graph exited with status {rc}; see {out / 'logs'}", file=sys.stderr)
        return rc
    arrays = recorded_edges(rec)
    if not arrays:
        print(f"geocond demo: no edge arrays were recorded in {rec}", file=sys.stderr)
        return 1
    gt = ground_truth_from_bag(args.bag)
    edges = concat_edges([edges_from_message(m) for m in arrays])
    result = BagRun(edges, gt, summarize_run(edges, gt, lost_flags_from_bag(args.bag)))
    print()
    print("\n".join(batch_table(result)))
    print()
    print("\n".join(format_summary(result.summary)))
    report = write_run_report(out / "report", result, "GeoCond demo: live graph on the bundled bag",
                              command="make demo")
    print(f"\noutput topics: {rec}\nreport: {report}\n({time.monotonic() - t0:.0f} s)")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="replay the bundled bag through the live node graph and report",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--bag", type=Path, default=DEFAULT_BAG, help="bag to replay (rosbag2 folder or .mcap)")
    p.add_argument("--out", type=Path, default=ROOT / "out" / "demo",
                   help="output folder: created and marked; a later run replaces only its own outputs, an unmarked "
                        "non-empty folder is refused")
    p.add_argument("--config", type=Path, default=DEMO_CONFIG, help="node parameters (ROS 2 params file)")
    p.add_argument("--rate", type=float, default=0.0, help="replay rate (0 = as fast as the graph takes it)")
    p.set_defaults(func=run)
