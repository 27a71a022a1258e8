"""pi3, DUSt3R / MASt3R, CUT3R and MapAnything adapters, pointmap intrinsics, and the registry.

Each model's output is synthesised from a rendered scene's ground truth *in that model's
convention* (camera-to-world poses, its quaternion order, its confidence activation), with the
encoders below written from the upstream documentation, independently of the adapters.
"""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from geocond_core.backbones import (
    BACKBONES,
    BackboneUnavailableError,
    ClassicalBackbone,
    dust3r_outputs_from_scene,
    focal_from_pointmap,
    intrinsics_from_pointmap,
    make_backbone,
    mast3r_outputs_from_scene,
    prediction_from_cut3r,
    prediction_from_dust3r,
    prediction_from_mapanything,
    prediction_from_pi3,
)
from geocond_core.backbones.feedforward import conf_from_expp1, conf_from_logits
from geocond_core.learn.features import FEATURE_NAMES, conditioning_features
from geocond_core.geometry import rotation_error_deg
from geocond_core.prediction import Prediction, PredictionError
from geocond_core.data.synth import render_scene

H, W, S = 48, 64, 4


@pytest.fixture(scope="module")
def scene():
    seq = render_scene("outdoor", S, "orbit", 2, width=W, height=H)
    assert (~seq.valid).any() and seq.valid.any()
    return seq


# --------------------------------------------------------------------------- test-side encoders
def c2w(T_cw: np.ndarray) -> np.ndarray:
    return np.linalg.inv(T_cw)


def cam_points(seq) -> np.ndarray:
    """Camera-frame points ``(S, H, W, 3)`` of the ground-truth depth (NaN where invalid)."""
    K = seq.K
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    d = np.where(seq.valid, seq.depth.astype(np.float64), np.nan)
    x = (u - K[:, 0, 2, None, None]) / K[:, 0, 0, None, None] * d
    y = (v - K[:, 1, 2, None, None]) / K[:, 1, 1, None, None] * d
    return np.stack([x, y, d], axis=-1)


def to_world(T_c2w: np.ndarray, X: np.ndarray) -> np.ndarray:
    return np.einsum("sij,shwj->shwi", T_c2w[:, :3, :3], X) + T_c2w[:, None, None, :3, 3]


def perturbed(T_cw: np.ndarray, deg: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = T_cw.copy()
    dR = Rotation.from_rotvec(np.radians(deg) * rng.normal(size=(len(T_cw), 3)) / np.sqrt(3)).as_matrix()
    out[:, :3, :3] = dR @ T_cw[:, :3, :3]
    out[:, :3, 3] += 0.05 * rng.normal(size=(len(T_cw), 3))
    return out


def sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def assert_matches_gt(pred: Prediction, seq, *, K=True, atol=1e-6):
    np.testing.assert_allclose(pred.extrinsics, seq.cam_from_world, atol=atol, rtol=0)
    if K:
        np.testing.assert_allclose(pred.intrinsics, seq.K, atol=atol * 10, rtol=0)
    np.testing.assert_array_equal(pred.valid, seq.valid)
    np.testing.assert_allclose(pred.depth[seq.valid], seq.depth[seq.valid], rtol=1e-6)
    assert not pred.lost.any()


def assert_features_run(pred: Prediction):
    _, phi = conditioning_features(pred)
    assert phi.shape == (pred.S * (pred.S - 1) // 2, len(FEATURE_NAMES)) and np.isfinite(phi).all()


# --------------------------------------------------------------------------- confidence maps
def test_confidence_normalisations_known_values():
    np.testing.assert_allclose(conf_from_expp1(np.array([1.0, 2.0, 5.0, np.inf, 0.9, np.nan])),
                               [0.0, 0.5, 0.8, 1.0, 0.0, 0.0], atol=1e-7)
    x = np.linspace(-8, 8, 33)
    np.testing.assert_allclose(conf_from_expp1(1.0 + np.exp(x)), sigmoid(x), atol=1e-7)  # same scale
    np.testing.assert_allclose(conf_from_logits(x), sigmoid(x), atol=1e-7)
    assert conf_from_logits(np.array([0.0]))[0] == 0.5


# --------------------------------------------------------------------------- pointmap intrinsics
def test_focal_from_pointmap_exact_and_robust(scene):
    X = cam_points(scene)
    K = intrinsics_from_pointmap(X, scene.valid, "centre", "l2")
    np.testing.assert_allclose(K, scene.K, atol=1e-9)
    np.testing.assert_allclose(intrinsics_from_pointmap(X, scene.valid, "centre", "weiszfeld"), scene.K, atol=1e-6)
    np.testing.assert_allclose(intrinsics_from_pointmap(X, scene.valid, "estimate"), scene.K, atol=1e-6)
    # 10 % gross outliers: the Weiszfeld (L1) fit stays close, plain least squares does not
    rng = np.random.default_rng(0)
    Xo = X.copy()
    out = rng.random((S, H, W)) < 0.1
    Xo[..., :2] = np.where(out[..., None], Xo[..., :2] * rng.uniform(1.5, 3.0, size=(S, H, W, 1)), Xo[..., :2])
    f_true = scene.K[:, 0, 0]
    err_l1 = np.abs(focal_from_pointmap(Xo, scene.valid, method="weiszfeld") / f_true - 1)
    err_l2 = np.abs(focal_from_pointmap(Xo, scene.valid, method="l2") / f_true - 1)
    assert (err_l1 < 0.02).all() and (err_l2 > 2 * err_l1).all()
    # a frame without usable pixels gets NaN (adapters mark it lost)
    empty = scene.valid.copy()
    empty[1] = False
    assert np.isnan(focal_from_pointmap(X, empty)[1]) and np.isfinite(focal_from_pointmap(X, empty)[[0, 2, 3]]).all()


# --------------------------------------------------------------------------- pi3
def pi3_outputs(seq, rng, *, to=np.asarray, batch=True):
    T = c2w(seq.cam_from_world)
    local = cam_points(seq)
    logits = rng.normal(size=(S, H, W, 1))
    b = (lambda a: a[None]) if batch else (lambda a: a)
    return {"camera_poses": to(b(T)), "local_points": to(b(local)), "points": to(b(to_world(T, local))),
            "conf": to(b(logits))}, logits[..., 0]


def test_pi3_roundtrip_exact(scene):
    out, logits = pi3_outputs(scene, np.random.default_rng(1))
    pred = prediction_from_pi3(out, frame_ids=[5, 6, 7, 8])
    assert_matches_gt(pred, scene)
    assert pred.L == 1 and pred.backbone == "pi3"
    np.testing.assert_allclose(pred.confidence, sigmoid(logits), atol=1e-6)
    np.testing.assert_allclose(prediction_from_pi3(out, principal_point="estimate").intrinsics, scene.K, atol=1e-5)
    # without local_points the camera-frame points come from the world points
    no_local = {k: v for k, v in out.items() if k != "local_points"}
    assert_matches_gt(prediction_from_pi3(no_local), scene)
    # batch axis optional
    unb, _ = pi3_outputs(scene, np.random.default_rng(1), batch=False)
    np.testing.assert_array_equal(prediction_from_pi3(unb).extrinsics, pred.extrinsics)
    assert_features_run(pred)


def test_pi3_poses_are_camera_to_world(scene):
    # known value: identity rotation, camera centre (1, 2, 3) -> extrinsic translation -(1, 2, 3)
    T = np.broadcast_to(np.eye(4), (2, 4, 4)).copy()
    T[1, :3, 3] = [1.0, 2.0, 3.0]
    pts = cam_points(scene)[:2]
    pred = prediction_from_pi3({"camera_poses": T, "local_points": pts})
    assert not pred.lost.any()
    np.testing.assert_allclose(pred.extrinsics[1, :3, 3], [-1.0, -2.0, -3.0])
    # world-to-camera poses fed as pi3 camera_poses (the flipped convention) are wrong
    out, _ = pi3_outputs(scene, np.random.default_rng(2))
    out["camera_poses"] = scene.cam_from_world[None]
    wrong = prediction_from_pi3(out)
    assert np.abs(wrong.extrinsics[:, :3, 3] - scene.cam_from_world[:, :3, 3]).max() > 0.1


@pytest.mark.parametrize("dtype,rot_tol,rel_tol", [(torch.float32, 1e-3, 1e-4), (torch.bfloat16, 1.5, 3e-2)])
def test_pi3_float32_bfloat16(scene, dtype, rot_tol, rel_tol):
    out, logits = pi3_outputs(scene, np.random.default_rng(3), to=lambda a: torch.as_tensor(a).to(dtype))
    pred = prediction_from_pi3(out)
    T = scene.cam_from_world
    assert rotation_error_deg(pred.extrinsics[:, :3, :3], T[:, :3, :3]).max() < rot_tol
    np.testing.assert_allclose(pred.intrinsics[:, 0, 0], scene.K[:, 0, 0], rtol=rel_tol)
    np.testing.assert_allclose(pred.depth[scene.valid], scene.depth[scene.valid], rtol=rel_tol)
    np.testing.assert_allclose(pred.confidence, sigmoid(logits), atol=10 * rel_tol)


def test_pi3_rejects_non_rotation(scene):
    out, _ = pi3_outputs(scene, np.random.default_rng(4))
    bad = np.array(out["camera_poses"])
    bad[0, 1, :3, :3] *= 1.5
    out["camera_poses"] = bad
    with pytest.raises(PredictionError, match=r"camera_poses\[frame 1\]"):
        prediction_from_pi3(out)


# --------------------------------------------------------------------------- DUSt3R / MASt3R
def dust3r_outputs(seq, rng, *, history=False):
    T = c2w(seq.cam_from_world)
    logits = rng.normal(size=(S, H, W))
    out = {"cam2world": [torch.as_tensor(t) for t in T],
           "focals": torch.as_tensor(seq.K[:, 0, 0:1]), "pp": torch.as_tensor(seq.K[:, :2, 2]),
           "depthmaps": [torch.as_tensor(np.where(v, d, 0.0)) for d, v in zip(seq.depth, seq.valid)],
           "conf": [torch.as_tensor(1.0 + np.exp(x)) for x in logits]}
    if history:
        out["cam2world_history"] = np.stack([c2w(perturbed(seq.cam_from_world, 8.0, 1)), T])
    return out, logits


def test_dust3r_roundtrip_exact(scene):
    out, logits = dust3r_outputs(scene, np.random.default_rng(5))
    pred = prediction_from_dust3r(out)
    assert_matches_gt(pred, scene)
    assert pred.L == 1 and pred.backbone == "dust3r"
    np.testing.assert_allclose(pred.confidence, sigmoid(logits), atol=1e-6)
    # principal point defaults to DUSt3R's (W/2, H/2) when only focals are given
    no_pp = {k: v for k, v in out.items() if k != "pp"}
    np.testing.assert_array_equal(prediction_from_dust3r(no_pp).intrinsics[:, :2, 2], [[W / 2, H / 2]] * S)
    assert_features_run(pred)


def test_dust3r_history_is_the_iteration_record(scene):
    out, _ = dust3r_outputs(scene, np.random.default_rng(6), history=True)
    pred = prediction_from_dust3r(out)
    assert pred.L == 2
    np.testing.assert_allclose(pred.iterations[0], perturbed(scene.cam_from_world, 8.0, 1), atol=1e-6)
    np.testing.assert_allclose(pred.extrinsics, scene.cam_from_world, atol=1e-6)
    out["cam2world_history"] = out["cam2world_history"][:1]  # last entry is not the final pose
    with pytest.raises(PredictionError, match="cam2world_history"):
        prediction_from_dust3r(out)


def test_dust3r_poses_are_camera_to_world(scene):
    out, _ = dust3r_outputs(scene, np.random.default_rng(7))
    out["cam2world"] = list(scene.cam_from_world)  # flipped convention
    wrong = prediction_from_dust3r(out)
    assert np.abs(wrong.extrinsics[:, :3, 3] - scene.cam_from_world[:, :3, 3]).max() > 0.1


def test_mast3r_flattened_dense_depth_and_scene_readers(scene):
    """MASt3R ``get_dense_pts3d`` gives flattened (H*W,) depth maps next to (H, W) confidences."""
    rng = np.random.default_rng(8)
    T = c2w(scene.cam_from_world)
    logits = rng.normal(size=(S, H, W))
    depth = np.where(scene.valid, scene.depth, 0.0)

    class SparseGAResult:  # the fields of mast3r.cloud_opt.sparse_ga.SparseGA that the reader uses
        intrinsics = [torch.as_tensor(k) for k in scene.K]

        def get_im_poses(self):
            return torch.as_tensor(T)

        def get_dense_pts3d(self, clean_depth=True, subsample=8):
            return None, [torch.as_tensor(d.ravel()) for d in depth], [torch.as_tensor(1 + np.exp(x)) for x in logits]

    pred = prediction_from_dust3r(mast3r_outputs_from_scene(SparseGAResult()), backbone="mast3r")
    assert_matches_gt(pred, scene)
    assert pred.backbone == "mast3r"
    np.testing.assert_allclose(pred.confidence, sigmoid(logits), atol=1e-6)

    class PointCloudOptimizerResult:  # the fields of dust3r's PointCloudOptimizer the reader uses
        im_conf = [torch.as_tensor(1 + np.exp(x)) for x in logits]

        def get_im_poses(self):
            return torch.as_tensor(T)

        def get_intrinsics(self):
            return torch.as_tensor(scene.K)

        def get_depthmaps(self):
            return [torch.as_tensor(d) for d in depth]

        def get_masks(self):
            return [c > 1.5 for c in self.im_conf]

    d = dust3r_outputs_from_scene(PointCloudOptimizerResult(), with_masks=True)
    pred = prediction_from_dust3r(d)
    np.testing.assert_allclose(pred.extrinsics, scene.cam_from_world, atol=1e-6)
    np.testing.assert_array_equal(pred.valid, scene.valid & (1 + np.exp(logits) > 1.5))


# --------------------------------------------------------------------------- CUT3R
def cut3r_outputs(seq, rng, *, order="wxyz", passes=1):
    """CUT3R ``inference`` outputs: ``camera_pose = [t_c2w, q_c2w (w, x, y, z)]`` per view."""
    preds = []
    for p in range(passes):
        T_cw = seq.cam_from_world if p == passes - 1 else perturbed(seq.cam_from_world, 10.0, p)
        T = c2w(T_cw)
        q = Rotation.from_matrix(T[:, :3, :3]).as_quat(scalar_first=(order == "wxyz"))
        q = q * rng.uniform(0.2, 5.0, size=(S, 1)) * rng.choice([-1.0, 1.0], size=(S, 1))
        enc = np.concatenate([T[:, :3, 3], q], axis=-1)
        local = cam_points(seq)
        logits = rng.normal(size=(S, H, W))
        for i in range(S):
            preds.append({"camera_pose": torch.as_tensor(enc[i:i + 1]),
                          "pts3d_in_self_view": torch.as_tensor(local[i:i + 1]),
                          "conf_self": torch.as_tensor(1.0 + np.exp(logits[i:i + 1]))})
    return {"pred": preds, "views": [{"reset": torch.tensor([False])} for _ in preds]}, logits


def test_cut3r_roundtrip_exact_and_revisit_iterations(scene):
    out, logits = cut3r_outputs(scene, np.random.default_rng(9))
    pred = prediction_from_cut3r(out)
    assert_matches_gt(pred, scene)
    assert pred.L == 1 and pred.backbone == "cut3r"
    np.testing.assert_allclose(pred.confidence, sigmoid(logits), atol=1e-6)
    assert_features_run(pred)
    two, logits2 = cut3r_outputs(scene, np.random.default_rng(10), passes=2)
    pred2 = prediction_from_cut3r(two["pred"], revisit=2)  # a plain list of per-view dicts works too
    assert pred2.L == 2
    np.testing.assert_allclose(pred2.iterations[0], perturbed(scene.cam_from_world, 10.0, 0), atol=1e-6)
    assert_matches_gt(pred2, scene)
    np.testing.assert_allclose(pred2.confidence, sigmoid(logits2), atol=1e-6)  # from the last pass
    with pytest.raises(PredictionError, match="revisit"):
        prediction_from_cut3r(two["pred"][:-1], revisit=2)


def test_cut3r_quaternion_is_scalar_first_and_pose_camera_to_world(scene):
    # known value: q = (cos 45, 0, 0, sin 45) is +90 deg about z for the camera-to-world rotation
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    pts = cam_points(scene)[:1]
    preds = [{"camera_pose": np.array([[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]]), "pts3d_in_self_view": pts},
             {"camera_pose": np.array([[1.0, 2.0, 3.0, c, 0.0, 0.0, s]]), "pts3d_in_self_view": pts}]
    pred = prediction_from_cut3r(preds)
    Rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(pred.extrinsics[1, :3, :3], Rz.T, atol=1e-12)
    np.testing.assert_allclose(pred.extrinsics[1, :3, 3], -Rz.T @ [1.0, 2.0, 3.0], atol=1e-12)
    # the same poses encoded scalar-last (VGGT's order) decode to wrong rotations
    wrong, _ = cut3r_outputs(scene, np.random.default_rng(11), order="xyzw")
    R = prediction_from_cut3r(wrong).extrinsics[:, :3, :3]
    assert (rotation_error_deg(R, scene.cam_from_world[:, :3, :3]) > 5.0).all()


def test_cut3r_rejects_state_resets(scene):
    out, _ = cut3r_outputs(scene, np.random.default_rng(12))
    out["views"][2]["reset"] = torch.tensor([True])
    with pytest.raises(PredictionError, match="reset"):
        prediction_from_cut3r(out)


# --------------------------------------------------------------------------- MapAnything
def mapanything_outputs(seq, rng, *, order="xyzw", keys=None):
    T = c2w(seq.cam_from_world)
    local = cam_points(seq)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)  # rays of every pixel, valid or not
    Kinv_rays = np.stack([(u - seq.K[:, 0, 2, None, None]) / seq.K[:, 0, 0, None, None],
                          (v - seq.K[:, 1, 2, None, None]) / seq.K[:, 1, 1, None, None],
                          np.ones((S, H, W))], axis=-1)
    rays = Kinv_rays / np.linalg.norm(Kinv_rays, axis=-1, keepdims=True)
    q = Rotation.from_matrix(T[:, :3, :3]).as_quat(scalar_first=(order == "wxyz")) * rng.uniform(0.5, 2.0, (S, 1))
    logits = rng.normal(size=(S, H, W))
    mask = seq.valid
    views = []
    for i in range(S):
        full = {"camera_poses": T[i:i + 1], "cam_trans": T[i:i + 1, :3, 3], "cam_quats": q[i:i + 1],
                "intrinsics": seq.K[i:i + 1], "depth_z": np.where(mask, seq.depth, 0.0)[i:i + 1, ..., None],
                "pts3d_cam": np.nan_to_num(local[i:i + 1]), "ray_directions": rays[i:i + 1],
                "conf": 1.0 + np.exp(logits[i:i + 1]), "mask": mask[i:i + 1, ..., None]}
        views.append({k: torch.as_tensor(v) for k, v in full.items() if keys is None or k in keys})
    return views, logits


def test_mapanything_roundtrip_exact(scene):
    views, logits = mapanything_outputs(scene, np.random.default_rng(13))
    pred = prediction_from_mapanything(views)
    assert_matches_gt(pred, scene)
    assert pred.L == 1 and pred.backbone == "mapanything"
    np.testing.assert_allclose(pred.confidence, sigmoid(logits), atol=1e-6)
    assert_features_run(pred)


def test_mapanything_from_quats_and_rays_only(scene):
    views, _ = mapanything_outputs(scene, np.random.default_rng(14),
                                   keys={"cam_trans", "cam_quats", "ray_directions", "depth_z", "mask"})
    pred = prediction_from_mapanything(views)
    assert_matches_gt(pred, scene, atol=1e-6)  # intrinsics regressed from the rays
    # scalar-first quaternions (CUT3R's order) fed as MapAnything cam_quats are wrong
    wrong, _ = mapanything_outputs(scene, np.random.default_rng(14), order="wxyz",
                                   keys={"cam_trans", "cam_quats", "intrinsics", "depth_z"})
    R = prediction_from_mapanything(wrong).extrinsics[:, :3, :3]
    assert (rotation_error_deg(R, scene.cam_from_world[:, :3, :3]) > 5.0).all()


def test_mapanything_poses_are_camera_to_world_and_mask_applies(scene):
    views, _ = mapanything_outputs(scene, np.random.default_rng(15), keys={"camera_poses", "intrinsics", "pts3d_cam"})
    for v, T in zip(views, scene.cam_from_world):
        v["camera_poses"] = torch.as_tensor(T[None])  # flipped convention
    wrong = prediction_from_mapanything(views)
    assert np.abs(wrong.extrinsics[:, :3, 3] - scene.cam_from_world[:, :3, 3]).max() > 0.1
    views, _ = mapanything_outputs(scene, np.random.default_rng(16))
    views[0]["mask"] = torch.zeros((1, H, W, 1), dtype=torch.bool)
    pred = prediction_from_mapanything(views)
    assert not pred.valid[0].any() and pred.valid[1:].sum() == scene.valid[1:].sum()
    assert prediction_from_mapanything(views, use_mask=False).valid[0].sum() == scene.valid[0].sum()


# --------------------------------------------------------------------------- registry
def test_registry_and_factory(tmp_path):
    assert set(BACKBONES) >= {"classical", "vggt", "pi3", "dust3r", "mast3r", "cut3r", "mapanything"}
    assert BACKBONES["pi3"].permutation_equivariant and BACKBONES["pi3"].teacher == "cycle"
    assert BACKBONES["vggt"].teacher == "orbit" and not BACKBONES["vggt"].permutation_equivariant
    assert isinstance(make_backbone(), ClassicalBackbone)
    assert isinstance(make_backbone("classical", max_keypoints=500), ClassicalBackbone)
    with pytest.raises(ValueError, match="takes no weights"):
        make_backbone("classical", weights="w.pt")
    with pytest.raises(ValueError, match="expected one of"):
        make_backbone("nope")
    for name in ("dust3r", "mast3r", "cut3r", "mapanything"):
        with pytest.raises(BackboneUnavailableError, match=f"adapter-only.*{BACKBONES[name].adapter.__name__}"):
            make_backbone(name)
    with pytest.raises(BackboneUnavailableError) as exc:
        make_backbone("pi3", weights=str(tmp_path / "model.safetensors"))
    assert "does not exist" in str(exc.value)
    if importlib.util.find_spec("pi3") is None:
        assert "`pi3` is not installed" in str(exc.value)
