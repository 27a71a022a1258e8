"""geocond_core.control.covariance: the xi convention against gtsam, error vectors, assembly, learning,
calibration, serialisation, loading beside a checkpoint; pair tables with and without the optional psi_gt column."""

from __future__ import annotations

import json

import gtsam
import numpy as np
import pytest
from scipy.stats import chi2

from geocond_core.control import covariance as C
from geocond_core.control import covariance_fit as F
from geocond_core.evaluation.covariance_consistency import covariance_consistency, covariance_nees
from geocond_core.learn.features import pose_encoding
from geocond_core.geometry import make_se3, so3_exp
from geocond_core.pairtable import PairTable, load_table, write_shard


def _se3_exp(xi: np.ndarray) -> np.ndarray:
    """SE(3) exponential of xi = (rho, phi) (ROS order) through gtsam (rotation first)."""
    return gtsam.Pose3.Expmap(np.concatenate([xi[3:], xi[:3]])).matrix()


def _random_pose(rng) -> np.ndarray:
    return make_se3(so3_exp(rng.normal(size=3)), rng.normal(size=3))


def test_xi_convention_matches_gtsam_between_factor():
    """BetweenFactorPose3(j, i, T_est) on world-from-camera poses has the error xi (gtsam order)."""
    rng = np.random.default_rng(0)
    T_est = _random_pose(rng)
    xi = np.array([0.02, -0.01, 0.03, 0.01, -0.02, 0.015])  # x y z rx ry rz
    T_true = T_est @ _se3_exp(xi)
    P_i = _random_pose(rng)                  # world-from-camera i
    P_j = P_i @ np.linalg.inv(T_true)        # so that P_j^-1 P_i = T_true = T_j inv(T_i)
    f = gtsam.BetweenFactorPose3(1, 0, gtsam.Pose3(T_est), gtsam.noiseModel.Unit.Create(6))
    vals = gtsam.Values()
    vals.insert(0, gtsam.Pose3(P_i))
    vals.insert(1, gtsam.Pose3(P_j))
    err = f.unwhitenedError(vals)
    np.testing.assert_allclose(err, xi[C.gtsam_permutation], atol=1e-9)
    # the permutation of a covariance: gtsam rows/cols are (rx ry rz x y z)
    cov = np.diag([1.0, 2, 3, 4, 5, 6])
    np.testing.assert_array_equal(np.diag(C.to_gtsam_order(cov)), [4, 5, 6, 1, 2, 3])
    np.testing.assert_array_equal(C.to_gtsam_order(cov.ravel()), C.to_gtsam_order(cov))


def test_error_vectors_recover_rotation_and_direction():
    rng = np.random.default_rng(1)
    T_est = np.stack([_random_pose(rng) for _ in range(20)])
    xi = rng.normal(scale=0.01, size=(20, 6))
    T_true = np.stack([T_est[k] @ _se3_exp(xi[k]) for k in range(20)])
    phi, delta = C.error_vectors(T_est, T_true)
    np.testing.assert_allclose(phi, xi[:, 3:], atol=1e-12)
    # direction: |delta| is the angle between the translations; first order: delta = B^T dt / |t|
    t_e, t_g = T_est[:, :3, 3], T_true[:, :3, 3]
    cosang = np.sum(t_e * t_g, 1) / np.linalg.norm(t_e, axis=1) / np.linalg.norm(t_g, axis=1)
    np.testing.assert_allclose(np.linalg.norm(delta, axis=1), np.arccos(np.clip(cosang, -1, 1)), atol=1e-9)
    # pose encodings (unit translations) give the same errors; zero error gives zeros
    phi2, delta2 = C.error_vectors(pose_encoding(T_est), pose_encoding(T_true))
    np.testing.assert_allclose(phi2, phi, atol=1e-9)
    np.testing.assert_allclose(delta2, delta, atol=1e-9)
    z_phi, z_delta = C.error_vectors(T_est, T_est)
    assert np.abs(z_phi).max() < 1e-7 and np.abs(z_delta).max() < 1e-7
    B = C.tangent_basis(t_e)
    d = t_e / np.linalg.norm(t_e, axis=1, keepdims=True)
    np.testing.assert_allclose(np.einsum("pk,pkc->pc", d, B), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.einsum("pkc,pkd->pcd", B, B), np.broadcast_to(np.eye(2), (20, 2, 2)), atol=1e-12)


def test_assembled_covariance_blocks_and_nees_paths_agree():
    rng = np.random.default_rng(2)
    T = np.stack([_random_pose(rng) for _ in range(30)])
    var = np.exp(rng.normal(size=(30, 5)) - 6)
    cov = C.assemble_covariance(var, T, scale_std=0.5)
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    np.testing.assert_allclose(np.diagonal(cov[:, 3:, 3:], axis1=1, axis2=2), var[:, :3])
    # along t (camera-i axes: R^T d) the translation variance is (scale_std |t|)^2
    t = T[:, :3, 3]
    d_i = np.einsum("pba,pb->pa", T[:, :3, :3], t / np.linalg.norm(t, axis=1, keepdims=True))
    along = np.einsum("pa,pab,pb->p", d_i, cov[:, :3, :3], d_i)
    np.testing.assert_allclose(along, 0.25 * np.sum(t * t, 1), rtol=1e-9)
    # NEES from the full 6x6 (as a consumer reads the message) equals NEES from the variances
    T_true = np.stack([T[k] @ _se3_exp(rng.normal(scale=0.01, size=6)) for k in range(30)])
    phi, delta = C.error_vectors(T, T_true)
    full = covariance_nees(T, T_true, cov)
    np.testing.assert_allclose(full["rotation"], C.nees(phi, var[:, :3]), rtol=1e-8)
    np.testing.assert_allclose(full["direction"], C.nees(delta, var[:, 3:]), rtol=1e-8)


def _cov_table(n_scenes: int = 24, per_scene: int = 40, seed: int = 0) -> PairTable:
    """Pairs whose rotation error std is 0.2 deg and direction error std grows as parallax falls
    (2 deg / parallax); scenes split 12 / 6 / 6."""
    rng = np.random.default_rng(seed)
    P = n_scenes * per_scene
    sc = np.repeat(np.arange(n_scenes), per_scene)
    par = np.exp(rng.uniform(np.log(0.3), np.log(20), P))
    phi = np.column_stack([par, rng.uniform(0.3, 0.9, P), par / 50, rng.uniform(2, 30, P), rng.uniform(0, 1, P),
                           rng.uniform(0, 5, P), -rng.uniform(0.5, 1, P)])
    T_gt = np.stack([make_se3(so3_exp(rng.normal(size=3) * 0.3), rng.normal(size=3)) for _ in range(P)])
    s_rot, s_dir = np.radians(0.2), np.radians(2.0) / par

    def perturb(scale: float) -> np.ndarray:
        out = []
        for k in range(P):
            R = T_gt[k, :3, :3] @ so3_exp(rng.normal(scale=s_rot * scale, size=3)).T
            t = T_gt[k, :3, 3] / np.linalg.norm(T_gt[k, :3, 3])
            B = C.tangent_basis(t)
            t = t + B @ rng.normal(scale=min(s_dir[k] * scale, 0.5), size=2)
            out.append(make_se3(R, t))
        return pose_encoding(np.stack(out))

    split = np.array(["train", "val", "test"])[np.digitize(sc, [n_scenes // 2, 3 * n_scenes // 4])]
    cols = {"scene": np.array([f"c-{i:03d}" for i in sc]), "family": np.array(["indoor"] * P), "split": split,
            "tuple_index": np.zeros(P, np.int64), "frame_i": np.zeros(P, np.int64), "frame_j": np.ones(P, np.int64),
            "phi": phi, "psi": perturb(1.0), "psi_ba": perturb(0.5), "psi_gt": pose_encoding(T_gt),
            "native": phi[:, 6], "inlier_ratio": np.ones(P), "err_ff": np.ones(P), "err_ba": np.ones(P),
            "rot_err_ff": np.ones(P), "trans_err_ff": np.ones(P), "orbit": np.ones(P), "cycle": np.ones(P),
            "gt_overlap": np.ones(P), "gt_parallax": par, "gt_rotation": np.ones(P), "lost": np.zeros(P, bool)}
    return PairTable(cols, {"name": "cov-test"})


@pytest.fixture(scope="module")
def head():
    from geocond_core.learn.head import load_checkpoint
    from geocond_core.cli.eval import DEFAULT_MODEL

    return load_checkpoint(DEFAULT_MODEL)


@pytest.fixture(scope="module")
def fitted(head):
    import torch

    torch.set_num_threads(1)
    t = _cov_table(n_scenes=20, per_scene=30)
    m = F.fit_covariance_model(t.split("train"), t.split("val"), head, rows="all", max_epochs=1000, lr=2e-2)
    return t, m


def test_learned_model_is_anisotropic_with_parallax_and_calibrated_on_held_out(fitted, head):
    t, m = fitted
    te = F.table_errors(t.split("test"), head)
    var = m.variances(t.split("test")["phi"], te["u"], te["g"], te["recommended_ba"].astype(float))
    par = t.split("test")["phi"][:, 0]
    lo, hi = par < 1.0, par > 8.0
    # direction variance grows as parallax falls (the generating law: std ~ 1 / parallax)
    assert np.median(var[lo, 3:]) > 10 * np.median(var[hi, 3:])
    # rotation variance does not depend on parallax in the data: within a factor 3
    assert np.median(var[lo, :3]) < 3 * np.median(var[hi, :3])
    res = covariance_consistency(t, head, m)
    for block in C.BLOCKS:
        r = res["test"]["all"][block]
        assert 1.0 < r["nees_median"] < 4.0, (block, r)
        assert 0.8 < r["coverage95"] <= 1.0, (block, r)
    # the curve: observed coverage rises with the nominal level
    assert np.all(np.diff(res["test"]["all"]["rotation"]["curve"]["coverage"]) >= 0)


def test_serialisation_round_trip_and_errors(fitted, head, tmp_path):
    t, m = fitted
    path = C.save_covariance_model(m, tmp_path / "x.cov.json")
    m2 = C.load_covariance_model(path, head.model_id)
    te = F.table_errors(t.split("val"), head)
    args = (t.split("val")["phi"], te["u"], te["g"], np.zeros(len(te["u"])))
    np.testing.assert_allclose(m2.variances(*args), m.variances(*args), rtol=1e-12)
    assert C.sidecar_path("/a/b/geocond_general.pt").name == "geocond_general.cov.json"
    with pytest.raises(C.CovarianceError, match="fitted on head"):
        C.load_covariance_model(path, "another-head")
    d = json.loads(path.read_text())
    for key, value, pattern in [("format", "x", "not a covariance model"), ("format_version", 99, "format_version"),
                                ("W1", [[1.0]], "W1 has shape"), ("scales", {"rotation": -1, "direction": 1}, "scales")]:
        bad = dict(d, **{key: value})
        (tmp_path / "bad.json").write_text(json.dumps(bad))
        with pytest.raises(C.CovarianceError, match=pattern):
            C.load_covariance_model(tmp_path / "bad.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(C.CovarianceError, match="corrupt JSON"):
        C.load_covariance_model(tmp_path / "bad.json")
    with pytest.raises(C.CovarianceError, match="no such"):
        C.load_covariance_model(tmp_path / "missing.json")


def test_calibration_scale_keeps_the_median_in_range():
    rng = np.random.default_rng(3)
    gauss = chi2.rvs(3, size=20000, random_state=rng) * 7.0
    assert F.calibration_scale(gauss, 3) == pytest.approx(7.0, rel=0.05)
    heavy = np.concatenate([gauss[:18000], gauss[18000:] * 1e4])  # 10 % gross failures
    c = F.calibration_scale(heavy, 3)
    assert 1.5 - 1e-9 <= np.median(heavy / c) <= 3.5 + 1e-9


def test_table_without_psi_gt_loads_and_is_refused_by_the_model(tmp_path, head):
    t = _cov_table(n_scenes=4, per_scene=5)
    (tmp_path / "meta.json").write_text("{}")
    for sc in t.scenes:
        rows = {k: v for k, v in t.select(t["scene"] == sc).columns.items()}
        if sc == t.scenes[0]:
            rows.pop("psi_gt")  # an old shard
        write_shard(tmp_path, sc, rows)
    mixed = load_table(tmp_path)
    assert len(mixed) == len(t) and "psi_gt" not in mixed.columns
    with pytest.raises(C.CovarianceError, match="psi_gt"):
        F.table_errors(mixed, head)
    write_shard(tmp_path, t.scenes[0], dict(t.select(t["scene"] == t.scenes[0]).columns))
    full = load_table(tmp_path)
    np.testing.assert_array_equal(full["psi_gt"], t["psi_gt"])
    with pytest.raises(ValueError, match="psi_gt"):
        PairTable(dict(t.columns, psi_gt=np.zeros((len(t), 3))), {})


# --------------------------------------------------------------------------- bundle adjustment's own covariance
def test_model_uses_ba_variances_for_refined_edges_and_keeps_them_on_disk(fitted, head, tmp_path):
    from dataclasses import replace

    t, m = fitted
    val = t.split("val")
    te = F.table_errors(val, head)
    P = len(val)
    rng = np.random.default_rng(2)
    # BA's unit-noise variances, and errors drawn from 4 x them: the fitted pixel variance is about 4
    ba = np.exp(rng.uniform(np.log(1e-8), np.log(1e-4), (P, 5)))
    err = rng.normal(size=(P, 5)) * np.sqrt(4.0 * ba)
    te = dict(te, ba_var=ba, e_ba=err, trusted=np.ones(P, bool), recommended_ba=np.ones(P, bool))
    scales = F.fit_ba_scales(te)
    for s in scales.values():
        assert 3.0 < s < 5.5
    mb = replace(m, ba_scales=scales)
    refined = (np.arange(P) % 2).astype(float)
    ba_some = ba.copy()
    ba_some[::4] = np.nan  # refined rows without BA variances fall back to the learned model
    args = (val["phi"], te["u"], te["g"], refined)
    v = mb.variances(*args, ba=ba_some)
    use = mb.uses_ba(ba_some, refined)
    assert use.sum() == np.sum((refined > 0.5) & np.isfinite(ba_some).all(1)) > 0
    np.testing.assert_allclose(v[use, :3], ba_some[use, :3] * scales["rotation"])
    np.testing.assert_allclose(v[use, 3:], ba_some[use, 3:] * scales["direction"])
    np.testing.assert_array_equal(v[~use], m.variances(*args)[~use])
    np.testing.assert_array_equal(m.variances(*args, ba=ba_some), m.variances(*args))  # no ba_scales: no BA
    path = C.save_covariance_model(mb, tmp_path / "b.cov.json")
    mb2 = C.load_covariance_model(path, head.model_id)
    assert mb2.ba_scales == scales
    np.testing.assert_allclose(mb2.variances(*args, ba=ba_some), v, rtol=1e-12)
    d = json.loads(path.read_text())
    (tmp_path / "bad.json").write_text(json.dumps(dict(d, ba_scales={"rotation": 0.0, "direction": 1.0})))
    with pytest.raises(C.CovarianceError, match="ba_scales"):
        C.load_covariance_model(tmp_path / "bad.json")
    with pytest.raises(C.CovarianceError, match="ba: expected"):
        mb.variances(*args, ba=ba[:3])


def test_the_ba_source_names_the_variances_a_model_publishes_and_the_table_column_it_reads(fitted, head, tmp_path):
    """``ba_source`` is stored and read back (files without it: ``"hessian"``), an unknown one is refused,
    :func:`uses_ba_covariance` tells the caller which variances to ask BA for, and :func:`table_errors`
    reads that source's column."""
    from dataclasses import replace

    t, m = fitted
    assert C.uses_ba_covariance(None) is None and C.uses_ba_covariance(m) is None  # no ba_scales: none
    mh = replace(m, ba_scales={"rotation": 2.0, "direction": 3.0}, ba_source="hessian")
    mhs = replace(mh, ba_source="half_sample")
    assert C.uses_ba_covariance(mh) == "hessian" and C.uses_ba_covariance(mhs) == "half_sample"
    path = C.save_covariance_model(mhs, tmp_path / "hs.cov.json")
    assert C.load_covariance_model(path).ba_source == "half_sample"
    d = json.loads(path.read_text())
    del d["ba_source"]
    (tmp_path / "old.json").write_text(json.dumps(d))
    assert C.load_covariance_model(tmp_path / "old.json").ba_source == "hessian"
    (tmp_path / "bad.json").write_text(json.dumps(dict(d, ba_source="jackknife")))
    with pytest.raises(C.CovarianceError, match="ba_source 'jackknife'"):
        C.load_covariance_model(tmp_path / "bad.json")
    val = t.split("val")
    hs = np.full((len(val), 5), 1e-6)
    cols = dict(val.columns, ba_var=np.full((len(val), 5), 1e-4), ba_hs_var=hs)
    tv = type(val)(cols, val.meta)
    np.testing.assert_array_equal(F.table_errors(tv, head, ba_source="half_sample")["ba_var"], hs)
    np.testing.assert_array_equal(F.table_errors(tv, head)["ba_var"], cols["ba_var"])
    assert np.isnan(F.table_errors(val, head, ba_source="half_sample")["ba_var"]).all()  # no column: NaN
    with pytest.raises(C.CovarianceError, match="ba_source"):
        F.table_errors(val, head, ba_source="jackknife")
    # a model's variances come from the column of its own source; another source's are refused
    te, e, v, uses = F.published_variances(tv, head, mhs)
    assert te["ba_source"] == "half_sample" and uses.any()
    np.testing.assert_array_equal(v[uses], hs[uses] * np.repeat([[2.0, 3.0]], [3, 2], axis=1)[0])
    with pytest.raises(C.CovarianceError, match="'hessian' BA variances"):
        F.recommended_variances(F.table_errors(tv, head), mhs)
    # a REFINE row whose BA failed recommends the feed-forward pose, as the predictor publishes it
    te = F.table_errors(tv, head, ba_source="half_sample")
    assert te["refined"].all() and te["recommended_ba"].any()  # no refined column: every row refined
    failed = np.zeros(len(val), bool)
    failed[np.flatnonzero(te["recommended_ba"])[:2]] = True
    tf = type(val)(dict(cols, refined=~failed), val.meta)
    te2, e2, v2, uses2 = F.published_variances(tf, head, mhs)
    assert not te2["recommended_ba"][failed].any() and not uses2[failed].any()
    np.testing.assert_array_equal(e2[failed], te2["e_ff"][failed])
    np.testing.assert_array_equal(te2["recommended_ba"][~failed], te["recommended_ba"][~failed])


def test_load_head_and_covariance_reads_the_file_beside_the_checkpoint_and_checks_its_head():
    from pathlib import Path

    models = Path(C.__file__).resolve().parents[1] / "models"
    head, model = C.load_head_and_covariance(models / "geocond_general.pt")
    assert model.head_model_id == head.model_id and model.ba_scales is not None
    with pytest.raises(C.CovarianceError, match="not on the loaded head"):
        C.load_head_and_covariance(models / "geocond_general.pt", models / "geocond_indoor.cov.json")
    with pytest.raises(C.CovarianceError, match="no such covariance model file"):
        C.load_head_and_covariance(models / "geocond_general.pt", models / "missing.cov.json")


def test_pairs_whose_ground_truth_centres_coincide_have_no_direction(fitted, head):
    """gt_parallax below UNDEFINED_DIRECTION_PARALLAX_DEG (a pure rotation, up to round-off): direction errors
    NaN in table_errors, left out of the direction block's calibration and of the fit's loss; rotations
    kept; a model fitted with such rows is the same shape and finite."""
    import torch

    from geocond_core.evaluation.covariance_consistency import consistency

    torch.set_num_threads(1)
    t, model = fitted
    gp = np.array(t["gt_parallax"], np.float64)
    pure = np.random.default_rng(0).random(len(t)) < 0.1
    gp[pure] = 1e-15
    tp = type(t)(dict(t.columns, gt_parallax=gp), t.meta)
    te, te0 = F.table_errors(tp, head), F.table_errors(t, head)
    assert np.isnan(te["e_ff"][pure, 3:]).all() and np.isnan(te["e_ba"][pure, 3:]).all()
    np.testing.assert_array_equal(te["e_ff"][:, :3], te0["e_ff"][:, :3])
    np.testing.assert_array_equal(te["e_ff"][~pure], te0["e_ff"][~pure])
    np.testing.assert_array_equal(te["direction_defined"], ~pure)
    e, v, _ = F.recommended_variances(te, model)
    c = consistency(e, v)
    assert c["rotation"]["n"] == len(t) and c["direction"]["n"] == int((~pure).sum())
    assert np.isfinite(c["direction"]["nees_median"]) and np.isfinite(c["direction"]["coverage95"])
    # the ones left out change the direction figures as if they were not there
    c0 = consistency(e[~pure], v[~pure])
    assert c["direction"]["nees_median"] == c0["direction"]["nees_median"]
    assert c["rotation"]["nees_median"] == consistency(e, v)["rotation"]["nees_median"]
    m = F.fit_covariance_model(tp.split("train"), tp.split("val"), head, rows="all", max_epochs=200, lr=2e-2)
    x = C.model_inputs(t["phi"][:5], te["u"][:5], te["g"][:5], 0.0)
    assert np.isfinite(m.input_variances(x)).all() and all(np.isfinite(s) for s in m.scales.values())
