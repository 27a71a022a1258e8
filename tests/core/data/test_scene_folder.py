"""Tests of geocond_core.data.scene_folder: round trip, RGB/BGR handling, default tuples and
validation errors that name the file, frame and field."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from geocond_core.data.scene_folder import (
    SceneFolderError,
    load_scene_folder,
    write_scene_folder,
)


def _data(n: int = 4, h: int = 12, w: int = 16, seed: int = 0):
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8)
    K = np.array([[20.0, 0.0, (w - 1) / 2], [0.0, 21.0, (h - 1) / 2], [0.0, 0.0, 1.0]])
    poses = []
    for _ in range(n):
        R = cv2.Rodrigues(rng.normal(size=3))[0]
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = rng.normal(size=3)
        poses.append(T)
    depth = rng.uniform(0.5, 5.0, (n, h, w)).astype(np.float32)
    depth[:, 0, 0] = 0.0
    return images, K, np.stack(poses), depth


def _folder(tmp_path: Path, **kw):
    images, K, poses, depth = _data()
    return write_scene_folder(tmp_path / "s", images, K, poses, depth, **kw), (images, K, poses,
                                                                             depth)


def _edit(tmp_path: Path, fn) -> Path:
    js = tmp_path / "s" / "scene.json"
    doc = json.loads(js.read_text())
    fn(doc)
    js.write_text(json.dumps(doc))
    return tmp_path / "s"


def test_round_trip_is_exact(tmp_path):
    sf, (images, K, poses, depth) = _folder(
        tmp_path, meta={"family": "indoor", "seed": np.int64(3)})
    sf = load_scene_folder(tmp_path / "s")
    assert sf.ids == [0, 1, 2, 3] and len(sf) == 4 and sf.has_ground_truth
    for i in range(4):
        np.testing.assert_array_equal(sf.image(i), images[i])
        np.testing.assert_array_equal(sf.depth(i), depth[i])
        np.testing.assert_array_equal(sf.frame(i).K, K)
        np.testing.assert_array_equal(sf.frame(i).cam_from_world, poses[i])  # repr floats
    np.testing.assert_array_equal(sf.poses(), poses)
    np.testing.assert_array_equal(sf.intrinsics([2, 0]), np.stack([K, K]))
    assert sf.meta == {"family": "indoor", "seed": 3}
    sf.verify()
    # loading through the scene.json path works too
    assert load_scene_folder(tmp_path / "s" / "scene.json").ids == sf.ids


def test_png_on_disk_is_bgr_and_memory_is_rgb(tmp_path):
    img = np.zeros((4, 5, 3), np.uint8)
    img[..., 0] = 255  # pure red in RGB
    sf = write_scene_folder(tmp_path / "r", [img], np.eye(3))
    raw = cv2.imread(str(sf.frame(0).image), cv2.IMREAD_UNCHANGED)
    assert raw[0, 0].tolist() == [0, 0, 255]  # OpenCV's BGR order on disk
    assert sf.image(0)[0, 0].tolist() == [255, 0, 0]
    assert not sf.has_ground_truth and sf.frame(0).depth is None
    with pytest.raises(SceneFolderError, match="cam_from_world"):
        sf.poses()
    with pytest.raises(SceneFolderError, match="depth"):
        sf.depth(0)


def test_default_and_explicit_tuples(tmp_path):
    sf, _ = _folder(tmp_path)
    assert sf.tuples(2) == [(0, 1), (1, 2), (2, 3)]
    assert sf.tuples(4) == [(0, 1, 2, 3)]
    with pytest.raises(ValueError, match="S"):
        sf.tuples(5)
    with pytest.raises(ValueError, match="S"):
        sf.tuples()
    images, K, poses, depth = _data()
    sf2 = write_scene_folder(tmp_path / "t", images, K, ids=["a", "b", "c", "d"],
                             tuples=[["d", "a"], ["b", "c", "a"]])
    assert sf2.tuples() == [("d", "a"), ("b", "c", "a")]
    assert sf2.tuples(3) == sf2.tuples()  # explicit tuples win
    assert sf2.index("c") == 2
    with pytest.raises(KeyError, match="zz"):
        sf2.frame("zz")


def test_write_refuses_existing_and_bad_inputs(tmp_path):
    images, K, poses, depth = _data()
    write_scene_folder(tmp_path / "s", images, K)
    with pytest.raises(FileExistsError):
        write_scene_folder(tmp_path / "s", images, K)
    write_scene_folder(tmp_path / "s", images[:2], K, overwrite=True)
    assert len(load_scene_folder(tmp_path / "s")) == 2
    with pytest.raises(ValueError, match="K"):
        write_scene_folder(tmp_path / "k", images, np.eye(4))
    with pytest.raises(ValueError, match="images"):
        write_scene_folder(tmp_path / "f", images.astype(np.float32), K)
    with pytest.raises(ValueError, match="depth"):
        write_scene_folder(tmp_path / "d", images, K, depth=depth[:, :5])


@pytest.mark.parametrize("edit, pattern", [
    (lambda d: d["frames"][1].__setitem__("K", [[1, 0, 0], [0, 1, 0]]),
     r"frames\[1\] \(id 1\): K: expected shape \(3, 3\)"),
    (lambda d: d["frames"][2]["K"][0].__setitem__(2, float("nan")),
     r"frames\[2\] \(id 2\): K: contains non-finite"),
    (lambda d: d["frames"][0]["K"][0].__setitem__(0, -3.0),
     r"frames\[0\] \(id 0\): K: focal lengths"),
    (lambda d: d["frames"][3]["cam_from_world"][0].__setitem__(0, 5.0),
     r"frames\[3\] \(id 3\): cam_from_world: rotation"),
    (lambda d: d["frames"][3]["cam_from_world"][3].__setitem__(0, 1.0),
     r"frames\[3\] \(id 3\): cam_from_world: last row"),
    (lambda d: d["frames"][2].__setitem__("cam_from_world", [[1, 2], [3, 4]]),
     r"frames\[2\] \(id 2\): cam_from_world: expected shape \(4, 4\)"),
    (lambda d: d["frames"][2].__setitem__("id", 1),
     r"frames\[2\] \(id 1\): id: duplicate of frames\[1\]"),
    (lambda d: d["frames"][2].__setitem__("id", True), r"frames\[2\]: id: expected an int"),
    (lambda d: d["frames"][1].pop("image"), r"frames\[1\] \(id 1\): image: missing"),
    (lambda d: d["frames"][1].__setitem__("image", "images/nope.png"),
     r"frames\[1\] \(id 1\): image: images/nope.png: missing or not a readable image"),
    (lambda d: d["frames"][0].__setitem__("depth", "depth/nope.npy"),
     r"frames\[0\] \(id 0\): depth: depth/nope.npy: missing or not a readable depth map"),
    (lambda d: d.__setitem__("tuples", [[0, 1], [2, 9]]), r"tuples\[1\]: unknown frame id 9"),
    (lambda d: d.__setitem__("tuples", [[0, 0]]), r"tuples\[0\]: repeats a frame id"),
    (lambda d: d.__setitem__("tuples", [[0]]), r"tuples\[0\]: expected a list of at least 2"),
    (lambda d: d.__setitem__("frames", []), r"frames: expected a non-empty list"),
    (lambda d: d.__setitem__("meta", [1]), r"meta: expected an object"),
])
def test_validation_errors_name_file_frame_and_field(tmp_path, edit, pattern):
    _folder(tmp_path)
    root = _edit(tmp_path, edit)
    with pytest.raises(SceneFolderError, match=pattern) as e:
        load_scene_folder(root)
    assert "scene.json" in str(e.value)


def test_missing_and_malformed_json(tmp_path):
    with pytest.raises(SceneFolderError, match="scene.json: file not found"):
        load_scene_folder(tmp_path)
    (tmp_path / "scene.json").write_text("{not json")
    with pytest.raises(SceneFolderError, match="not valid JSON"):
        load_scene_folder(tmp_path)
    (tmp_path / "scene.json").write_text("[1, 2]")
    with pytest.raises(SceneFolderError, match="top level"):
        load_scene_folder(tmp_path)


def test_optional_fields_and_unchecked_files(tmp_path):
    (tmp_path / "scene.json").write_text(json.dumps({"frames": [
        {"id": "x", "image": "a.png", "K": [[10, 0, 4], [0, 10, 3], [0, 0, 1]]},
        {"id": "y", "image": "b.png", "K": [[10, 0, 4], [0, 10, 3], [0, 0, 1]],
         "cam_from_world": None, "depth": None}]}))
    with pytest.raises(SceneFolderError, match="image: a.png: missing or not a readable image"):
        load_scene_folder(tmp_path)
    sf = load_scene_folder(tmp_path, check_files=False)
    assert sf.ids == ["x", "y"] and not sf.has_ground_truth and sf.tuples(2) == [("x", "y")]


def test_verify_reads_pixels(tmp_path):
    sf, _ = _folder(tmp_path)
    np.save(sf.frame(1).depth, np.ones((3, 3), np.float32))
    with pytest.raises(SceneFolderError, match=r"frame 1.*depth: shape"):
        sf.verify()
    sf.frame(2).image.write_bytes(b"not a png")
    with pytest.raises(SceneFolderError, match=r"frame 2.*image: .*: missing or not a readable image"):
        sf.image(2)
    sf.frame(0).depth.write_bytes(b"junk")
    with pytest.raises(SceneFolderError, match=r"frame 0.*depth: .*: missing or not a readable depth map"):
        sf.depth(0)
