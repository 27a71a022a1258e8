"""The pose-graph experiment in the pipeline the nodes run: streams of overlapping tuples.

For each of ``n_streams`` rendered camera streams of ``frames`` poses (scene and trajectory seeded
from ``(seed, family, k)``, distinct from the table builder's and the view sets' scenes), the
stream is cut as the ``batcher`` node cuts it: tuples of ``tuple_size`` = 5 consecutive frames,
stride 2. Every tuple goes through the backbone (``classical`` or ``classical-silent``, by registry
name) and the predictor's own code, :func:`geocond_core.control.decisions.assess` with the predictor's
default policy (:meth:`DecisionPolicy.for_model`: the checkpoint's calibration and gate threshold,
``gamma = 1``, feature stride 8), so the edges are those the predictor publishes: ``u``, weight
``exp(-u)`` (0 for PRUNE / REQUEST_VIEWS), feed-forward ``T_ij``, the native-confidence feature,
and the backbone's own lost flag of each pair.

A pair seen by several tuples is fused as the ``pose_graph`` node fuses it: one measurement, the
lowest-``u`` one (other methods use their own score in its place, see
:func:`geocond_core.evaluation.run_summary.pose_graph_errors`). Refinement is off (the node then uses the
feed-forward rotation). Every method is scored on every frame of every stream, a frame it leaves
unlocalised counts 180 deg (:func:`geocond_core.control.posegraph.fair_rotation_errors`); reported: the
median over all frames with a bootstrap 95% CI over streams, the mean, and the coverage within 5
and 10 deg, plus the ratio of GeoCond-weighted to the best of uniform, native-weighted and
GNC-TLS.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from geocond_core.learn.features import FEATURE_NAMES
from geocond_core.learn.head import GeoCondModel
from geocond_core.metrics import ause, bootstrap_ci
from geocond_core.evaluation.rotation_errors import coverage_summary
from geocond_core.evaluation.run_summary import POSE_GRAPH_METHODS, backbone_flag_score, edge_errors, pose_graph_errors
from geocond_core.experiments.scaffold import SceneSource, render_source_scene, run_jobs

__all__ = ["StreamConfig", "stream_edges", "tuple_stream_experiment"]

_SEED_SALT = 7104  # keeps these scenes distinct from the tables' (table builder) and the view sets' (7101)
FEATURE_STRIDE = 8  # the predictor node's feature_stride default


@dataclass(frozen=True)
class StreamConfig(SceneSource):
    """What the tuple-stream experiment renders and solves (stored in its ``metrics.json``)."""

    n_streams: int = 12
    frames: int = 15
    tuple_size: int = 5
    stride: int = 2
    backbone: str = "classical-silent"
    gnc_threshold_deg: float = 20.0
    n_boot: int = 1000

    def __post_init__(self) -> None:
        if self.n_streams < 1:
            raise ValueError(f"n_streams: expected >= 1, got {self.n_streams}")
        if not 2 <= self.tuple_size <= self.frames:
            raise ValueError(f"need 2 <= tuple_size <= frames, got {self.tuple_size}, {self.frames}")
        if self.stride < 1:
            raise ValueError(f"stride: expected >= 1, got {self.stride}")


def stream_edges(config: StreamConfig, index: int, model: GeoCondModel) -> dict[str, Any]:
    """Render stream ``index``, run backbone + predictor on its tuples; returns the edge arrays
    (``batch_id, frame_ids (P,2), T_ff, u, weight, decision, native, lost (P,)``) and ``gt``
    (frame id -> camera-from-world 4x4)."""
    from geocond_core.backbones import make_backbone
    from geocond_core.control.decisions import PRUNE, REQUEST_VIEWS, DecisionPolicy, assess

    seq, seed = render_source_scene(config, config.frames, index, _SEED_SALT)
    backbone = make_backbone(config.backbone)
    policy = DecisionPolicy(failure_threshold_deg=float((model.calibration or {}).get("tau_deg", 30.0))
                            ).for_model(model)
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("batch_id", "frame_ids", "T_ff", "u", "weight", "decision",
                                                          "native", "lost")}
    for b, start in enumerate(range(0, config.frames - config.tuple_size + 1, config.stride)):
        w = np.arange(start, start + config.tuple_size)
        pred = backbone(list(seq.images[w]), seq.K[w], w.astype(np.int64))
        a = assess(pred, model, policy, stride=FEATURE_STRIDE)
        pruned = np.isin(a.decision, (PRUNE, REQUEST_VIEWS))
        parts["batch_id"].append(np.full(len(a.u), b, np.int64))
        parts["frame_ids"].append(a.frame_ids)
        parts["T_ff"].append(a.T_ff)
        parts["u"].append(a.u)
        parts["weight"].append(np.where(pruned, 0.0, a.weight))
        parts["decision"].append(a.decision)
        parts["native"].append(a.phi[:, FEATURE_NAMES.index("native_conf")])
        parts["lost"].append(pred.lost[a.pairs[:, 0]] | pred.lost[a.pairs[:, 1]])
    out: dict[str, Any] = {k: np.concatenate(v) for k, v in parts.items()}
    out["gt"] = {int(i): seq.cam_from_world[i].copy() for i in range(config.frames)}
    out["index"], out["scene_seed"] = int(index), seed
    return out


def _job(args: tuple[StreamConfig, int, Any]) -> dict[str, Any]:
    config, index, model = args
    import torch

    torch.set_num_threads(1)
    return stream_edges(config, index, model)


def tuple_stream_experiment(model: GeoCondModel, config: StreamConfig = StreamConfig(), *, workers: int = 1,
                            progress: Callable[[str], None] | None = None,
                            cache: str | Path | None = None) -> dict[str, Any]:
    """Run the experiment (module docstring); returns its metrics (``_``-keys: per-frame arrays).

    ``cache``: a pickle file of the streams' edges (:func:`stream_edges` of every stream), read when
    it exists and was written for the same config and model, else written after the passes (so the
    methods can be re-solved without re-running the backbone)."""
    import pickle

    say = progress or (lambda _m: None)
    key = (json.dumps(asdict(config), sort_keys=True), model.model_id)
    if cache is not None and Path(cache).is_file():
        with open(cache, "rb") as f:
            stored = pickle.load(f)
        if stored.get("key") == key:
            say(f"streams read from {cache}")
            return _solve(model, config, stored["streams"])
    jobs = [(config, k, model) for k in range(config.n_streams)]
    streams = list(run_jobs(_job, jobs, workers, progress=say, what="stream"))
    if cache is not None:
        Path(cache).parent.mkdir(parents=True, exist_ok=True)
        with open(cache, "wb") as f:
            pickle.dump({"key": key, "streams": streams}, f)
    return _solve(model, config, streams)


def _solve(model: GeoCondModel, config: StreamConfig, streams: list[dict[str, Any]]) -> dict[str, Any]:
    """The metrics of :func:`tuple_stream_experiment` from the streams' edges."""
    per: dict[str, list[np.ndarray]] = {}
    has_flags = any(s["lost"].any() for s in streams)
    for s in streams:
        _, errs = pose_graph_errors(s["frame_ids"], s["T_ff"][:, :3, :3], s["gt"], u=s["u"], weight=s["weight"],
                                    native=s["native"], lost=s["lost"] if has_flags else None,
                                    gnc_threshold_deg=config.gnc_threshold_deg)
        for m, e in errs.items():
            per.setdefault(m, []).append(e)
    methods_present = [m for m in POSE_GRAPH_METHODS if m in per]
    idx = np.arange(len(streams))
    methods: dict[str, dict[str, float]] = {}
    for m in methods_present:
        ci = bootstrap_ci(lambda r, m=m: float(np.median(np.concatenate([per[m][k] for k in r]))), idx,
                          n_boot=config.n_boot, seed=config.seed)
        methods[m] = coverage_summary(np.concatenate(per[m])) | {"low": ci.low, "high": ci.high}
    baselines = [m for m in ("uniform", "native", "gnc") if m in methods]

    def ratio(r: np.ndarray) -> float:
        med = {m: float(np.median(np.concatenate([per[m][k] for k in r]))) for m in ["geocond", *baselines]}
        best = min(med[m] for m in baselines)
        return med["geocond"] / best if best > 0 else float("inf") if med["geocond"] > 0 else 1.0

    rci = bootstrap_ci(ratio, idx, n_boot=config.n_boot, seed=config.seed)
    best = min(baselines, key=lambda m: methods[m]["median"])
    # edge-level ranking on every published edge (the backbone flag as a baseline)
    e = np.concatenate([edge_errors(s["frame_ids"], s["T_ff"], s["gt"]) for s in streams])
    u = np.concatenate([s["u"] for s in streams])
    nat = np.concatenate([s["native"] for s in streams])
    lost = np.concatenate([s["lost"] for s in streams])
    ok = ~lost
    edges = {"n": int(e.size), "n_flagged": int(lost.sum()), "median_err": float(np.median(e)),
             "catastrophic_rate": float(np.mean(e > 30.0)),
             "ause": {"geocond": float(ause(e, u)), "native": float(ause(e, nat)),
                      "backbone_flag": float(ause(e, backbone_flag_score(lost, nat)))},
             "ause_unflagged": {"n": int(ok.sum()), **({"geocond": float(ause(e[ok], u[ok])),
                                                         "native": float(ause(e[ok], nat[ok]))} if ok.sum() > 1 else {})},
             "pruned_rate": float(np.mean(np.concatenate([s["weight"] for s in streams]) == 0))}
    n_frames = int(sum(len(v) for v in per["uniform"]))
    return {"config": asdict(config), "model_id": model.model_id, "n_streams": len(streams), "n_frames": n_frames,
            "methods": methods, "edges": edges, "best_baseline": best,
            "geocond_over_best_baseline": {"ratio": rci.estimate, "low": rci.low, "high": rci.high},
            "_per_frame": {m: np.concatenate(v) for m, v in per.items()}}


