"""geocond_core.data.importers.pairs: SuperGlue / LoFTR pair lists, with and without EXIF turns."""

from __future__ import annotations

import numpy as np
import pytest

from geocond_core.cli import main
from geocond_core.data.importers import ImportFormatError, import_pairs
from geocond_core.data.importers.pairs import turn_camera
from geocond_core.data.scene_folder import write_scene_folder
from geocond_core.data.synth import render_scene


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    seq = render_scene("object", 3, "orbit", 7, 128, 96)
    return write_scene_folder(tmp_path_factory.mktemp("src"), seq.images, seq.K, seq.cam_from_world, seq.depth)


def _line(scene, a: int, b: int, rot0: int = 0, rot1: int = 0) -> str:
    fa, fb = scene.frames[a], scene.frames[b]
    T = fb.cam_from_world @ np.linalg.inv(fa.cam_from_world)
    nums = [*fa.K.ravel(), *fb.K.ravel(), *T.ravel()]
    return " ".join([fa.image.name, fb.image.name, str(rot0), str(rot1)] + [repr(float(x)) for x in nums])


def test_pairs_round_trip(scene, tmp_path):
    txt = tmp_path / "pairs.txt"
    txt.write_text("# a comment\n" + _line(scene, 0, 1) + "\n\n" + _line(scene, 0, 2) + "\n")
    out = import_pairs(txt, scene.root / "images", tmp_path / "out")
    assert len(out) == 4 and out.tuples() == [(0, 1), (2, 3)]
    P = out.poses()
    G = scene.poses()
    for k, (a, b) in enumerate([(0, 1), (0, 2)]):
        assert np.abs(P[2 * k] - np.eye(4)).max() == 0
        rel_gt = G[b] @ np.linalg.inv(G[a])
        assert np.abs(P[2 * k + 1] @ np.linalg.inv(P[2 * k]) - rel_gt).max() <= 1e-9
        assert np.abs(out.intrinsics([2 * k, 2 * k + 1]) - scene.intrinsics([a, b])).max() <= 1e-9


def test_pairs_exif_turn_keeps_projections(scene, tmp_path):
    """A world point projects to (y, w - 1 - x) in the turned image with the turned camera."""
    fr = scene.frames[1]
    X = np.array([0.1, -0.05, 0.0, 1.0])
    X = np.linalg.inv(fr.cam_from_world) @ np.array([0.02, 0.01, 2.0, 1.0])  # a point in front of the camera
    K2, T2 = turn_camera(fr.K, fr.cam_from_world, 128, 96, 1)
    x = fr.K @ (fr.cam_from_world @ X)[:3]
    x2 = K2 @ (T2 @ X)[:3]
    x, x2 = x[:2] / x[2], x2[:2] / x2[2]
    assert np.abs(x2 - [x[1], 128 - 1 - x[0]]).max() <= 1e-9
    K4, T4 = turn_camera(fr.K, fr.cam_from_world, 128, 96, 4)
    assert np.abs(K4 - fr.K).max() <= 1e-12 and np.abs(T4 - fr.cam_from_world).max() <= 1e-12
    txt = tmp_path / "pairs.txt"
    txt.write_text(_line(scene, 1, 2, rot0=1, rot1=1) + "\n")  # one image size per tuple
    out = import_pairs(txt, scene.root / "images", tmp_path / "out")
    img = out.image(0)
    assert img.shape == (128, 96, 3)
    assert np.array_equal(img, np.rot90(scene.image(1), 1))
    assert np.abs(out.intrinsics([0])[0] - K2).max() <= 1e-12


def test_pairs_malformed_line_names_file_and_line(scene, tmp_path, capsys):
    txt = tmp_path / "pairs.txt"
    good = _line(scene, 0, 1)
    txt.write_text(good + "\n" + good.rsplit(" ", 1)[0] + "\n")
    with pytest.raises(ImportFormatError, match=r"pairs\.txt:2: expected 38 fields .* got 37"):
        import_pairs(txt, scene.root / "images", tmp_path / "out")
    txt.write_text(good.replace(" 0 0 ", " 0 7 ", 1) + "\n")
    assert main(["import", "pairs", str(txt), "--images", str(scene.root / "images"), str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pairs.txt:1: rot0, rot1 must be in 0..3" in err[0]
