"""GeoCond head: architecture, prediction contract, checkpoint round trip and refusals."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from geocond_core.learn.features import FEATURE_NAMES, PSI_NAMES
from geocond_core.learn.head import (CHECKPOINT_VERSION, CheckpointError, GeoCondHead, GeoCondModel,
                               load_checkpoint, save_checkpoint)


def _model(seed: int = 0) -> GeoCondModel:
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    return GeoCondModel(GeoCondHead(), mean=rng.normal(size=14), std=rng.uniform(0.5, 2, 14), backbone="classical-sift",
                        teacher="orbit", seed=seed, data={"table": "t"}, metrics={"val_ause": 0.2},
                        calibration={"a": 1.5, "b": -2.0, "tau_deg": 30.0})


def _inputs(n: int = 10, seed: int = 1):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, 7)), rng.normal(size=(n, 7))


def test_about_20k_parameters():
    n = _model().num_parameters()
    assert 15_000 <= n <= 25_000


def test_outputs_shapes_ranges_and_unit_residual():
    out = _model().predict(*_inputs(12))
    assert out.uncertainty.shape == (12,) and out.gate.shape == (12,) and out.residual.shape == (12, 7)
    assert ((out.gate > 0) & (out.gate < 1)).all()
    np.testing.assert_allclose(np.linalg.norm(out.residual[:, :4], axis=1), 1.0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(out.residual[:, 4:], axis=1), 1.0, atol=1e-9)


def test_prediction_is_deterministic_and_per_pair():
    m = _model()
    phi, psi = _inputs(8)
    a, b = m.predict(phi, psi), m.predict(phi, psi)
    np.testing.assert_array_equal(a.uncertainty, b.uncertainty)
    # a pair's output does not depend on the other pairs of the batch
    single = m.predict(phi[3:4], psi[3:4])
    np.testing.assert_allclose(single.uncertainty, a.uncertainty[3:4], rtol=1e-6)
    # a head left in training mode (dropout on) is switched to eval mode for prediction
    m.head.train()
    np.testing.assert_array_equal(m.predict(phi, psi).uncertainty, a.uncertainty)
    assert not m.head.training


def test_input_validation_names_the_problem():
    m = _model()
    phi, psi = _inputs(4)
    with pytest.raises(ValueError, match="phi: expected shape"):
        m.predict(phi[:, :6], psi)
    with pytest.raises(ValueError, match="psi: expected shape"):
        m.predict(phi, psi[:3])
    bad = phi.copy()
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match="covisibility"):
        m.predict(bad, psi)


def test_failure_probability_is_the_platt_sigmoid():
    m = _model()
    u = np.array([-1.0, 0.0, 2.0])
    np.testing.assert_allclose(m.failure_probability(u), 1 / (1 + np.exp(-(1.5 * u - 2.0))))
    m.calibration = None
    with pytest.raises(ValueError, match="no calibration"):
        m.failure_probability(u)


def test_checkpoint_round_trip_is_bit_exact(tmp_path: Path):
    m = _model(3)
    path = save_checkpoint(m, tmp_path / "head.pt")
    back = load_checkpoint(path)
    for (k, v), (k2, v2) in zip(m.head.state_dict().items(), back.head.state_dict().items()):
        assert k == k2 and torch.equal(v, v2)
    np.testing.assert_array_equal(back.mean, m.mean)
    np.testing.assert_array_equal(back.std, m.std)
    assert back.model_id == m.model_id
    assert (back.backbone, back.teacher, back.seed, back.calibration) == ("classical-sift", "orbit", 3, m.calibration)
    phi, psi = _inputs()
    np.testing.assert_array_equal(back.predict(phi, psi).uncertainty, m.predict(phi, psi).uncertainty)


def test_gate_threshold_round_trip_default_and_range(tmp_path: Path):
    m = _model()
    m.gate_threshold = 0.4
    path = save_checkpoint(m, tmp_path / "head.pt")
    assert load_checkpoint(path).gate_threshold == 0.4
    payload = torch.load(path, weights_only=True)
    del payload["gate_threshold"]  # a file written before the threshold was stored
    torch.save(payload, tmp_path / "old.pt")
    assert load_checkpoint(tmp_path / "old.pt").gate_threshold == 0.5
    payload["gate_threshold"] = 1.5
    torch.save(payload, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match="gate threshold 1.5 outside"):
        load_checkpoint(tmp_path / "bad.pt")


def test_mismatched_feature_order_is_refused(tmp_path: Path):
    m = _model()
    m.feature_names = tuple(reversed(FEATURE_NAMES))
    path = save_checkpoint(m, tmp_path / "head.pt")
    with pytest.raises(CheckpointError, match="feature order"):
        load_checkpoint(path)
    assert load_checkpoint(path, feature_names=None).feature_names == tuple(reversed(FEATURE_NAMES))


def test_other_backbone_and_format_version_are_refused(tmp_path: Path):
    path = save_checkpoint(_model(), tmp_path / "head.pt")
    with pytest.raises(CheckpointError, match="backbone 'classical-sift', not 'vggt'"):
        load_checkpoint(path, backbone="vggt")
    payload = torch.load(path, weights_only=True)
    payload["format_version"] = CHECKPOINT_VERSION + 1
    torch.save(payload, tmp_path / "future.pt")
    with pytest.raises(CheckpointError, match="format version"):
        load_checkpoint(tmp_path / "future.pt")
    torch.save({"format": "something-else"}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a GeoCond head checkpoint"):
        load_checkpoint(tmp_path / "other.pt")


def test_corrupt_truncated_and_missing_files_fail_cleanly(tmp_path: Path):
    path = save_checkpoint(_model(), tmp_path / "head.pt")
    data = path.read_bytes()
    (tmp_path / "trunc.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="not a readable GeoCond checkpoint"):
        load_checkpoint(tmp_path / "trunc.pt")
    (tmp_path / "garbage.pt").write_bytes(b"\x00garbage" * 100)
    with pytest.raises(CheckpointError):
        load_checkpoint(tmp_path / "garbage.pt")
    with pytest.raises(FileNotFoundError, match="checkpoint not found"):
        load_checkpoint(tmp_path / "missing.pt")


def test_weights_of_another_architecture_are_refused(tmp_path: Path):
    path = save_checkpoint(_model(), tmp_path / "head.pt")
    payload = torch.load(path, weights_only=True)
    payload["config"]["hidden"] = 64
    torch.save(payload, tmp_path / "arch.pt")
    with pytest.raises(CheckpointError, match="do not fit"):
        load_checkpoint(tmp_path / "arch.pt")


def test_other_pose_encoding_is_refused(tmp_path: Path):
    path = save_checkpoint(_model(), tmp_path / "head.pt")
    payload = torch.load(path, weights_only=True)
    payload["psi_names"] = list(reversed(PSI_NAMES))
    torch.save(payload, tmp_path / "psi.pt")
    with pytest.raises(CheckpointError, match="pose encoding"):
        load_checkpoint(tmp_path / "psi.pt")


def test_eval_forward_is_the_module_forward_bit_for_bit():
    """predict's functional eval forward equals the modules' forward in eval mode exactly, on the
    shipped heads and a fresh one, for ordinary and saturated (clipped) inputs, any batch size."""
    import glob

    from geocond_core.learn.head import DEFAULT_MODEL, INPUT_CLIP

    models = [load_checkpoint(p) for p in sorted(glob.glob(str(DEFAULT_MODEL.parent / "*.pt")))]
    assert len(models) >= 4  # geocond_real, geocond_indoor, geocond_general, geocond_silent
    rng = np.random.default_rng(5)
    for m in [*models, _model(3)]:
        m.head.eval()
        for n, scale in ((1, 1.0), (10, 1.0), (257, 30.0), (10, 2 * INPUT_CLIP)):
            z = torch.from_numpy(np.clip(rng.normal(size=(n, 14)) * scale, -INPUT_CLIP, INPUT_CLIP).astype(np.float32))
            with torch.no_grad():
                ref = m.head(z)
            with torch.inference_mode():
                fast = m.head.forward_eval(z)
            for a, b in zip(ref, fast):
                assert a.shape == b.shape and torch.equal(a, b)
        phi, psi = _inputs(10, seed=9)
        out = m.predict(phi, psi)  # on one thread, whatever the process's setting (its docstring)
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            with torch.no_grad():
                u, g_logit, _ = m.head(m.inputs(phi, psi))
        finally:
            torch.set_num_threads(threads)
        np.testing.assert_array_equal(out.uncertainty, u.double().numpy())
        np.testing.assert_array_equal(out.gate, torch.sigmoid(g_logit).double().numpy())
