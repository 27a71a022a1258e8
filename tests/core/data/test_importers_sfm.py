"""geocond_core.data.importers.sfm: pycolmap incremental mapping on a tiny rendered scene."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from geocond_core.learn.features import all_pairs
from geocond_core.geometry import pose_error_deg, relative_poses
from geocond_core.data.importers import SfmRefused, import_sfm
from geocond_core.data.scene_folder import write_scene_folder
from geocond_core.data.synth import render_scene


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    seq = render_scene("object", 6, "orbit", 3, 320, 240)
    return write_scene_folder(tmp_path_factory.mktemp("src"), seq.images, seq.K, seq.cam_from_world)


def test_sfm_recovers_the_rendered_poses(scene, tmp_path):
    out = import_sfm(scene.root / "images", tmp_path / "out", max_num_features=2048)
    st = out.meta["sfm"]
    assert st["registered"] == len(scene) and st["registered_fraction"] == 1.0
    assert 0 < st["mean_reprojection_px"] <= 1.5
    doc = json.loads((out.root / "scene.json").read_text())
    assert json.loads(json.dumps(doc["meta"]["sfm"])) == st
    names = [fd["name"] for fd in doc["frames"]]
    pos = [scene.ids[[f.image.name for f in scene.frames].index(n)] for n in names]
    P = all_pairs(len(pos))
    err = pose_error_deg(relative_poses(out.poses(), P), relative_poses(scene.poses(pos), P))
    assert np.median(err) < 1.0 and err.max() < 3.0
    assert np.abs(out.intrinsics()[:, 0, 0] / scene.intrinsics()[:, 0, 0] - 1).max() < 0.05


def test_sfm_refuses_when_too_few_images_register(scene, tmp_path):
    imgs = tmp_path / "imgs"
    shutil.copytree(scene.root / "images", imgs)
    rng = np.random.default_rng(0)
    import cv2

    for k in range(2):  # two images of noise: 6 of 8 (75 %) can register at most
        cv2.imwrite(str(imgs / f"noise{k}.png"), rng.integers(0, 256, (240, 320, 3), dtype=np.uint8))
    with pytest.raises(SfmRefused, match=r"of 8 images registered \(\d+ %, need >= 80 %\)"):
        import_sfm(imgs, tmp_path / "out", max_num_features=2048)
    assert not (tmp_path / "out" / "scene.json").exists()


def test_sfm_refuses_a_max_size_no_image_fits_before_it_reconstructs(scene, tmp_path):
    from geocond_core.errors import InputError

    with pytest.raises(InputError, match="max_size: expected an integer of at least 4"):
        import_sfm(scene.root / "images", tmp_path / "out", max_size=2)
    assert not (tmp_path / "out").exists()  # no reconstruction was started
