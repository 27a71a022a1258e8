"""geocond_core.data.importers.colmap: COLMAP models written by pycolmap's own writer, read back exactly."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from geocond_core.cli import main
from geocond_core.data.importers import ImportFormatError, import_colmap
from geocond_core.data.scene_folder import write_scene_folder
from geocond_core.data.synth import render_scene


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    seq = render_scene("object", 4, "orbit", 5, 160, 120)
    return write_scene_folder(tmp_path_factory.mktemp("src"), seq.images, seq.K, seq.cam_from_world)


def _reconstruction(scene, model: str = "PINHOLE", extra=()) -> pycolmap.Reconstruction:
    """A pycolmap model of the rendered scene (COLMAP pixel centres: cx + 0.5)."""
    rec = pycolmap.Reconstruction()
    for k, fr in enumerate(scene.frames):
        K = fr.K
        if model == "SIMPLE_PINHOLE":
            params = [K[0, 0], K[0, 2] + 0.5, K[1, 2] + 0.5]
        elif model == "PINHOLE":
            params = [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5]
        else:
            params = [K[0, 0], K[0, 2] + 0.5, K[1, 2] + 0.5, *extra]
        cam = pycolmap.Camera(model=model, width=160, height=120, params=params, camera_id=k + 1)
        rec.add_camera_with_trivial_rig(cam)
        im = pycolmap.Image(name=fr.image.name, camera_id=k + 1, image_id=k + 1)
        T = fr.cam_from_world
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(T[:3, :3]), T[:3, 3]))
    return rec


@pytest.mark.parametrize("writer", ["write_text", "write_binary"])
@pytest.mark.parametrize("model", ["PINHOLE", "SIMPLE_PINHOLE"])
def test_colmap_round_trip(scene, tmp_path, writer, model):
    sparse = tmp_path / "sparse"
    sparse.mkdir()
    getattr(_reconstruction(scene, model), writer)(str(sparse))
    out = import_colmap(sparse, scene.root / "images", tmp_path / "out")
    assert len(out) == len(scene)
    assert np.abs(out.poses() - scene.poses()).max() <= 1e-9
    assert np.abs(out.intrinsics() - scene.intrinsics()).max() <= 1e-9  # the 0.5 px shift undone
    for a, b in zip(out.frames, scene.frames):  # copied byte for byte into the new folder
        assert a.image.parent == tmp_path / "out" / "images" and a.image.read_bytes() == b.image.read_bytes()
    assert out.meta["source"] == "colmap"


def test_colmap_distorted_model_is_undistorted(scene, tmp_path):
    sparse = tmp_path / "sparse"
    sparse.mkdir()
    _reconstruction(scene, "SIMPLE_RADIAL", extra=(0.05,)).write_text(str(sparse))
    out = import_colmap(sparse, scene.root / "images", tmp_path / "out")
    assert out.meta["undistorted"] == ["SIMPLE_RADIAL"]
    assert np.abs(out.poses() - scene.poses()).max() <= 1e-9  # undistortion leaves poses alone
    for fr in out.frames:
        assert fr.image.parent == tmp_path / "out" / "images" and fr.image.suffix == ".png"
        assert out.image(fr.id).ndim == 3
    with pytest.raises(ImportFormatError, match="SIMPLE_RADIAL"):
        import_colmap(sparse, scene.root / "images", tmp_path / "out2", undistort=False)


def test_colmap_refuses_fisheye_naming_the_model(scene, tmp_path):
    sparse = tmp_path / "sparse"
    sparse.mkdir()
    _reconstruction(scene, "SIMPLE_RADIAL_FISHEYE", extra=(0.01,)).write_text(str(sparse))
    with pytest.raises(ImportFormatError, match="SIMPLE_RADIAL_FISHEYE is not supported"):
        import_colmap(sparse, scene.root / "images", tmp_path / "out")


def test_colmap_malformed_text_names_file_and_line(scene, tmp_path, capsys):
    sparse = tmp_path / "sparse"
    sparse.mkdir()
    _reconstruction(scene).write_text(str(sparse))
    lines = (sparse / "images.txt").read_text().splitlines()
    first = next(i for i, s in enumerate(lines) if s and not s.startswith("#"))
    lines[first] = lines[first].replace(" ", " x", 1)  # QW no longer a number
    (sparse / "images.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(ImportFormatError, match=rf"images\.txt:{first + 1}: pose: not a number"):
        import_colmap(sparse, scene.root / "images", tmp_path / "out")
    assert main(["import", "colmap", str(sparse), "--images", str(scene.root / "images"), str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("geocond import colmap: error: ") and f"images.txt:{first + 1}" in err[0]


def test_colmap_cli_writes_a_scene_folder(scene, tmp_path, capsys):
    sparse = tmp_path / "sparse"
    sparse.mkdir()
    _reconstruction(scene).write_text(str(sparse))
    assert main(["import", "colmap", str(sparse), "--images", str(scene.root / "images"), str(tmp_path / "o")]) == 0
    assert f"{len(scene)} frames" in capsys.readouterr().out
    assert main(["import", "colmap", str(sparse), "--images", str(scene.root / "images"), str(tmp_path / "o")]) == 2
    assert "exists" in capsys.readouterr().err
