"""The training/evaluation table: one row per image pair of a backbone pass.

A table is a folder::

    TABLE/
      meta.json              # what built it: families, tuple size, backbone, seed, split fractions
      shards/<scene>.npz     # the rows of one scene, written atomically (temp file + rename)

Shards make building resumable (a scene whose shard exists is skipped) without duplicate rows, and
splits scene-disjoint by construction (the split is a per-scene column). :func:`load_table`
concatenates the shards in sorted scene order, so loading is deterministic.

Columns (``P`` rows; angles in degrees):

=====================  ========  ===========================================================
name                   shape     meaning
=====================  ========  ===========================================================
scene                  (P,)      scene id (str), e.g. ``indoor-0007``
family                 (P,)      scene family (str)
split                  (P,)      ``train`` / ``val`` / ``test`` (str), per scene
tuple_index            (P,)      index of the tuple within the scene
frame_i, frame_j       (P,)      frame ids of the pair (int64)
phi                    (P, 7)    conditioning features, :data:`features.FEATURE_NAMES`
psi                    (P, 7)    pose encoding of the feed-forward ``T_ij``
psi_ba                 (P, 7)    pose encoding of the bundle-adjusted ``T_ij``
native                 (P,)      native-confidence baseline score (higher = less confident)
inlier_ratio           (P,)      RANSAC inlier ratio of the pair (NaN when unknown)
err_ff                 (P,)      feed-forward pose error ``max(d_R, d_t)`` vs ground truth
err_ba                 (P,)      pose error after bundle adjustment
rot_err_ff, trans_err_ff (P,)    the two components of ``err_ff``
orbit                  (P,)      orbit variance over K frame permutations (the teacher)
cycle                  (P,)      cycle residual of the pair's independent edge (NaN: no triangle)
gt_overlap             (P,)      ground-truth co-visibility (from GT depth and poses)
gt_parallax            (P,)      ground-truth parallax
gt_rotation            (P,)      ground-truth relative rotation
lost                   (P,)      either frame lost by the backbone (bool)
=====================  ========  ===========================================================

Optional columns (:data:`OPTIONAL_COLUMNS`; tables built before they existed load without them, and
a column is loaded only when every shard holds it):

=====================  ========  ===========================================================
psi_gt                 (P, 7)    pose encoding of the ground-truth ``T_ij`` (the covariance
                                 model's target, :mod:`geocond_core.control.covariance`)
ba_var                 (P, 5)    bundle adjustment's own variances of ``psi_ba`` for unit pixel
                                 noise (``rx, ry, rz, b1, b2``, rad^2,
                                 :func:`geocond_core.control.ba_covariance.ba_variances`; NaN
                                 where BA placed no pose)
ba_hs_var              (P, 5)    half-sample variances of ``psi_ba`` (the same five, from BA
                                 re-run on halves of the tuple's tracks,
                                 :func:`geocond_core.control.half_samples.half_sample_variances`)
refined                (P,)      bundle adjustment succeeded and placed both frames (bool;
                                 elsewhere ``psi_ba`` is the feed-forward ``psi``)
=====================  ========  ===========================================================
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from geocond_core.errors import InputError

__all__ = ["COLUMNS", "OPTIONAL_COLUMNS", "PairTable", "TableError", "load_table", "write_shard", "shard_path", "SPLITS"]

SPLITS = ("train", "val", "test")

#: column name -> (trailing shape, numpy dtype kind used on disk)
COLUMNS: Mapping[str, tuple[tuple[int, ...], str]] = {
    "scene": ((), "U"),
    "family": ((), "U"),
    "split": ((), "U"),
    "tuple_index": ((), "i8"),
    "frame_i": ((), "i8"),
    "frame_j": ((), "i8"),
    "phi": ((7,), "f8"),
    "psi": ((7,), "f8"),
    "psi_ba": ((7,), "f8"),
    "native": ((), "f8"),
    "inlier_ratio": ((), "f8"),
    "err_ff": ((), "f8"),
    "err_ba": ((), "f8"),
    "rot_err_ff": ((), "f8"),
    "trans_err_ff": ((), "f8"),
    "orbit": ((), "f8"),
    "cycle": ((), "f8"),
    "gt_overlap": ((), "f8"),
    "gt_parallax": ((), "f8"),
    "gt_rotation": ((), "f8"),
    "lost": ((), "?"),
}

#: optional columns, same layout as :data:`COLUMNS`: validated when present, never required
OPTIONAL_COLUMNS: Mapping[str, tuple[tuple[int, ...], str]] = {
    "psi_gt": ((7,), "f8"),
    "ba_var": ((5,), "f8"),
    "ba_hs_var": ((5,), "f8"),
    "refined": ((), "?"),
}


class TableError(InputError):
    """A table folder or shard that is missing, corrupt or has the wrong columns."""


@dataclass(frozen=True)
class PairTable:
    """Columns of :data:`COLUMNS` as numpy arrays of equal length, plus the table's ``meta``."""

    columns: Mapping[str, np.ndarray]
    meta: Mapping[str, Any]

    def __post_init__(self) -> None:
        missing = [c for c in COLUMNS if c not in self.columns]
        if missing:
            raise TableError(f"table is missing columns {missing}")
        n = {k: len(v) for k, v in self.columns.items()}
        if len(set(n.values())) > 1:
            raise TableError(f"columns have different lengths: {n}")
        for name, (shape, _) in (COLUMNS | OPTIONAL_COLUMNS).items():
            if name in self.columns and self.columns[name].shape[1:] != shape:
                raise TableError(f"column {name}: expected trailing shape {shape}, got {self.columns[name].shape[1:]}")

    def __len__(self) -> int:
        return len(self.columns["scene"])

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    def select(self, mask: np.ndarray) -> "PairTable":
        """Rows where boolean ``mask`` ``(P,)`` is true."""
        return PairTable({k: v[mask] for k, v in self.columns.items()}, self.meta)

    def split(self, name: str) -> "PairTable":
        """Rows of one split (``train``/``val``/``test``)."""
        if name not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {name!r}")
        return self.select(self.columns["split"] == name)

    def family(self, name: str) -> "PairTable":
        return self.select(self.columns["family"] == name)

    @property
    def scenes(self) -> list[str]:
        return sorted(set(self.columns["scene"].tolist()))


def shard_path(table_dir: str | Path, scene: str) -> Path:
    return Path(table_dir) / "shards" / f"{scene}.npz"


def write_shard(table_dir: str | Path, scene: str, rows: Mapping[str, np.ndarray]) -> Path:
    """Write one scene's rows atomically; every column of :data:`COLUMNS` must be present.

    Columns of :data:`OPTIONAL_COLUMNS` in ``rows`` are written too; other extra keys are not.
    """
    PairTable({k: np.asarray(v) for k, v in rows.items()}, {})  # validates columns and lengths
    path = shard_path(table_dir, scene)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **{k: np.asarray(rows[k]) for k in (*COLUMNS, *OPTIONAL_COLUMNS) if k in rows})
    tmp.replace(path)
    return path


def load_table(table_dir: str | Path) -> PairTable:
    """Concatenate every shard of ``table_dir`` (sorted by scene) into one :class:`PairTable`."""
    table_dir = Path(table_dir)
    meta_path = table_dir / "meta.json"
    if not meta_path.is_file():
        raise TableError(f"{table_dir}: not a GeoCond table (no meta.json)")
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as exc:
        raise TableError(f"{meta_path}: corrupt JSON ({exc})") from exc
    shards = sorted((table_dir / "shards").glob("*.npz"))
    if not shards:
        raise TableError(f"{table_dir}: table has no rows (no shards/*.npz)")
    parts: dict[str, list[np.ndarray]] = {k: [] for k in (*COLUMNS, *OPTIONAL_COLUMNS)}
    for shard in shards:
        try:
            with np.load(shard, allow_pickle=False) as z:
                for k in COLUMNS:
                    parts[k].append(z[k])
                for k in OPTIONAL_COLUMNS:
                    if k in z.files:
                        parts[k].append(z[k])
        except Exception as exc:  # noqa: BLE001 - zipfile/np raise many types on corrupt files
            raise TableError(f"{shard}: corrupt or incomplete shard ({type(exc).__name__}: {exc})") from exc
    # an optional column is kept only when every shard has it (no partially filled columns)
    return PairTable({k: np.concatenate(v) for k, v in parts.items() if k in COLUMNS or len(v) == len(shards)}, meta)
