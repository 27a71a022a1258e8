"""Pair-table builder: rows per pair, scene-disjoint splits, determinism and resumability."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from geocond_core.pairtable import COLUMNS, TableError, load_table, shard_path
from geocond_core.data.table_builder import BuildConfig, build_table, plan_scenes, tuple_windows

TINY = BuildConfig(families=("indoor",), scenes=3, frames_per_scene=6, tuple_size=3, tuples_per_scene=2,
                   orbit_permutations=3, width=240, height=180, seed=5)


@pytest.fixture(scope="module")
def tiny_table(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tables") / "tiny"
    build_table(out, TINY, workers=1, progress=False)
    return out


def test_plan_is_scene_disjoint_and_deterministic():
    cfg = BuildConfig(families=("indoor", "outdoor"), scenes=20, seed=3)
    plans = plan_scenes(cfg)
    assert plans == plan_scenes(cfg)
    for fam in cfg.families:
        splits = [p.split for p in plans if p.family == fam]
        assert splits.count("train") == 14 and splits.count("val") == 3 and splits.count("test") == 3
    assert len({p.scene for p in plans}) == 40
    assert plan_scenes(BuildConfig(scenes=3))[0].split in ("train", "val", "test")
    assert {p.split for p in plan_scenes(BuildConfig(scenes=3))} == {"train", "val", "test"}


def test_tuple_windows():
    assert tuple_windows(14, 5, 4) == [[0, 1, 2, 3, 4], [3, 4, 5, 6, 7], [6, 7, 8, 9, 10], [9, 10, 11, 12, 13]]
    assert tuple_windows(5, 5, 3) == [[0, 1, 2, 3, 4]]


def test_rows_have_every_column_and_sane_values(tiny_table: Path):
    t = load_table(tiny_table)
    assert set(COLUMNS) <= set(t.columns)
    assert len(t) == 3 * 2 * 3  # scenes x tuples x pairs of a 3-tuple
    assert set(t["split"].tolist()) == {"train", "val", "test"}
    for split in ("train", "val", "test"):
        others = set(t.select(t["split"] != split).scenes)
        assert not set(t.split(split).scenes) & others
    assert np.isfinite(t["phi"]).all() and np.isfinite(t["psi"]).all()
    assert (t["err_ff"] >= 0).all() and (t["err_ff"] <= 180).all() and (t["err_ba"] >= 0).all()
    assert (t["orbit"] >= 0).all()
    np.testing.assert_allclose(np.linalg.norm(t["psi"][:, :4], axis=1), 1.0, atol=1e-9)
    assert (t["frame_i"] < t["frame_j"]).all()
    np.testing.assert_array_equal(t["native"], t["phi"][:, 6])
    ok = ~t["lost"]
    assert np.median(t["err_ff"][ok]) < 30.0  # most pairs of these short windows are well conditioned
    # BA's two variance sources (the covariance model's ba_source): positive where present, NaN elsewhere
    for col in ("ba_var", "ba_hs_var"):
        assert t[col].shape == (len(t), 5) and (np.isnan(t[col]) | (t[col] > 0)).all()
    assert np.isfinite(t["ba_hs_var"]).all(1).any()
    # refined: BA placed both frames; elsewhere psi_ba is the feed-forward pose and BA has no variances
    assert t["refined"].dtype == bool and t["refined"].any() and not (t["refined"] & t["lost"]).any()
    np.testing.assert_array_equal(t["psi_ba"][~t["refined"]], t["psi"][~t["refined"]])
    assert np.isnan(t["ba_hs_var"][~t["refined"]]).all()


def test_build_is_deterministic_and_resumable(tmp_path: Path, tiny_table: Path):
    ref = load_table(tiny_table)
    out = tmp_path / "resumed"
    build_table(out, TINY, workers=1, progress=False)
    victim = sorted((out / "shards").glob("*.npz"))[1]
    victim.unlink()  # an interrupted build: one scene missing
    (out / "shards" / ".stale.123.tmp").write_bytes(b"partial")  # a torn temp file is ignored
    again = build_table(out, TINY, workers=2, progress=False)
    assert len(again) == len(ref)
    for name in COLUMNS:
        if ref[name].dtype.kind == "f":
            np.testing.assert_array_equal(np.nan_to_num(again[name], nan=-1), np.nan_to_num(ref[name], nan=-1))
        else:
            np.testing.assert_array_equal(again[name], ref[name])


def test_other_configuration_in_the_same_folder_is_refused(tiny_table: Path):
    with pytest.raises(ValueError, match="another configuration"):
        build_table(tiny_table, BuildConfig(families=("indoor",), scenes=4), progress=False)


def test_corrupt_shard_is_named(tmp_path: Path, tiny_table: Path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(tiny_table, copy)
    shard = shard_path(copy, load_table(copy).scenes[0])
    shard.write_bytes(shard.read_bytes()[:100])
    with pytest.raises(TableError, match=shard.name):
        load_table(copy)
    with pytest.raises(TableError, match="no meta.json"):
        load_table(tmp_path)


# --------------------------------------------------------------------------- tables from scene folders
@pytest.fixture(scope="module")
def folders(tmp_path_factory) -> Path:
    """Three scene folders: s0 and s1 share place 'a' (only s0 has depth files), s2 is place 'b'."""
    from geocond_core.data.scene_folder import write_scene_folder
    from geocond_core.data.synth import render_scene

    root = tmp_path_factory.mktemp("folders")
    for k, place in enumerate(["a", "a", "b"]):
        seq = render_scene("object", 5, "orbit", 20 + k, 160, 120)
        write_scene_folder(root / f"s{k}", seq.images, seq.K, seq.cam_from_world, seq.depth if k == 0 else None,
                           meta={"place": place, "family": "object"})
    return root


def test_folder_table_uses_what_the_folders_hold(folders: Path, tmp_path: Path):
    from geocond_core.data.table_builder import FolderBuildConfig, build_table_from_folders, plan_folders

    cfg = FolderBuildConfig(folders=(str(folders),), tuple_size=3, tuples_per_scene=1, wide_tuples=1,
                            orbit_permutations=0, seed=1)
    plans = {p.scene: p for p in plan_folders(cfg)}
    assert plans["s0"].split == plans["s1"].split != plans["s2"].split  # disjoint by place
    table = build_table_from_folders(tmp_path / "t", cfg, progress=False)
    assert sorted(table.scenes) == ["s0", "s1", "s2"] and len(table) == 3 * 2 * 3  # 2 tuples of 3 pairs
    s0, s1 = table["scene"] == "s0", table["scene"] == "s1"
    assert np.isfinite(table["gt_parallax"][s0]).all() and np.isnan(table["gt_parallax"][s1]).all()
    assert np.isnan(table["orbit"]).all()  # no orbit teacher asked for: one pass per tuple
    assert np.isfinite(table["err_ff"]).all() and np.isfinite(table["cycle"]).any()
    assert load_table(tmp_path / "t").meta["scenes"]["s1"]["place"] == "a"
    again = build_table_from_folders(tmp_path / "t", cfg, progress=False)  # resumes: nothing to do
    assert np.array_equal(again["err_ff"], table["err_ff"])


def test_folder_splits_refuse_a_place_in_two_splits(folders: Path):
    from geocond_core.data.table_builder import FolderBuildConfig, plan_folders

    cfg = FolderBuildConfig(folders=(f"train={folders / 's0'}", f"test={folders / 's1'}", str(folders / "s2")))
    with pytest.raises(ValueError, match="place 'a' is in both train and test"):
        plan_folders(cfg)
    ok = plan_folders(FolderBuildConfig(folders=(f"val={folders / 's0'}", str(folders / "s1"), str(folders / "s2"))))
    assert [p.split for p in ok][:2] == ["val", "val"]  # s1 follows its place


def test_folder_tuples_windows_and_wide_draws(folders: Path):
    from geocond_core.data.scene_folder import load_scene_folder
    from geocond_core.data.table_builder import folder_tuples

    f = load_scene_folder(folders / "s2")
    t = folder_tuples(f, 3, 2, 4, seed=0)
    assert t[:2] == [(0, 1, 2), (2, 3, 4)] and len(t) == 6 and len(set(t)) == 6
    assert all(list(x) == sorted(x) for x in t) and t == folder_tuples(f, 3, 2, 4, seed=0)
    assert len(folder_tuples(f, 3, 0, 100, seed=0)) == 10  # C(5, 3): every subset at most once
