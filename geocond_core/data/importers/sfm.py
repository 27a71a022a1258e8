"""Reference poses for a folder of photos by structure from motion (pycolmap) -> scene folder.

``import_sfm(IMAGES_DIR, OUT)``: SIFT extraction (one shared camera by default, model
``SIMPLE_RADIAL``), exhaustive matching over all image pairs and pycolmap's incremental mapping
(working files in ``OUT/sfm``). The largest model is kept. A scene where fewer than
``min_registered`` (80 %) of the images register, or whose mean reprojection error exceeds
``max_reproj_px`` (1.5 px), is refused (:class:`SfmRefused`); the figures go into
``scene.json``'s ``meta.sfm`` either way they pass. The model is then written like a COLMAP
import (:func:`geocond_core.data.importers.colmap.import_colmap`: distorted cameras undistorted to
pinhole, the 0.5 px pixel-centre shift). Poses are in the model's gauge and scale (relative
rotations and translation directions are what the table compares). Images that did not
register are not in the scene folder.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

from geocond_core.data.scene_folder import SceneFolder
from geocond_core.data.importers._write import ImportFormatError, check_max_size
from geocond_core.data.importers.colmap import import_colmap

__all__ = ["import_sfm", "SfmRefused", "MIN_REGISTERED", "MAX_REPROJ_PX", "IMAGE_SUFFIXES"]

MIN_REGISTERED = 0.8
MAX_REPROJ_PX = 1.5
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")


class SfmRefused(ImportFormatError):
    """Structure from motion ran but the model is not trustworthy enough for reference poses."""


def import_sfm(images_dir: str | os.PathLike[str], out: str | os.PathLike[str], *,
               camera_model: str = "SIMPLE_RADIAL", single_camera: bool = True,
               min_registered: float = MIN_REGISTERED, max_reproj_px: float = MAX_REPROJ_PX,
               max_num_features: int = 8192, num_threads: int = -1, seed: int = 0,
               max_size: int | None = None, overwrite: bool = False) -> SceneFolder:
    """Run SfM over every image of ``images_dir`` and write the scene folder ``out``."""
    import pycolmap

    images_dir, out = Path(images_dir), Path(out)
    check_max_size(max_size)  # before the reconstruction, not after it
    if not images_dir.is_dir():
        raise ImportFormatError(f"{images_dir}: not a folder of images")
    names = sorted(p.name for p in images_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if len(names) < 2:
        raise ImportFormatError(f"{images_dir}: needs at least 2 images, found {len(names)}")
    if (out / "scene.json").exists() and not overwrite:
        raise FileExistsError(f"{out / 'scene.json'}: exists (use --overwrite)")
    work = out / "sfm"
    if work.exists():
        shutil.rmtree(work)
    (work / "sparse").mkdir(parents=True)
    db = work / "database.db"
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = num_threads
    extraction.sift.max_num_features = int(max_num_features)
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = num_threads
    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.num_threads = num_threads
    mapping.random_seed = int(seed)
    mapping.min_model_size = 2
    try:
        pycolmap.extract_features(str(db), str(images_dir), image_names=names,
                                  camera_mode=pycolmap.CameraMode.SINGLE if single_camera else pycolmap.CameraMode.AUTO,
                                  reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu)
        pycolmap.match_exhaustive(str(db), matching_options=matching, device=pycolmap.Device.cpu)
        models = pycolmap.incremental_mapping(str(db), str(images_dir), str(work / "sparse"), options=mapping)
    except Exception as e:
        raise ImportFormatError(f"{images_dir}: structure from motion failed: {' '.join(str(e).split())}") from None
    if not models:
        raise SfmRefused(f"{images_dir}: structure from motion registered no model (0 of {len(names)} images)")
    key, rec = max(models.items(), key=lambda kv: kv[1].num_reg_images())
    n_reg = int(rec.num_reg_images())
    stats: dict[str, Any] = {"images": len(names), "registered": n_reg, "registered_fraction": n_reg / len(names),
                             "mean_reprojection_px": float(rec.compute_mean_reprojection_error()),
                             "points3D": int(rec.num_points3D()), "models": len(models),
                             "camera_model": camera_model, "min_registered": min_registered,
                             "max_reproj_px": max_reproj_px}
    if stats["registered_fraction"] < min_registered or stats["mean_reprojection_px"] > max_reproj_px:
        raise SfmRefused(f"{images_dir}: structure from motion refused: {n_reg} of {len(names)} images registered "
                         f"({100 * stats['registered_fraction']:.0f} %, need >= {100 * min_registered:.0f} %), mean "
                         f"reprojection error {stats['mean_reprojection_px']:.2f} px (need <= {max_reproj_px:g})")
    meta = {"source": "sfm", "images_dir": str(images_dir.resolve()), "sfm": stats}
    return import_colmap(work / "sparse" / str(key), images_dir, out, _rec=rec, max_size=max_size,
                         overwrite=True, meta=meta)
