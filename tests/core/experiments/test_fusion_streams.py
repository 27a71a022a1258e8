"""geocond_core.experiments.fusion and the fusion CLI on scene folders (named apart from tests/core/control/test_fusion.py: pytest imports test modules by basename): the edges of a rendered stream, fused as the predictor publishes them."""

from __future__ import annotations

import json

import numpy as np
import pytest

from geocond_core.cli import main
from geocond_core.control.covariance import load_covariance_model, sidecar_path
from geocond_core.data.synth.render import render_scene_to_folder
from geocond_core.experiments.fusion import SETTINGS, folder_edges, stream_edges, window_starts
from geocond_core.learn.head import load_checkpoint

MODEL = "geocond_core/models/geocond_general.pt"


def test_stream_edges_refine_as_the_predictor_does():
    """With ``refine`` the tuples with a REFINE edge are refined (the same edges, decisions and u), the
    refined edges carry BA's covariance (the file has ba_scales), the others the learned one unchanged."""
    head = load_checkpoint(MODEL)
    cov = load_covariance_model(sidecar_path(MODEL), head.model_id)
    ff = stream_edges("outdoor", 501, head, cov, n_frames=7)
    ref = stream_edges("outdoor", 501, head, cov, n_frames=7, refine=True)
    for key in ("frame_ids", "tuple_id", "u", "decision"):
        np.testing.assert_array_equal(ff[key], ref[key])
    assert not ff["refined"].any() and 0 < ref["refined"].sum() < len(ref["refined"])
    r = ref["refined"]
    assert not np.allclose(ref["T"][r], ff["T"][r])
    np.testing.assert_array_equal(ref["T"][~r], ff["T"][~r])
    np.testing.assert_array_equal(ref["cov_geocond"][~r & (ff["decision"] == ref["decision"])][:, 3:, 3:],
                                  ff["cov_geocond"][~r][:, 3:, 3:])
    assert not np.allclose(ref["var_geocond"][r], ff["var_geocond"][r])
    # fewer halves: the same refined poses, other half-sample variances
    few = stream_edges("outdoor", 501, head, cov, n_frames=7, refine=True, half_samples=4)
    np.testing.assert_array_equal(few["T"], ref["T"])
    assert not np.allclose(few["var_geocond"][r], ref["var_geocond"][r])


def test_window_starts_cover_every_frame():
    assert window_starts(16, 5, 2) == [0, 2, 4, 6, 8, 10, 11]
    assert window_starts(7, 5, 2) == [0, 2]
    assert window_starts(5, 5, 2) == [0]
    with pytest.raises(ValueError, match="window"):
        window_starts(4, 5, 2)


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    """Two rendered 7-frame outdoor streams written as scene folders (val, test)."""
    root = tmp_path_factory.mktemp("streams")
    for name, seed in (("val", 1502), ("test", 502)):
        render_scene_to_folder(root / name, "outdoor", 7, "mixed", seed)
    return root


def test_folder_edges_are_the_stream_of_the_folders_frames(folders):
    """A scene folder's frames in file order are the stream: the folder the renderer wrote gives the
    rendered stream's edges (same windows, decisions, poses, ground truth)."""
    head = load_checkpoint(MODEL)
    cov = load_covariance_model(sidecar_path(MODEL), head.model_id)
    a = folder_edges(folders / "test", head, cov, backbone="classical-silent")
    b = stream_edges("outdoor", 502, head, cov, n_frames=7)
    for key in ("frame_ids", "tuple_id", "decision"):
        np.testing.assert_array_equal(a[key], b[key])
    for key in ("T", "u", "gt_cam_from_world"):
        np.testing.assert_allclose(a[key], b[key], atol=1e-6)
    with pytest.raises(ValueError, match="fewer than the window"):
        folder_edges(folders / "test", head, cov, window=8)


def test_fusion_cli_on_scene_folders_writes_the_report_and_the_trajectory_figure(folders, tmp_path, capsys):
    out = tmp_path / "report"
    assert main(["covariance", "fusion", "--model", MODEL, "--backbone", "classical-silent",
                 "--val-folder", str(folders / "val"), "--test-folder", str(folders / "test"),
                 "--report", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    row = metrics["full"]["streams"][0]
    assert row["name"] == "test" and set(SETTINGS) <= set(row)
    assert all(np.isfinite(row[s]) and row[f"{s}_nodes"] >= 3 for s in SETTINGS)
    # the fused poses' covariances with and without the global test's factor (the same where it did not scale)
    fn = metrics["full"]["fused_rotation_nees"]
    for s in SETTINGS:
        scale, w = row[f"{s}_covariance_scale"], fn[s]["without_global_test"]
        assert scale >= 1.0 and fn[s]["streams_scaled"] == int(scale != 1.0) and w["n"] == fn[s]["n"]
        assert (w["median"] == pytest.approx(fn[s]["median"] * scale)) if fn[s]["n"] else True
    assert "_trajectories" not in metrics["full"]
    assert (out / "fusion_trajectories.png").stat().st_size > 1000
    report = (out / "report.md").read_text()
    assert "real scenes" in report and "| test |" in report and "fusion_trajectories.png" in report
    assert "without the global test" in report
    capsys.readouterr()
    assert main(["covariance", "fusion", "--model", MODEL, "--val-folder", str(folders / "val"),
                 "--report", str(tmp_path / "other")]) == 2
    assert "--val-folder and --test-folder go together" in capsys.readouterr().err
    assert main(["covariance", "fusion", "--model", MODEL, "--val-folder", str(folders / "val"),
                 "--test-folder", str(tmp_path / "typo"), "--report", str(tmp_path / "other")]) == 2
    err = capsys.readouterr().err
    assert "not a scene folder" in err and "typo" in err and "stream " not in err  # checked before any pass
    for extra in (["--half-samples", "8"], ["--refine", "--half-samples", "3"]):  # without --refine; too few
        assert main(["covariance", "fusion", "--model", MODEL, "--val-folder", str(folders / "val"), "--test-folder",
                     str(folders / "test"), "--report", str(tmp_path / "other"), *extra]) == 2
        err = capsys.readouterr().err
        assert "--half-samples goes with --refine and needs at least 4" in err and "stream " not in err
    for extra, says in ((["--streams", "0"], "--streams must be at least 1, got 0"),
                        (["--val-streams", "0"], "--val-streams must be at least 1, got 0"),
                        (["--frames", "4"], "--frames must be at least 5, got 4")):  # (the report was all NaN)
        assert main(["covariance", "fusion", "--model", MODEL, "--report", str(tmp_path / "refused"), *extra]) == 2
        err = capsys.readouterr().err
        assert says in err and "stream " not in err
    assert not any((tmp_path / "refused").iterdir())  # (the CLI makes every --report folder before any work)


def test_gnc_prior_changes_only_geocond_and_is_recorded(folders):
    """``gnc_prior``: GeoCond's Pose3 GNC takes one threshold per edge from the edges' ``p_fail`` (the head's
    failure probability, carried by the edges); the baselines keep the one threshold, so their ATEs are
    bit for bit those without it."""
    from geocond_core.experiments.fusion import ate_comparison

    head = load_checkpoint(MODEL)
    cov = load_covariance_model(sidecar_path(MODEL), head.model_id)
    val = [folder_edges(folders / "val", head, cov, backbone="classical-silent")]
    test = [folder_edges(folders / "test", head, cov, backbone="classical-silent")]
    e = test[0]
    np.testing.assert_allclose(e["p_fail"], head.failure_probability(e["u"]), rtol=1e-12)
    plain = ate_comparison(test, val)
    prior = ate_comparison(test, val, gnc_prior=True)
    assert prior["gnc_prior"] and not plain["gnc_prior"]
    for s in ("fixed", "inliers"):
        assert prior["streams"][0][s] == plain["streams"][0][s]
    assert np.isfinite(prior["streams"][0]["geocond"])
