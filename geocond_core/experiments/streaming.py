"""Streaming frame reduction (paper supp.): the eviction policies of
:mod:`geocond_core.control.frame_buffer` compared on rendered streams.

:func:`streaming_experiment` compares the policies (plus the offline ``min-u`` ceiling, greedy
backward elimination with all frames known, and the full set) on rendered streams at 50/70/90%
discard: the kept frames are reconstructed by one backbone pass and scored by the median pose
error over their pairs (pooled over streams) and the largest uncovered gap, the largest
distance between consecutive kept stream positions, the stream's ends included, over
``stream_length - 1`` (0 = every frame kept; mean over streams). Pairwise scores come from
2-frame passes (:func:`geocond_core.experiments.viewsets.pairwise_passes`), available online as soon as
both frames have arrived. ``backbone_flag`` evicts as ``native`` does with the backbone's own ranking
(pairs its 2-frame pass could not place first, then native confidence).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Callable, Mapping

import numpy as np

from geocond_core.evaluation.run_summary import backbone_flag_score
from geocond_core.learn.features import all_pairs
from geocond_core.learn.head import GeoCondModel
from geocond_core.learn.teachers import gt_pose_error
from geocond_core.control.frame_buffer import largest_gap, offline_min_u_selection, run_buffer
from geocond_core.experiments.scaffold import SceneSource, render_source_scene, run_jobs

__all__ = ["StreamingConfig", "streaming_experiment"]

_SEED_SALT = 7103


# --------------------------------------------------------------------------- buffer


# --------------------------------------------------------------------------- policies


# --------------------------------------------------------------------------- selection helpers


# --------------------------------------------------------------------------- experiment
@dataclass(frozen=True)
class StreamingConfig(SceneSource):
    """Streams and discard rates of the streaming experiment (stored in ``metrics.json``)."""

    n_streams: int = 16
    stream_length: int = 20
    discards: tuple[float, ...] = (0.5, 0.7, 0.9)

    def __post_init__(self) -> None:
        if self.stream_length < 4 or self.n_streams < 1:
            raise ValueError("need stream_length >= 4 and n_streams >= 1")
        for d in self.discards:
            if not 0 < d < 1:
                raise ValueError(f"discards: expected values in (0, 1), got {d}")

    def capacity(self, discard: float) -> int:
        """Frames kept at a discard rate: ``max(2, round((1 - d) M))``."""
        return max(2, int(round((1.0 - discard) * self.stream_length)))


EXPERIMENT_POLICIES = ("uniform", "reservoir", "overlap", "native", "backbone_flag", "fusion", "uncertainty", "offline")


def _stream_data(args: tuple[StreamingConfig, int]) -> dict[str, Any]:
    """Render stream ``index``; all 2-frame pair passes; features and matches for later passes."""
    from geocond_core.backbones.classical import ClassicalBackbone
    from geocond_core.experiments.viewsets import pairwise_passes

    config, index = args
    seq, seed = render_source_scene(config, config.stream_length, index, _SEED_SALT)
    bb = ClassicalBackbone()
    images = list(seq.images)
    feats = bb.extract(images)
    pairs = all_pairs(len(images))
    matches = {(i, j): bb.match(feats[i], feats[j]) for i, j in pairs.tolist()}
    passes = pairwise_passes(bb, images, seq.K, pairs, features=feats, matches=matches)
    n_kp = np.array([ft.n for ft in feats])
    overlap = passes.num_inliers / np.maximum(np.minimum(n_kp[pairs[:, 0]], n_kp[pairs[:, 1]]), 1)
    return {"index": index, "seed": seed, "passes": passes, "overlap": overlap, "images": images, "K": seq.K,
            "gt": seq.cam_from_world, "features": feats, "matches": matches}


def _evaluate_kept(data: Mapping[str, Any], kept: np.ndarray) -> np.ndarray:
    """Pose errors ``(P,)`` of the pairs of one backbone pass over the kept frames (stream order)."""
    from geocond_core.backbones.classical import ClassicalBackbone

    k = np.sort(kept)
    bb = ClassicalBackbone()
    m = data["matches"]
    res = bb.run([data["images"][i] for i in k], data["K"][k], k, features=[data["features"][i] for i in k],
                 matches={(a, b): m[(int(k[a]), int(k[b]))] for a, b in all_pairs(len(k)).tolist()})
    return np.asarray(gt_pose_error(res.prediction, data["gt"][k]), np.float64)


def _matrix(pairs: np.ndarray, values: np.ndarray, M: int) -> np.ndarray:
    A = np.full((M, M), np.nan)
    A[pairs[:, 0], pairs[:, 1]] = values
    A[pairs[:, 1], pairs[:, 0]] = values
    return A


def streaming_experiment(model: GeoCondModel, calibration: Any, config: StreamingConfig = StreamingConfig(), *,
                         workers: int = 1, progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Compare the eviction policies on rendered streams (module docstring); returns the metrics.

    ``calibration``: a :class:`geocond_core.experiments.curation.FailureCalibration` for the fused policy.
    """
    say = progress or (lambda _m: None)
    jobs = [(config, k) for k in range(config.n_streams)]
    M = config.stream_length
    errs: dict[tuple[str, float], list[np.ndarray]] = {}
    gaps: dict[tuple[str, float], list[float]] = {}
    full_errs: list[np.ndarray] = []

    def consume(data: Mapping[str, Any]) -> None:
        ps = data["passes"]
        u = model.predict(ps.phi, ps.psi).uncertainty
        p = calibration.probabilities(u, ps.native)
        flag = backbone_flag_score(~ps.valid, ps.native)  # a pair the 2-frame pass could not place: flagged
        mats = {"u": _matrix(ps.pairs, u, M), "native": _matrix(ps.pairs, ps.native, M),
                "backbone_flag": _matrix(ps.pairs, flag, M),
                "p_geocond": _matrix(ps.pairs, p["geocond"], M), "p_native": _matrix(ps.pairs, p["native"], M),
                "overlap": _matrix(ps.pairs, data["overlap"], M)}
        cache: dict[tuple[int, ...], np.ndarray] = {}

        def evaluate(kept: np.ndarray) -> np.ndarray:
            key = tuple(int(x) for x in np.sort(kept))
            if key not in cache:
                cache[key] = _evaluate_kept(data, np.array(key))
            return cache[key]

        full_errs.append(evaluate(np.arange(M)))
        for d in config.discards:
            cap = config.capacity(d)
            for pol in EXPERIMENT_POLICIES:
                if pol == "offline":
                    kept = offline_min_u_selection(mats["u"], cap)
                elif pol == "uniform":
                    kept = run_buffer(pol, cap, mats, M, k=int(math.ceil(M / cap)))
                elif pol == "reservoir":
                    kept = run_buffer(pol, cap, mats, M, seed=int(data["seed"]))
                elif pol == "backbone_flag":
                    kept = run_buffer("native", cap, mats, M, key="backbone_flag")
                else:
                    kept = run_buffer(pol, cap, mats, M)
                errs.setdefault((pol, d), []).append(evaluate(kept))
                gaps.setdefault((pol, d), []).append(largest_gap(kept, M))

    for data in run_jobs(_stream_data, jobs, workers, progress=say, what="stream"):
        consume(data)

    table: dict[str, dict[str, dict[str, float]]] = {}
    for (pol, d), e in errs.items():
        allp = np.concatenate(e)
        table.setdefault(pol, {})[f"{d:g}"] = {
            "median_err": float(np.median(allp)), "mean_stream_median": float(np.mean([np.median(x) for x in e])),
            "catastrophic": float(np.mean(allp > 30.0)), "gap": float(np.mean(gaps[(pol, d)])),
            "gap_max": float(np.max(gaps[(pol, d)])), "n_pairs": int(allp.size), "kept": config.capacity(d)}
    fa = np.concatenate(full_errs)
    full = {"median_err": float(np.median(fa)), "mean_stream_median": float(np.mean([np.median(x) for x in full_errs])),
            "catastrophic": float(np.mean(fa > 30.0)), "gap": 0.0, "n_pairs": int(fa.size), "kept": M}
    return {"config": asdict(config), "model_id": model.model_id, "n_streams": config.n_streams, "full": full,
            "policies": table}


