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
from typing import Any, Sequence

import numpy as np

from geocond_core.executors import Executor, LocalExecutor, backbone_resources
from geocond_core.learn.features import all_pairs, conditioning_features, pose_encoding
from geocond_core.geometry import pose_error_deg, relative_poses
from geocond_core.pairtable import PairTable, load_table, shard_path, write_shard
from geocond_core.prediction import Prediction

__all__ = ["FolderBuildConfig", "FolderPlan", "build_table_from_folders", "folder_tuples", "plan_folders",
           "BuildConfig", "ScenePlan", "build_table", "plan_scenes", "rows_for_tuple", "scene_rows",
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
    backbone: str = "classical"       # geocond_core.backbones.make_backbone name
    weights: str | None = None        # its checkpoint (backbones that need one)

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
                   seed: int, *, cycle: bool = True) -> dict[str, np.ndarray]:
    """Table columns (without scene/family/split/tuple_index) for every pair of one tuple.

    ``images (S,H,W,3)`` uint8, ``K (S,3,3)``, ground-truth ``gt_T (S,4,4)`` camera-from-world,
    ground-truth ``depth``/``valid (S,H,W)`` or ``None`` (then the ``gt_*`` columns are NaN).
    ``backbone``: any callable ``(images, K, frame_ids) -> Prediction``; a
    :class:`~geocond_core.backbones.classical.ClassicalBackbone` is bundle-adjusted from its own
    tracks and gives the cycle residuals for free (its independent two-view estimates); any other
    backbone is refined by :func:`geocond_core.control.refine.refine_from_images` (classical tracks + BA,
    as the ROS predictor does) and its cycle residuals cost one 2-frame pass per pair
    (``cycle=False``: NaN). ``orbit_permutations`` K >= 2 runs the orbit teacher (K passes, the
    first in the original order doubling as the feed-forward pass); 0 or 1: one pass, the
    ``orbit`` column NaN.
    """
    from geocond_core.learn import teachers
    from geocond_core.backbones.base import FeatureCachingBackbone
    from geocond_core.control.ba_covariance import pair_ba_variances
    from geocond_core.control.half_samples import HALF_SAMPLES, half_sample_variances
    from geocond_core.control.refine import bundle_adjust, refine_from_images

    classical = isinstance(backbone, FeatureCachingBackbone)
    orbit = None
    if int(orbit_permutations) >= 2:
        # Run 0 of the orbit ensemble is the original order: it doubles as the feed-forward pass.
        orbit = teachers.orbit_variance(backbone, list(images), K, frame_ids, num_permutations=orbit_permutations,
                                        seed=seed, include_identity=True)
        result = orbit.results[0] if classical else None
        pred = result.prediction if classical else orbit.predictions[0]
    elif classical:
        result = backbone.run(list(images), K, frame_ids)
        pred = result.prediction
    else:
        result, pred = None, backbone(list(images), K, frame_ids)
    pairs, phi = conditioning_features(pred)
    T_ff = relative_poses(pred.extrinsics, pairs)
    T_gt = relative_poses(gt_T, pairs)
    err_ff, rot_ff, trans_ff = pose_error_deg(T_ff, T_gt, return_components=True)
    ba_args = {"covariance": True, "half_samples": HALF_SAMPLES, "half_sample_seed": seed}
    ba = bundle_adjust(result, **ba_args) if classical else refine_from_images(list(images), K, frame_ids, **ba_args)
    placed = ~ba.prediction.lost if ba.success and ba.prediction is not None else np.zeros(len(frame_ids), bool)
    refined = placed[pairs[:, 0]] & placed[pairs[:, 1]]
    T_ba = np.where(refined[:, None, None], relative_poses(ba.extrinsics, pairs), T_ff)
    err_ba = pose_error_deg(T_ba, T_gt)
    ba_var = pair_ba_variances(ba.relative_covariance, pairs, T_ba)  # NaN rows when BA failed
    ba_hs_var = half_sample_variances(ba, pairs)
    if classical or cycle:
        edges = (teachers.pairwise_edges_from_result(result, pairs) if classical
                 else teachers.pairwise_edges(backbone, list(images), K, pairs))
        cycle_res = teachers.cycle_residuals(pairs, edges.rotations, len(frame_ids), valid=edges.valid)
    else:
        cycle_res = np.full(len(pairs), np.nan)
    orbit_u = orbit.u[pairs[:, 0], pairs[:, 1]] if orbit is not None else np.full(len(pairs), np.nan)
    if depth is not None and valid is not None:
        gt_phi = gt_conditioning(depth, valid, K, gt_T, frame_ids, pairs)
    else:
        gt_phi = np.full((len(pairs), 7), np.nan)
    ratio = pred.pair_stats.get("inlier_ratio")
    inlier = ratio[pairs[:, 0], pairs[:, 1]] if ratio is not None else np.full(len(pairs), np.nan)
    return {
        "frame_i": frame_ids[pairs[:, 0]].astype(np.int64), "frame_j": frame_ids[pairs[:, 1]].astype(np.int64),
        "phi": phi, "psi": pose_encoding(T_ff), "psi_ba": pose_encoding(T_ba), "psi_gt": pose_encoding(T_gt),
        "ba_var": ba_var, "ba_hs_var": ba_hs_var, "refined": refined,
        "native": phi[:, 6].copy(),
        "inlier_ratio": inlier.astype(np.float64), "err_ff": err_ff, "err_ba": err_ba,
        "rot_err_ff": rot_ff, "trans_err_ff": trans_ff, "orbit": orbit_u,
        "cycle": np.asarray(cycle_res, np.float64), "gt_overlap": gt_phi[:, 1], "gt_parallax": gt_phi[:, 0],
        "gt_rotation": gt_phi[:, 3], "lost": pred.lost[pairs[:, 0]] | pred.lost[pairs[:, 1]],
    }


def scene_rows(plan: ScenePlan, config: BuildConfig, backbone: Any | None = None) -> dict[str, np.ndarray]:
    """Render one scene and return its rows (all tuples)."""
    from geocond_core.backbones import make_backbone
    from geocond_core.data.synth import render_scene

    backbone = backbone or make_backbone(config.backbone, config.weights)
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
                       executor: Executor | None = None, *, cycle: bool = True,
                       progress: bool = False) -> PairTable:
    """A :class:`PairTable` (split ``test``) for a user scene folder with ground-truth poses.

    Frame ids of the table are the frames' positions in ``scene.json`` (ids may be strings there).
    Ground-truth depth is optional; without it the ``gt_*`` columns are NaN. One job per tuple runs
    on ``executor`` (default: this process); the images travel with the job (no shared disk), a
    ``backbone`` on a CUDA device asks for a GPU per job, ``None`` is the classical backbone.
    ``orbit_permutations`` 0 skips the orbit teacher (one pass per tuple), ``cycle`` False the cycle
    teacher of a non-classical backbone (see :func:`rows_for_tuple`). ``progress``: a tqdm bar on
    stderr, one step per tuple.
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
                     orbit_permutations, seed + t_idx, cycle))
    ex = executor if executor is not None else LocalExecutor(1)
    results: list[Any] = [None] * len(jobs)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), desc=f"eval {scene}", unit="tuple", file=sys.stderr)
    try:
        for i, rows in ex.map_unordered(_tuple_job, jobs, backbone_resources(backbone)):
            results[i] = rows
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
        if executor is None:
            ex.close()
    parts = []
    for t_idx, rows in enumerate(results):
        n = len(rows["err_ff"])
        rows |= {"scene": np.array([scene] * n), "family": np.array([family] * n),
                 "split": np.array(["test"] * n), "tuple_index": np.full(n, t_idx, np.int64)}
        parts.append(rows)
    columns = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    label = getattr(backbone, "name", None) if backbone is not None else "classical-sift"
    return PairTable(columns, {"name": scene, "backbone": str(label or type(backbone).__name__), "families": [family]})


def _tuple_job(args: tuple) -> dict[str, np.ndarray]:
    """One executor job of :func:`scene_folder_table`: :func:`rows_for_tuple` of one tuple."""
    from geocond_core.backbones.classical import ClassicalBackbone

    images, K, gt_T, depth, valid, frame_ids, backbone, orbit_permutations, seed, *rest = args
    return rows_for_tuple(images, K, gt_T, depth, valid, frame_ids, backbone or ClassicalBackbone(),
                          orbit_permutations, seed, cycle=bool(rest[0]) if rest else True)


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
    meta = {"format": "geocond-pair-table", "format_version": 1, "backbone": _backbone_label(config.backbone),
            "name": config.name or out.name, "config": asdict(config), "families": list(config.families)}
    meta_path = out / "meta.json"
    if meta_path.is_file():
        old = json.loads(meta_path.read_text())
        if not _same_config(old.get("config"), asdict(config), BuildConfig()):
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


# --------------------------------------------------------------------------- tables from scene folders
def _backbone_label(name: str) -> str:
    """The ``backbone`` of a table's meta (``classical`` keeps its historical ``classical-sift``)."""
    return "classical-sift" if name == "classical" else str(name)


def _same_config(old: Any, new: dict[str, Any], defaults: Any) -> bool:
    """Whether a stored config equals ``new``; keys added to the config class later count as
    equal when ``new`` holds their default (tables built before them stay resumable)."""
    if not isinstance(old, dict):
        return False
    new = json.loads(json.dumps(new))
    dflt = json.loads(json.dumps(asdict(defaults)))
    old = dict(old)
    for k, v in new.items():
        if k not in old and v == dflt.get(k):
            old[k] = v
    return old == new


@dataclass(frozen=True)
class FolderBuildConfig:
    """A table built from scene folders (``geocond dataset build --from``); stored in ``meta.json``.

    ``folders``: entries ``PATH`` or ``SPLIT=PATH`` (``SPLIT`` in train/val/test); a PATH is a scene
    folder or a folder of scene folders (each subfolder with a ``scene.json``). Scenes of an entry
    without a split are grouped by place (``meta.place`` of ``scene.json``, else the scene name),
    and the places are shuffled with ``seed`` and cut by ``split_fractions``: splits are disjoint by
    scene and by place. Tuples per scene: the ``scene.json`` tuples when it has them, else
    ``tuples_per_scene`` evenly spaced windows of ``tuple_size`` consecutive frames plus
    ``wide_tuples`` random frame subsets drawn across the whole scene (wide baselines, low
    overlap, large rotations). ``orbit_permutations`` 0 skips the orbit teacher (one backbone pass
    per tuple); ``cycle`` False skips the cycle teacher of non-classical backbones (one pass per pair).
    """

    folders: tuple[str, ...] = ()
    tuple_size: int = 5
    tuples_per_scene: int = 4
    wide_tuples: int = 0
    orbit_permutations: int = 6
    cycle: bool = True
    backbone: str = "classical"
    weights: str | None = None
    seed: int = 0
    split_fractions: tuple[float, float, float] = (0.7, 0.15, 0.15)
    name: str = ""

    def __post_init__(self) -> None:
        if not self.folders:
            raise ValueError("folders: give at least one scene folder (--from)")
        if self.tuple_size < 2:
            raise ValueError(f"tuple_size: expected >= 2, got {self.tuple_size}")
        if self.tuples_per_scene < 0 or self.wide_tuples < 0 or self.tuples_per_scene + self.wide_tuples < 1:
            raise ValueError("tuples_per_scene and wide_tuples must be >= 0 with at least one tuple per scene")
        if self.orbit_permutations == 1 or self.orbit_permutations < 0:
            raise ValueError(f"orbit_permutations: expected 0 (no orbit teacher) or >= 2, got {self.orbit_permutations}")
        if abs(sum(self.split_fractions) - 1.0) > 1e-9 or min(self.split_fractions) < 0:
            raise ValueError(f"split_fractions must be non-negative and sum to 1, got {self.split_fractions}")


@dataclass(frozen=True)
class FolderPlan:
    """One scene folder of a :class:`FolderBuildConfig` table."""

    scene: str
    path: str
    split: str
    place: str
    family: str


def _parse_entry(entry: str) -> tuple[str | None, Path]:
    head, sep, tail = entry.partition("=")
    if sep and head in ("train", "val", "test"):
        return head, Path(tail)
    return None, Path(entry)


def _scene_dirs(path: Path) -> list[Path]:
    if (path / "scene.json").is_file():
        return [path]
    found = sorted(p for p in path.iterdir() if (p / "scene.json").is_file()) if path.is_dir() else []
    if not found:
        raise ValueError(f"{path}: neither a scene folder (scene.json) nor a folder of scene folders")
    return found


def plan_folders(config: FolderBuildConfig) -> list[FolderPlan]:
    """Every scene of a folder table with its split (disjoint by scene and by place)."""
    from geocond_core.data.scene_folder import load_scene_folder

    entries = []  # (scene, path, explicit split, place, family)
    for entry in config.folders:
        split, path = _parse_entry(entry)
        for d in _scene_dirs(path):
            meta = load_scene_folder(d, check_files=False).meta
            entries.append((d.name, d, split, str(meta.get("place", d.name)), str(meta.get("family", "user"))))
    names = [e[0] for e in entries]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"scene names must be unique in a table (they name the shards): {dup} appear twice")
    place_split: dict[str, str] = {}
    for scene, _, split, place, _ in entries:
        if split is None:
            continue
        if place_split.setdefault(place, split) != split:
            raise ValueError(f"place {place!r} is in both {place_split[place]} and {split} (scene {scene}): "
                             "splits must be disjoint by place")
    free = sorted({e[3] for e in entries if e[3] not in place_split})
    if free:
        n = len(free)
        order = np.random.default_rng([config.seed, 11]).permutation(n)
        n_train = int(round(config.split_fractions[0] * n))
        n_val = int(round(config.split_fractions[1] * n))
        if n >= 3:
            n_train = min(max(n_train, 1), n - 2)
            n_val = min(max(n_val, 1), n - n_train - 1)
        for rank, idx in enumerate(order):
            place_split[free[int(idx)]] = "train" if rank < n_train else ("val" if rank < n_train + n_val else "test")
    return [FolderPlan(scene, str(path), place_split[place], place, family)
            for scene, path, _, place, family in entries]


def folder_tuples(folder: Any, tuple_size: int, windows: int, wide: int, seed: int) -> list[tuple[Any, ...]]:
    """Tuples (frame ids) of one scene folder: its explicit tuples, else ``windows`` evenly spaced
    windows of consecutive frames plus ``wide`` distinct random subsets across the scene (sorted in
    file order; seeded by ``seed`` and the folder name, so a scene's tuples do not depend on the
    other scenes)."""
    if folder.explicit_tuples is not None:
        return list(folder.explicit_tuples)
    ids, n = folder.ids, len(folder)
    if n < tuple_size:
        raise ValueError(f"{folder.root}: {n} frames, fewer than the tuple size {tuple_size}")
    chosen = [tuple(w) for w in tuple_windows(n, tuple_size, windows)] if windows else []
    seen = set(chosen)
    target = min(len(chosen) + int(wide), _n_subsets(n, tuple_size))
    rng = np.random.default_rng([seed, *folder.root.name.encode()])
    tries = 0
    while len(chosen) < target and tries < 200 * max(int(wide), 1):
        tries += 1
        t = tuple(sorted(int(x) for x in rng.choice(n, tuple_size, replace=False)))
        if t not in seen:
            seen.add(t)
            chosen.append(t)
    return [tuple(ids[i] for i in t) for t in chosen]


def _n_subsets(n: int, k: int) -> int:
    from math import comb

    return comb(n, k)


def _folder_scene_job(args: tuple) -> tuple[str, dict[str, np.ndarray], float]:
    """One executor job of :func:`build_table_from_folders`: a scene's rows from its tuples' arrays."""
    from geocond_core.backbones import make_backbone

    plan, config, tuples = args
    t0 = time.perf_counter()
    backbone = make_backbone(config.backbone, config.weights)
    parts = []
    for t_idx, (images, K, T, depth, valid, pos) in enumerate(tuples):
        rows = rows_for_tuple(images, K, T, depth, valid, pos, backbone, config.orbit_permutations,
                              config.seed + t_idx, cycle=config.cycle)
        n = len(rows["err_ff"])
        rows |= {"scene": np.array([plan.scene] * n), "family": np.array([plan.family] * n),
                 "split": np.array([plan.split] * n), "tuple_index": np.full(n, t_idx, np.int64)}
        parts.append(rows)
    return plan.scene, {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}, time.perf_counter() - t0


def _tuple_arrays(folder: Any, ids: Sequence[Any]) -> tuple:
    pos = np.array([folder.index(i) for i in ids], dtype=np.int64)
    images = np.stack([folder.image(i) for i in ids])
    has_depth = all(folder.frame(i).depth is not None for i in ids)
    depth = np.stack([folder.depth(i) for i in ids]) if has_depth else None
    valid = (np.isfinite(depth) & (depth > 0)) if depth is not None else None
    return images, folder.intrinsics(ids), folder.poses(ids), depth, valid, pos


def build_table_from_folders(out: str | Path, config: FolderBuildConfig, *, workers: int = 1,
                             progress: bool = True, executor: Executor | None = None) -> PairTable:
    """Build (or resume) a pair table from scene folders (see :class:`FolderBuildConfig`).

    Teacher targets come from what the folders hold: ``err_*`` from ``cam_from_world`` (required
    for every frame), ``gt_overlap`` / ``gt_parallax`` / ``gt_rotation`` only for tuples whose
    frames all have depth files (NaN otherwise), the orbit teacher unless
    ``orbit_permutations == 0``, the cycle teacher (label-free). The driver reads the images and
    sends them with each scene's job (no shared disk needed); it writes one shard per scene.
    """
    from geocond_core.data.scene_folder import load_scene_folder

    out = Path(out)
    meta = {"format": "geocond-pair-table", "format_version": 1, "backbone": _backbone_label(config.backbone),
            "name": config.name or out.name, "config": asdict(config), "source": "scene-folders"}
    plans = plan_folders(config)
    meta["families"] = sorted({p.family for p in plans})
    meta["scenes"] = {p.scene: {"path": p.path, "split": p.split, "place": p.place} for p in plans}
    meta_path = out / "meta.json"
    if meta_path.is_file():
        old = json.loads(meta_path.read_text())
        if not _same_config(old.get("config"), asdict(config), FolderBuildConfig(folders=config.folders)):
            raise ValueError(f"{out}: holds a table built with another configuration; use a new folder")
    else:
        out.mkdir(parents=True, exist_ok=True)
        meta_path.write_text(json.dumps(meta, indent=2) + "\n")
    todo = [p for p in plans if not shard_path(out, p.scene).is_file()]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(plans), initial=len(plans) - len(todo), desc=f"dataset {out.name}", unit="scene",
                   file=sys.stderr)
    ex = executor if executor is not None else LocalExecutor(workers)
    def job(p: FolderPlan) -> tuple:
        folder = load_scene_folder(p.path)
        if not folder.has_ground_truth:
            raise ValueError(f"{p.path}: every frame needs a cam_from_world (ground truth) for a table")
        ids = folder_tuples(folder, config.tuple_size, config.tuples_per_scene, config.wide_tuples, config.seed)
        return p, config, [_tuple_arrays(folder, t) for t in ids]

    try:
        chunk = max(int(workers), 4)  # scenes whose images are in memory at once
        for c in range(0, len(todo), chunk):
            jobs = [job(p) for p in todo[c:c + chunk]]
            for _, (scene, rows, dt) in ex.map_unordered(_folder_scene_job, jobs, backbone_resources(None)):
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
