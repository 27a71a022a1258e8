"""Dataset build throughput: table rows (image pairs) per minute, local processes vs Ray.

Builds a small table (default 6 indoor scenes x 4 tuples of 5 frames = 240 rows) in a temporary
folder with the default builder settings (render, classical backbone on K = 6 permutations, BA,
teachers) with each executor of ``--executors`` (default: 1 local process, 2 local processes, Ray
with a private local instance of 2 CPUs), ``--repeats`` times in alternation (the host is shared:
a slow moment hits every executor alike), and checks that every build wrote the same table
(the arrays of every shard, byte for byte). The Ray instance's start-up (once, before the first
Ray build) is reported separately, not counted in the rows/min. Prints one JSON object with the
median rows/min of each executor and the load average during the run.

    python benchmarks/bench_dataset.py [--scenes 6] [--repeats 1] [--executors local1,local2,ray2]
    python benchmarks/bench_dataset.py --executors ray2 --address auto   # an existing Ray cluster
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import tempfile
import time
import zipfile
from pathlib import Path

from geocond_core.executors import LocalExecutor, RayExecutor
from geocond_core.data.table_builder import BuildConfig, build_table


def _digest(folder: Path) -> str:
    h = hashlib.sha256()
    for shard in sorted((folder / "shards").glob("*.npz")):
        with zipfile.ZipFile(shard) as z:
            for name in sorted(z.namelist()):
                h.update(shard.name.encode() + name.encode() + z.read(name))
    return h.hexdigest()[:16]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=6)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--executors", default="local1,local2,ray2",
                    help="comma-separated: localN (N processes) or rayN (Ray, N CPUs of a private instance)")
    ap.add_argument("--address", default=None, help="Ray cluster to join instead of a private instance")
    args = ap.parse_args()
    kinds = args.executors.split(",")
    cfg = BuildConfig(families=("indoor",), scenes=args.scenes, seed=123)
    out: dict = {"benchmark": "dataset_build", "scenes": args.scenes, "tuple_size": 5, "tuples_per_scene": 4,
                 "orbit_permutations": 6, "image": "320x240", "repeats": args.repeats, "cpu_count": os.cpu_count()}
    ray_ex = None
    runs: dict[str, list[float]] = {k: [] for k in kinds}
    digests, loads = set(), []
    try:
        for _ in range(args.repeats):
            for kind in kinds:
                n = int(kind.lstrip("localray") or 1)
                if kind.startswith("ray"):
                    if ray_ex is None:
                        t0 = time.perf_counter()
                        ray_ex = RayExecutor(address=args.address, workers=n)
                        out["ray_start_s"] = round(time.perf_counter() - t0, 1)
                        out["ray"] = ray_ex.describe()
                    ex = ray_ex
                else:
                    ex = LocalExecutor(n)
                with tempfile.TemporaryDirectory() as tmp:
                    t0 = time.perf_counter()
                    table = build_table(Path(tmp) / "t", cfg, progress=False, executor=ex)
                    dt = time.perf_counter() - t0
                    digests.add(_digest(Path(tmp) / "t"))
                loads.append(os.getloadavg()[0])
                runs[kind].append(60 * len(table) / dt)
                out["rows"] = len(table)
    finally:
        if ray_ex is not None:
            ray_ex.close()
    for kind, r in runs.items():
        out[kind] = {"rows_per_minute_median": round(statistics.median(r), 1), "rows_per_minute": [round(x, 1) for x in r]}
    out["identical_tables"] = len(digests) == 1
    out["loadavg_1min_after_each_build"] = [round(x, 2) for x in loads]
    print(json.dumps(out))


if __name__ == "__main__":
    main()
