"""Training of the GeoCond head: losses, early stopping, determinism, ablation inputs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from geocond_core.learn.baselines import nll_log_variance
from geocond_core.metrics import ause
from geocond_core.learn.train import TrainConfig, teacher_target, train_head

from synthetic_table import synthetic_table

FAST = TrainConfig(max_epochs=60, patience=15)


@pytest.fixture(scope="module")
def table():
    return synthetic_table()


def test_training_lowers_validation_loss_and_ranks_errors(table):
    result = train_head(table, TrainConfig(teacher="gt", max_epochs=60, patience=15))
    hist = [h["val_L"] for h in result.history]
    assert min(hist) < 0.5 * hist[0]
    val = table.split("val")
    u = result.model.predict(val["phi"], val["psi"]).uncertainty
    assert ause(val["err_ff"], u) < 0.5 * ause(val["err_ff"], val["native"])


def test_gate_learns_when_ba_helps(table):
    model = train_head(table, TrainConfig(teacher="orbit", max_epochs=60, patience=15)).model
    test = table.split("test")
    g = model.predict(test["phi"], test["psi"]).gate
    helps = test["err_ba"] < test["err_ff"]
    assert np.mean((g >= 0.5) == helps) > 0.9


def test_deterministic_for_a_seed(table):
    a = train_head(table, TrainConfig(max_epochs=5, seed=3)).model
    b = train_head(table, TrainConfig(max_epochs=5, seed=3)).model
    c = train_head(table, TrainConfig(max_epochs=5, seed=4)).model
    for (k, v), (_, w), (_, x) in zip(a.head.state_dict().items(), b.head.state_dict().items(), c.head.state_dict().items()):
        assert torch.equal(v, w), k
    assert any(not torch.equal(v, x) for v, x in zip(a.head.state_dict().values(), c.head.state_dict().values()))


def test_early_stopping_returns_the_best_epoch(table):
    result = train_head(table, TrainConfig(teacher="gt", max_epochs=200, patience=5, lr=0.05))
    best = min(range(len(result.history)), key=lambda k: result.history[k]["val_L"])
    assert result.best_epoch == best
    assert len(result.history) <= best + 5 + 1
    assert result.model.metrics["best_val_loss"] == pytest.approx(result.history[best]["val_L"])


def test_dropped_features_carry_no_information(table):
    model = train_head(table, TrainConfig(max_epochs=5, drop_features=("parallax", "native_conf"))).model
    phi, psi = table["phi"][:20].copy(), table["psi"][:20]
    base = model.predict(phi, psi).uncertainty
    phi[:, 0] += 100.0
    phi[:, 6] -= 50.0
    np.testing.assert_array_equal(model.predict(phi, psi).uncertainty, base)
    with pytest.raises(ValueError, match="unknown feature names"):
        train_head(table, TrainConfig(max_epochs=1, drop_features=("nope",)))


def test_teacher_targets(table):
    y, ok = teacher_target(table, "orbit")
    np.testing.assert_allclose(y, np.log1p(table["orbit"]))
    y, ok = teacher_target(table, "gt-fail", tau_deg=10.0)
    np.testing.assert_array_equal(y, (table["err_ff"] > 10.0).astype(float))
    cyc = table.columns["cycle"].copy()
    table.columns["cycle"][:5] = np.nan
    try:
        y, ok = teacher_target(table, "cycle")
        assert not ok[:5].any() and ok[5:].all() and np.isfinite(y).all()
    finally:
        table.columns["cycle"][:] = cyc
    with pytest.raises(ValueError, match="teacher must be one of"):
        teacher_target(table, "magic")


def test_binary_and_nll_objectives_train(table):
    fail = train_head(table, TrainConfig(teacher="gt-fail", tau_deg=10.0, max_epochs=30, patience=10)).model
    nll = train_head(table, TrainConfig(teacher="gt", objective="nll", max_epochs=30, patience=10)).model
    val = table.split("val")
    u_fail = fail.predict(val["phi"], val["psi"]).uncertainty
    s_nll = nll_log_variance(nll, val["phi"], val["psi"])
    for score in (u_fail, s_nll):
        assert ause(val["err_ff"], score) < 0.5 * ause(val["err_ff"], val["native"])
    assert nll.teacher == "nll-gt"


def test_residual_branch_learns_its_target(table):
    result = train_head(table, TrainConfig(teacher="gt", residual=True, max_epochs=40, patience=10))
    assert "val_L_r" in result.history[0]
    assert result.history[result.best_epoch]["val_L_r"] < result.history[0]["val_L_r"]


def test_select_teacher_keeps_the_best_on_validation(table):
    from geocond_core.pairtable import PairTable
    from geocond_core.learn.train import select_teacher

    rng = np.random.default_rng(5)
    # the orbit column carries no information here, and no pair has a cycle residual
    cols = dict(table.columns, orbit=rng.uniform(0.0, 50.0, len(table)), cycle=np.full(len(table), np.nan))
    noisy = PairTable(cols, table.meta)
    result, scores = select_teacher(noisy, FAST, teachers=("orbit", "gt", "cycle"))
    assert set(scores) == {"orbit", "gt"}  # cycle skipped: no target
    assert result.model.teacher == "gt" and scores["gt"] < scores["orbit"]
    val = noisy.split("val")
    u = result.model.predict(val["phi"], val["psi"]).uncertainty
    assert ause(val["err_ff"], u) == pytest.approx(scores["gt"])
    with pytest.raises(ValueError, match="teachers"):
        select_teacher(noisy, FAST, teachers=("magic",))
    with pytest.raises(ValueError, match="no teacher"):
        select_teacher(noisy, FAST, teachers=("cycle",))


def _write(table, out: Path, name: str, rename: str = "") -> Path:
    import json

    from geocond_core.pairtable import write_shard

    out.mkdir(parents=True)
    (out / "meta.json").write_text(json.dumps({"backbone": "synthetic", "name": name, "families": ["indoor"]}))
    for scene in table.scenes:
        part = table.select(table["scene"] == scene)
        cols = dict(part.columns)
        if rename:
            cols["scene"] = np.char.add(rename, cols["scene"])
        write_shard(out, rename + scene, cols)
    return out


def test_concat_tables_keeps_splits_and_rejects_a_scene_in_two_splits(table):
    from geocond_core.pairtable import PairTable, TableError
    from geocond_core.learn.train import concat_tables

    a = table.select(np.isin(table["scene"], table.scenes[:15]))
    b = PairTable(dict(table.select(np.isin(table["scene"], table.scenes[15:])).columns), {**table.meta, "name": "b"})
    both = concat_tables([a, b])
    assert len(both) == len(table) and both.scenes == table.scenes
    for k in ("phi", "err_ff", "split", "scene"):
        np.testing.assert_array_equal(both[k], table[k])
    assert both.meta["name"] == "synthetic+b" and both.meta["backbone"] == "synthetic"
    assert concat_tables([a, a]).split("val").scenes == a.split("val").scenes  # same scene, same split: fine
    moved = dict(a.columns)
    moved["split"] = np.where(a["split"] == "val", "test", a["split"])
    with pytest.raises(TableError, match="splits must be disjoint by scene"):
        concat_tables([a, PairTable(moved, a.meta)])
    with pytest.raises(TableError, match="different backbones"):
        concat_tables([a, PairTable(dict(b.columns), {**b.meta, "backbone": "other"})])
    with pytest.raises(ValueError, match="no tables"):
        concat_tables([])


def test_cli_trains_on_several_tables_with_dropped_features(table, tmp_path):
    from geocond_core.cli import main
    from geocond_core.learn.head import load_checkpoint

    half = table.scenes[::2]
    t1 = _write(table.select(np.isin(table["scene"], half)), tmp_path / "t1", "t1")
    t2 = _write(table.select(~np.isin(table["scene"], half)), tmp_path / "t2", "t2", rename="other-")
    assert main(["train", str(t1), str(t2), "--teacher", "gt", "--max-epochs", "20", "--quiet",
                 "--drop-feature", "native_conf", "--out", str(tmp_path / "h.pt")]) == 0
    model = load_checkpoint(tmp_path / "h.pt")
    assert model.data["table"] == "t1+t2" and model.data["drop_features"] == ["native_conf"]
    assert model.data["n_train"] == int((table["split"] == "train").sum())
    val = table.split("val")
    phi = val["phi"].copy()
    u0 = model.predict(phi, val["psi"]).uncertainty
    phi[:, 6] += 100.0  # native_conf carries nothing
    np.testing.assert_allclose(model.predict(phi, val["psi"]).uncertainty, u0, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("field, value", [("max_epochs", 0), ("patience", 0), ("batch_size", 0), ("hidden", 0),
                                          ("dropout", 1.0), ("lr", 0.0), ("lr", float("nan")), ("weight_decay", -1e-4),
                                          ("tau_deg", 0.0)])
def test_train_config_refuses_values_training_cannot_run_with(field, value):
    from geocond_core.errors import InputError

    with pytest.raises(InputError, match=rf"TrainConfig\.{field}: expected"):
        TrainConfig(**{field: value})


def test_train_cli_names_a_bad_epoch_count_in_one_line(tmp_path, capsys):
    from geocond_core.cli import main

    # refused when the configuration is made, before the table is read (this one does not exist)
    assert main(["train", str(tmp_path / "no-table"), "--out", str(tmp_path / "h.pt"), "--max-epochs", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["geocond train: error: TrainConfig.max_epochs: expected at least 1, got 0"]
