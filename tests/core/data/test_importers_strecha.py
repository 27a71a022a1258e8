"""geocond_core.data.importers.strecha: the benchmark's .camera files, places, rescaled images."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from geocond_core.cli import main
from geocond_core.data.importers import ImportFormatError, import_strecha
from geocond_core.data.importers.strecha import place_of
from geocond_core.data.scene_folder import write_scene_folder
from geocond_core.errors import InputError
from geocond_core.data.synth import render_scene


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    seq = render_scene("object", 3, "orbit", 4, 128, 96)
    return write_scene_folder(tmp_path_factory.mktemp("src"), seq.images, seq.K, seq.cam_from_world)


def _benchmark(scene, root, name: str, scale: int = 1):
    """Write ``scene`` in the benchmark's layout (camera files for an image ``scale`` x larger)."""
    d = root / name
    (d / "images").mkdir(parents=True)
    (d / "gt_dense_cameras").mkdir()
    for fr in scene.frames:
        img = fr.image.stem + ".png"
        cv2.imwrite(str(d / "images" / img), cv2.imread(str(fr.image)))
        K = fr.K.copy()
        K[:2, :2] *= scale
        K[:2, 2] = (K[:2, 2] + 0.5) * scale - 0.5
        R = fr.cam_from_world[:3, :3].T  # camera-to-world
        C = -R @ fr.cam_from_world[:3, 3]
        rows = [*K, [0, 0, 0], *R, C, [128 * scale, 96 * scale]]
        (d / "gt_dense_cameras" / (img + ".camera")).write_text(
            "\n".join(" ".join(repr(float(v)) if k < 8 else str(int(v)) for v in r) for k, r in enumerate(rows)) + "\n")
    return d


def test_strecha_round_trip_and_places(scene, tmp_path):
    src = tmp_path / "bench"
    _benchmark(scene, src, "castle-P19")
    _benchmark(scene, src, "castle-P30", scale=3)  # camera files of the full-size originals
    out = import_strecha(src, tmp_path / "out")
    assert [f.root.name for f in out] == ["castle-P19", "castle-P30"]
    for f in out:
        assert np.abs(f.poses() - scene.poses()).max() <= 1e-9
        assert np.abs(f.intrinsics() - scene.intrinsics()).max() <= 1e-9
        assert f.meta["place"] == "castle" and f.meta["source"] == "strecha"
    assert place_of("Herz-Jesus-P25") == place_of("Herz-Jesus-P8") == "Herz-Jesus"
    small = import_strecha(src / "castle-P19", tmp_path / "small", max_size=64)[0]
    assert small.image(0).shape == (48, 64, 3)
    assert np.abs(small.intrinsics()[0][:2, :2] - scene.intrinsics()[0][:2, :2] / 2).max() <= 1e-9
    assert np.abs(small.intrinsics()[0][:2, 2] - ((scene.intrinsics()[0][:2, 2] + 0.5) / 2 - 0.5)).max() <= 1e-9


def test_strecha_malformed_camera_names_file_and_line(scene, tmp_path, capsys):
    d = _benchmark(scene, tmp_path / "bench", "entry-P10")
    cam = sorted((d / "gt_dense_cameras").iterdir())[1]
    lines = cam.read_text().splitlines()
    lines[3] = "0 0 0.2"
    cam.write_text("\n".join(lines) + "\n")
    with pytest.raises(ImportFormatError, match=rf"{cam.name}:4: distortion .* not zero"):
        import_strecha(d, tmp_path / "out")
    lines[3] = "0 0 0"
    lines[6] = "0.1 0.2 nope"
    cam.write_text("\n".join(lines) + "\n")
    assert main(["import", "strecha", str(d), str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{cam.name}:7: R row 3: not a number" in err[0]


@pytest.mark.parametrize("max_size", [0, -5, 3])
def test_strecha_max_size_below_an_image_is_refused_before_anything_is_written(scene, tmp_path, capsys, max_size):
    src = _benchmark(scene, tmp_path / "bench", "fountain-P11").parent
    with pytest.raises(InputError, match=rf"max_size: expected an integer of at least 4 .*got {max_size}"):
        import_strecha(src, tmp_path / "out", max_size=max_size)
    assert not (tmp_path / "out").exists()
    assert main(["import", "strecha", str(src), str(tmp_path / "o"), "--max-size", str(max_size)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "max_size: expected an integer of at least 4" in err[0]
    assert not (tmp_path / "o").exists()

