"""Dataset build throughput: table rows (image pairs) per minute.

Builds a small table (default 6 indoor scenes x 4 tuples of 5 frames = 240 rows) in a temporary
folder with the default builder settings (render, classical backbone on K = 6 permutations, BA,
teachers) and 1 and 2 worker processes. Prints one JSON object.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

from geocond_core.table_builder import BuildConfig, build_table


def main() -> None:
    scenes = int(sys.argv[1]) if len(sys.argv) > 1 else 6
    out = {"benchmark": "dataset_build", "scenes": scenes, "tuple_size": 5, "tuples_per_scene": 4,
           "orbit_permutations": 6, "image": "320x240"}
    for workers in (1, 2):
        with tempfile.TemporaryDirectory() as tmp:
            cfg = BuildConfig(families=("indoor",), scenes=scenes, seed=123)
            t0 = time.perf_counter()
            table = build_table(Path(tmp) / "t", cfg, workers=workers, progress=False)
            dt = time.perf_counter() - t0
        out[f"workers_{workers}"] = {"rows": len(table), "seconds": round(dt, 1),
                                     "rows_per_minute": round(60 * len(table) / dt, 1)}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
