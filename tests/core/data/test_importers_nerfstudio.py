"""geocond_core.data.importers.nerfstudio: transforms.json (nerfstudio and instant-ngp) round trips."""

from __future__ import annotations

import json

import numpy as np
import pytest

from geocond_core.cli import main
from geocond_core.data.importers import ImportFormatError, import_nerfstudio
from geocond_core.data.importers.nerfstudio import GL_TO_CV
from geocond_core.data.scene_folder import write_scene_folder
from geocond_core.data.synth import render_scene


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    seq = render_scene("indoor", 3, "forward", 2, 128, 96)
    return write_scene_folder(tmp_path_factory.mktemp("src"), seq.images, seq.K, seq.cam_from_world)


def _c2w_gl(T: np.ndarray) -> list:
    return (np.linalg.inv(T) @ GL_TO_CV).tolist()


def test_nerfstudio_round_trip(scene, tmp_path):
    K = scene.frames[0].K
    doc = {"camera_model": "OPENCV", "fl_x": K[0, 0], "fl_y": K[1, 1], "cx": K[0, 2] + 0.5, "cy": K[1, 2] + 0.5,
           "w": 128, "h": 96, "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
           "frames": [{"file_path": f"images/{fr.image.name}", "transform_matrix": _c2w_gl(fr.cam_from_world)}
                      for fr in scene.frames]}
    doc["frames"][1]["fl_x"] = K[0, 0] * 1.5  # per-frame intrinsics win over global ones
    (scene.root / "transforms.json").write_text(json.dumps(doc, indent=2))
    out = import_nerfstudio(scene.root / "transforms.json", tmp_path / "out")
    assert np.abs(out.poses() - scene.poses()).max() <= 1e-9
    expect = scene.intrinsics().copy()
    expect[1, 0, 0] *= 1.5
    assert np.abs(out.intrinsics() - expect).max() <= 1e-9
    assert out.meta["source"] == "nerfstudio"


def test_instant_ngp_camera_angle_and_extensionless_paths(scene, tmp_path):
    K = scene.frames[0].K
    assert K[0, 2] == 63.5 and K[1, 2] == 47.5  # the rendered principal point is the image centre
    doc = {"camera_angle_x": 2 * np.arctan(128 / (2 * K[0, 0])), "w": 128, "h": 96,
           "frames": [{"file_path": f"./images/{fr.image.stem}", "transform_matrix": _c2w_gl(fr.cam_from_world)}
                      for fr in scene.frames]}
    (scene.root / "transforms_ngp.json").write_text(json.dumps(doc))
    out = import_nerfstudio(scene.root / "transforms_ngp.json", tmp_path / "out")
    assert np.abs(out.poses() - scene.poses()).max() <= 1e-9
    assert np.abs(out.intrinsics() - scene.intrinsics()).max() <= 1e-9


def test_nerfstudio_malformed_names_file_and_line(scene, tmp_path, capsys):
    frames = [{"file_path": f"images/{fr.image.name}", "transform_matrix": _c2w_gl(fr.cam_from_world)}
              for fr in scene.frames]
    del frames[2]["transform_matrix"]
    text = json.dumps({"fl_x": 100.0, "frames": frames}, indent=1)
    line = next(i for i, s in enumerate(text.splitlines(), 1) if s.strip() == "{" and i > 1 and
                text.splitlines()[i].strip().startswith('"file_path": "images/000002'))
    bad = scene.root / "bad.json"
    bad.write_text(text)
    with pytest.raises(ImportFormatError, match=rf"bad\.json:{line}: frames\[2\]: transform_matrix"):
        import_nerfstudio(bad, tmp_path / "out")
    broken = scene.root / "broken.json"
    broken.write_text('{\n "frames": [\n  {"file_path": "a.png",,}\n ]\n}\n')
    assert main(["import", "nerfstudio", str(broken), str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "broken.json:3: not valid JSON" in err[0]
    distorted = scene.root / "distorted.json"
    distorted.write_text(json.dumps({"fl_x": 100.0, "k1": 0.1, "frames": frames[:2]}))
    with pytest.raises(ImportFormatError, match="k1 = 0.1: distorted"):
        import_nerfstudio(distorted, tmp_path / "out3")


def test_import_replaces_a_planted_link_instead_of_writing_through_it(scene, tmp_path):
    K = scene.frames[0].K
    doc = {"fl_x": K[0, 0], "fl_y": K[1, 1], "cx": K[0, 2] + 0.5, "cy": K[1, 2] + 0.5, "w": 128, "h": 96,
           "frames": [{"file_path": f"images/{fr.image.name}", "transform_matrix": _c2w_gl(fr.cam_from_world)}
                      for fr in scene.frames]}
    (scene.root / "transforms_link.json").write_text(json.dumps(doc))
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    out = tmp_path / "out"
    (out / "images").mkdir(parents=True)
    (out / "scene.json").symlink_to(victim)
    (out / "images" / f"000000{scene.frames[0].image.suffix.lower()}").symlink_to(victim)
    folder = import_nerfstudio(scene.root / "transforms_link.json", out, overwrite=True)
    assert victim.read_text() == "keep me"
    assert not (out / "scene.json").is_symlink() and np.abs(folder.poses() - scene.poses()).max() <= 1e-9
