"""Before / after: one benchmark run alternately on a baseline checkout and on this tree.

    git worktree add /work/old-geocond <commit>         # outside the repo, the code before a change
    python benchmarks/ab.py --baseline /work/old-geocond --rounds 3 bench_predictor.py
    python benchmarks/ab.py --baseline /work/old-geocond --rounds 5 bench_predictor_stages.py --runs 50

Each round runs ``BASELINE/benchmarks/SCRIPT`` (with ``PYTHONPATH=BASELINE``, so the baseline's
``geocond_core`` / ``geocond_ros`` are imported; with ``--same-script`` this tree's script on the
baseline's code: the same measurement of both versions) and then this tree's ``benchmarks/SCRIPT``, in
alternation (on a shared host a slow moment then hits both alike); each run prints one JSON
object. Prints one JSON object: every run's numeric results, the 1-minute load average after each
run, and per metric the median over the rounds of baseline and current and their ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _flat(d: dict, prefix: str = "") -> dict[str, float]:
    out: dict[str, float] = {}
    for k, v in d.items():
        if isinstance(v, bool):
            continue
        if isinstance(v, (int, float)):
            out[prefix + k] = float(v)
        elif isinstance(v, dict):
            out |= _flat(v, f"{prefix}{k}.")
    return out


def _run(tree: Path, script: str, args: list[str], script_tree: Path | None = None) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(tree)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    path = (script_tree or tree) / "benchmarks" / script
    proc = subprocess.run([sys.executable, str(path), *args], cwd=tree, env=env,
                          capture_output=True, text=True, timeout=1800)
    if proc.returncode != 0:
        raise SystemExit(f"{tree}/benchmarks/{script} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", type=Path, required=True, help="checkout of the code before (a git worktree)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--same-script", action="store_true",
                    help="run this tree's benchmark script on both code versions (the same measurement; the "
                         "script must only use APIs both versions have)")
    ap.add_argument("script", help="benchmark script name in benchmarks/, e.g. bench_predictor.py")
    ap.add_argument("args", nargs=argparse.REMAINDER, help="arguments of the script")
    a = ap.parse_args()
    base = a.baseline.resolve()
    if not (base / "benchmarks" / a.script).is_file():
        raise SystemExit(f"{base}/benchmarks/{a.script}: not found (is --baseline a checkout of this project?)")
    runs: dict[str, list[dict[str, float]]] = {"baseline": [], "current": []}
    loads: list[float] = []
    for _ in range(a.rounds):
        for name, tree in (("baseline", base), ("current", ROOT)):
            runs[name].append(_flat(_run(tree, a.script, a.args, ROOT if a.same_script else None)))
            loads.append(round(os.getloadavg()[0], 2))
    keys = [k for k in runs["current"][0] if all(k in r for r in runs["baseline"] + runs["current"])]
    summary = {}
    for k in keys:
        b = statistics.median(r[k] for r in runs["baseline"])
        c = statistics.median(r[k] for r in runs["current"])
        summary[k] = {"baseline": round(b, 3), "current": round(c, 3), "ratio": round(c / b, 3) if b else None}
    print(json.dumps({"benchmark": "ab", "script": a.script, "args": a.args, "baseline": str(base),
                      "script_from": "current tree" if a.same_script else "each tree",
                      "rounds": a.rounds, "cpu_count": os.cpu_count(), "loadavg_1min_after_each_run": loads,
                      "median_over_rounds": summary, "runs": runs}))


if __name__ == "__main__":
    main()
