"""Build a pair table from rendered scenes: render -> backbone (+K permutations) -> BA -> teachers.

For every scene of the plan (families x scenes) the builder renders one trajectory, cuts it into
``tuples_per_scene`` tuples of ``tuple_size`` consecutive frames (evenly spaced windows), and for
every tuple runs the orbit teacher (K backbone passes over frame permutations, the first in the
original order, which is the feed-forward pass giving ``phi`` and ``psi``), bundle adjustment of
that pass (``err_ba``, ``psi_ba``), cycle residuals over the pass's independent two-view edges,
and the ground-truth conditioning (features of a ground-truth "prediction" built from the
rendered depth and poses). One row per pair.

Splits are scene-disjoint: within each family the scene indices are shuffled with the build seed
and cut by ``split_fractions``. Each scene's seed is derived from ``(seed, family, index)`` with
``numpy.random.SeedSequence``, so a table is deterministic for its configuration, and a scene's
rows do not depend on which other scenes were built (resuming after an interruption skips the
scenes whose shard exists and gives the same table).
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .executors import Executor, LocalExecutor, backbone_resources
from .features import all_pairs, conditioning_features, pose_encoding
from .geometry import pose_error_deg, relative_poses
from .pairtable import PairTable, load_table, shard_path, write_shard
from .prediction import Prediction

__all__ = ["BuildConfig", "ScenePlan", "build_table", "plan_scenes", "rows_for_tuple", "scene_rows",
           "scene_folder_table", "gt_conditioning", "tuple_windows"]


@dataclass(frozen=True)
class BuildConfig:
    """What a table is built from; stored in the table's ``meta.json``."""

    families: tuple[str, ...] = ("indoor",)
    scenes: int = 20                  # per family
    frames_per_scene: int = 14
    tuple_size: int = 5
    tuples_per_scene: int = 4
    trajectory: str = "mixed"
    width: int = 320
    height: int = 240
    seed: int = 0
    orbit_permutations: int = 6
    split_fractions: tuple[float, float, float] = (0.7, 0.15, 0.15)
    name: str = ""

    def __post_init__(self) -> None:
        if self.tuple_size < 2 or self.frames_per_scene < self.tuple_size:
            raise ValueError(f"need 2 <= tuple_size <= frames_per_scene, got {self.tuple_size}, {self.frames_per_scene}")
        if self.scenes < 1 or self.tuples_per_scene < 1:
            raise ValueError("scenes and tuples_per_scene must be >= 1")
        if abs(sum(self.split_fractions) - 1.0) > 1e-9 or min(self.split_fractions) < 0:
            raise ValueError(f"split_fractions must be non-negative and sum to 1, got {self.split_fractions}")


@dataclass(frozen=True)
class ScenePlan:
    scene: str
    family: str
    index: int
    seed: int
    split: str


def plan_scenes(config: BuildConfig) -> list[ScenePlan]:
    """Every scene of the table with its derived seed and (scene-disjoint) split."""
    plans = []
    for f_idx, family in enumerate(config.families):
        order = np.random.default_rng([config.seed, f_idx, 7]).permutation(config.scenes)
        n_train = int(round(config.split_fractions[0] * config.scenes))
        n_val = int(round(config.split_fractions[1] * config.scenes))
        if config.scenes >= 3:  # every split gets at least one scene
            n_train = min(max(n_train, 1), config.scenes - 2)
            n_val = min(max(n_val, 1), config.scenes - n_train - 1)
        split_of = {}
        for rank, idx in enumerate(order):
            split_of[int(idx)] = "train" if rank < n_train else ("val" if rank < n_train + n_val else "test")
        for idx in range(config.scenes):
            seed = int(np.random.SeedSequence([config.seed, f_idx, idx]).generate_state(1)[0] % (2**31))
            plans.append(ScenePlan(f"{family}-{idx:04d}", family, idx, seed, split_of[idx]))
    return plans


def tuple_windows(n_frames: int, tuple_size: int, count: int) -> list[list[int]]:
    """``count`` evenly spaced windows of ``tuple_size`` consecutive frame indices (deduplicated)."""
    starts = np.unique(np.round(np.linspace(0, n_frames - tuple_size, count)).astype(int))
    return [list(range(s, s + tuple_size)) for s in starts]


def gt_conditioning(depth: np.ndarray, valid: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray,
                    frame_ids: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """Conditioning features ``(P, 7)`` of the ground truth (rendered depth ``(S,H,W)``, poses)."""
    gt = Prediction.from_arrays(cam_from_world, K, np.where(valid, depth, 1.0).astype(np.float32),
                                confidence=valid.astype(np.float32), valid=valid, frame_ids=frame_ids,
                                backbone="ground-truth")
    return conditioning_features(gt, pairs)[1]


def rows_for_tuple(images: np.ndarray, K: np.ndarray, gt_T: np.ndarray, depth: np.ndarray | None,
                   valid: np.ndarray | None, frame_ids: np.ndarray, backbone: Any, orbit_permutations: int,
                   seed: int) -> dict[str, np.ndarray]:
    """Table columns (without scene/family/split/tuple_index) for every pair of one tuple.

    ``images (S,H,W,3)`` uint8, ``K (S,3,3)``, ground-truth ``gt_T (S,4,4)`` camera-from-world,
    ground-truth ``depth``/``valid (S,H,W)`` or ``None`` (then the ``gt_*`` columns are NaN).
    """
    from . import teachers
    from .refine import bundle_adjust

    # Run 0 of the orbit ensemble is the original order: it doubles as the feed-forward pass.
    orbit = teachers.orbit_variance(backbone, list(images), K, frame_ids, num_permutations=orbit_permutations,
                                    seed=seed, include_identity=True)
    result = orbit.results[0]
    pred = result.prediction
    pairs, phi = conditioning_features(pred)
    T_ff = relative_poses(pred.extrinsics, pairs)
    T_gt = relative_poses(gt_T, pairs)
    err_ff, rot_ff, trans_ff = pose_error_deg(T_ff, T_gt, return_components=True)
    ba = bundle_adjust(result)
    T_ba = relative_poses(ba.extrinsics, pairs) if ba.success else T_ff
    err_ba = pose_error_deg(T_ba, T_gt)
    edges = teachers.pairwise_edges_from_result(result, pairs)
    cycle = teachers.cycle_residuals(pairs, edges.rotations, len(frame_ids), valid=edges.valid)
    if depth is not None and valid is not None:
        gt_phi = gt_conditioning(depth, valid, K, gt_T, frame_ids, pairs)
    else:
        gt_phi = np.full((len(pairs), 7), np.nan)
    ratio = pred.pair_stats.get("inlier_ratio")
    inlier = ratio[pairs[:, 0], pairs[:, 1]] if ratio is not None else np.full(len(pairs), np.nan)
    return {
        "frame_i": frame_ids[pairs[:, 0]].astype(np.int64), "frame_j": frame_ids[pairs[:, 1]].astype(np.int64),
        "phi": phi, "psi": pose_encoding(T_ff), "psi_ba": pose_encoding(T_ba), "psi_gt": pose_encoding(T_gt),
        "native": phi[:, 6].copy(),
        "inlier_ratio": inlier.astype(np.float64), "err_ff": err_ff, "err_ba": err_ba,
        "rot_err_ff": rot_ff, "trans_err_ff": trans_ff, "orbit": orbit.u[pairs[:, 0], pairs[:, 1]],
        "cycle": np.asarray(cycle, np.float64), "gt_overlap": gt_phi[:, 1], "gt_parallax": gt_phi[:, 0],
        "gt_rotation": gt_phi[:, 3], "lost": pred.lost[pairs[:, 0]] | pred.lost[pairs[:, 1]],
    }


def scene_rows(plan: ScenePlan, config: BuildConfig, backbone: Any | None = None) -> dict[str, np.ndarray]:
    """Render one scene and return its rows (all tuples)."""
    from .backbones.classical import ClassicalBackbone
    from .synth import render_scene

    backbone = backbone or ClassicalBackbone()
    seq = render_scene(plan.family, config.frames_per_scene, config.trajectory, plan.seed,
                       config.width, config.height)
    parts: list[dict[str, np.ndarray]] = []
    for t_idx, window in enumerate(tuple_windows(len(seq), config.tuple_size, config.tuples_per_scene)):
        w = np.asarray(window)
        rows = rows_for_tuple(seq.images[w], seq.K[w], seq.cam_from_world[w], seq.depth[w], seq.valid[w],
                              w.astype(np.int64), backbone, config.orbit_permutations, plan.seed + t_idx)
        n = len(rows["err_ff"])
        rows |= {"scene": np.array([plan.scene] * n), "family": np.array([plan.family] * n),
                 "split": np.array([plan.split] * n), "tuple_index": np.full(n, t_idx, np.int64)}
        parts.append(rows)
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def scene_folder_table(folder: Any, tuple_size: int = 5, backbone: Any | None = None,
                       orbit_permutations: int = 6, seed: int = 0, family: str | None = None,
                       executor: Executor | None = None) -> PairTable:
    """A :class:`PairTable` (split ``test``) for a user scene folder with ground-truth poses.

    Frame ids of the table are the frames' positions in ``scene.json`` (ids may be strings there).
    Ground-truth depth is optional; without it the ``gt_*`` columns are NaN. One job per tuple runs
    on ``executor`` (default: this process); the images travel with the job (no shared disk), a
    ``backbone`` on a CUDA device asks for a GPU per job, ``None`` is the classical backbone.
    """
    if not folder.has_ground_truth:
        raise ValueError(f"{folder.root}: evaluation needs ground-truth cam_from_world for every frame")
    family = family or str(folder.meta.get("family", "user"))
    scene = folder.root.name
    jobs = []
    for t_idx, ids in enumerate(folder.tuples(tuple_size)):
        pos = np.array([folder.index(i) for i in ids], dtype=np.int64)
        images = np.stack([folder.image(i) for i in ids])
        has_depth = all(folder.frame(i).depth is not None for i in ids)
        depth = np.stack([folder.depth(i) for i in ids]) if has_depth else None
        valid = (np.isfinite(depth) & (depth > 0)) if depth is not None else None
        jobs.append((images, folder.intrinsics(ids), folder.poses(ids), depth, valid, pos, backbone,
                     orbit_permutations, seed + t_idx))
    ex = executor if executor is not None else LocalExecutor(1)
    try:
        results = ex.map(_tuple_job, jobs, backbone_resources(backbone))
    finally:
        if executor is None:
            ex.close()
    parts = []
    for t_idx, rows in enumerate(results):
        n = len(rows["err_ff"])
        rows |= {"scene": np.array([scene] * n), "family": np.array([family] * n),
                 "split": np.array(["test"] * n), "tuple_index": np.full(n, t_idx, np.int64)}
        parts.append(rows)
    columns = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return PairTable(columns, {"name": scene, "backbone": "classical-sift", "families": [family]})


def _tuple_job(args: tuple) -> dict[str, np.ndarray]:
    """One executor job of :func:`scene_folder_table`: :func:`rows_for_tuple` of one tuple."""
    from .backbones.classical import ClassicalBackbone

    images, K, gt_T, depth, valid, frame_ids, backbone, orbit_permutations, seed = args
    return rows_for_tuple(images, K, gt_T, depth, valid, frame_ids, backbone or ClassicalBackbone(),
                          orbit_permutations, seed)


def _scene_job(args: tuple[ScenePlan, BuildConfig]) -> tuple[str, dict[str, np.ndarray], float]:
    """One executor job: a scene's rows (the driver writes the shard, so no shared disk is needed)."""
    plan, config = args
    t0 = time.perf_counter()
    rows = scene_rows(plan, config)
    return plan.scene, rows, time.perf_counter() - t0


def build_table(out: str | Path, config: BuildConfig, *, workers: int = 1, progress: bool = True,
                executor: Executor | None = None) -> PairTable:
    """Build (or resume building) the table at ``out``; returns the loaded table.

    One job per missing scene runs on ``executor`` (default: :class:`~geocond_core.executors.LocalExecutor`
    of ``workers`` processes; a :class:`~geocond_core.executors.RayExecutor` gives one Ray task per
    scene). Each finished scene's shard is written here as soon as it arrives, so an interrupted build
    resumes with the scenes still missing, and the table is the same whichever executor built it.
    A ``meta.json`` of a different configuration at ``out`` is an error (no silent mixing).
    """
    out = Path(out)
    meta = {"format": "geocond-pair-table", "format_version": 1, "backbone": "classical-sift",
            "name": config.name or out.name, "config": asdict(config), "families": list(config.families)}
    meta_path = out / "meta.json"
    if meta_path.is_file():
        old = json.loads(meta_path.read_text())
        if old.get("config") != json.loads(json.dumps(asdict(config))):
            raise ValueError(f"{out}: holds a table built with another configuration; use a new folder")
    else:
        out.mkdir(parents=True, exist_ok=True)
        meta_path.write_text(json.dumps(meta, indent=2) + "\n")
    todo = [p for p in plan_scenes(config) if not shard_path(out, p.scene).is_file()]
    bar = None
    if progress:
        from tqdm import tqdm

        total = config.scenes * len(config.families)
        bar = tqdm(total=total, initial=total - len(todo), desc=f"dataset {out.name}", unit="scene", file=sys.stderr)
    jobs = [(p, config) for p in todo]
    ex = executor if executor is not None else LocalExecutor(workers)
    try:
        for _, (scene, rows, dt) in ex.map_unordered(_scene_job, jobs, backbone_resources(None)):
            write_shard(out, scene, rows)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(scene=scene, rows=len(rows["scene"]), s=f"{dt:.1f}")
    finally:
        if executor is None:
            ex.close()
        if bar is not None:
            bar.close()
    return load_table(out)
