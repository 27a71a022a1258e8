"""Head inference time per 10 pairs (one 5-frame tuple) on the CPU. Target: <= 0.2 ms.

Prints one JSON object: median / p90 milliseconds of ``GeoCondModel.predict`` (standardisation,
MLP forward, sigmoid, residual normalisation) for 10 pairs, with torch's default thread count
and with one thread, and the parameter count.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

from geocond_core.learn.head import load_checkpoint

MODEL = Path(__file__).resolve().parents[1] / "geocond_core" / "models" / "geocond_indoor.pt"


def _time(model, phi, psi, runs: int = 2000) -> tuple[float, float]:
    for _ in range(50):
        model.predict(phi, psi)
    t = np.empty(runs)
    for k in range(runs):
        t0 = time.perf_counter()
        model.predict(phi, psi)
        t[k] = time.perf_counter() - t0
    return float(np.median(t) * 1e3), float(np.percentile(t, 90) * 1e3)


def main() -> None:
    model = load_checkpoint(MODEL)
    rng = np.random.default_rng(0)
    phi, psi = rng.normal(size=(10, 7)), rng.normal(size=(10, 7))
    default_threads = torch.get_num_threads()
    med, p90 = _time(model, phi, psi)
    torch.set_num_threads(1)
    med1, p901 = _time(model, phi, psi)
    torch.set_num_threads(default_threads)
    print(json.dumps({"benchmark": "head", "pairs": 10, "parameters": model.num_parameters(),
                      "median_ms": round(med, 4), "p90_ms": round(p90, 4), "torch_threads": default_threads,
                      "median_ms_1_thread": round(med1, 4), "p90_ms_1_thread": round(p901, 4),
                      "target_ms": 0.2, "meets_target": min(med, med1) <= 0.2}))


if __name__ == "__main__":
    main()
