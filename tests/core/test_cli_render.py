"""Tests of ``geocond render`` (geocond_core.cli.render) through ``geocond_core.cli.main``."""

from __future__ import annotations

import numpy as np
import pytest

from geocond_core.cli import CORE_COMMANDS, build_parser, main
from geocond_core.data.scene_folder import load_scene_folder
from geocond_core.data.synth import render_scene


def _args(out, *extra):
    return ["render", str(out), "--family", "object", "--frames", "3", "--trajectory",
            "orbit", "--seed", "4", "--width", "96", "--height", "64", *extra]


def test_render_writes_a_scene_folder_matching_the_renderer(tmp_path, capsys):
    out = tmp_path / "scene"
    assert main(_args(out)) == 0
    assert "wrote 3 frames" in capsys.readouterr().out
    sf = load_scene_folder(out)
    sf.verify()
    ref = render_scene("object", 3, "orbit", 4, 96, 64)
    assert sf.ids == [0, 1, 2] and sf.has_ground_truth
    for i in range(3):
        np.testing.assert_array_equal(sf.image(i), ref.images[i])
        np.testing.assert_array_equal(sf.depth(i), ref.depth[i])
    np.testing.assert_array_equal(sf.poses(), ref.cam_from_world)
    np.testing.assert_array_equal(sf.intrinsics(), ref.K)
    m = sf.meta
    assert (m["family"], m["trajectory"], m["seed"], m["width"], m["height"]) == (
        "object", "orbit", 4, 96, 64)
    assert m["regime"] == ["orbit"] * 3
    assert sf.tuples(2) == [(0, 1), (1, 2)]


def test_render_refuses_to_overwrite_and_checks_arguments(tmp_path, capsys):
    out = tmp_path / "scene"
    assert main(_args(out, "--frames", "2")) == 0
    assert main(_args(out)) == 2
    assert "exists" in capsys.readouterr().err
    assert main(_args(out, "--overwrite")) == 0
    assert len(load_scene_folder(out)) == 3
    assert main(_args(tmp_path / "z", "--frames", "0")) == 2
    assert "--frames" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["render", str(tmp_path / "q"), "--family", "moon", "--frames", "2",
              "--trajectory", "orbit", "--seed", "0"])
    assert e.value.code == 2


def test_render_is_registered():
    assert "render" in CORE_COMMANDS
    assert "render" in build_parser().format_help()
