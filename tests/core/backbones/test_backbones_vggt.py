"""VGGT adapter and runner: outputs synthesised from rendered ground truth in VGGT's convention.

The forward encoder below is written from VGGT's documented convention (``vggt/utils/pose_enc.py``
``extri_intri_to_pose_encoding``; quaternions scalar-last from SciPy), independently of the
adapter's decoder.
"""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from geocond_core.backbones import BackboneUnavailableError, VGGTRunner, make_backbone
from geocond_core.backbones.vggt import preprocess_images, prediction_from_vggt
from geocond_core.learn.features import FEATURE_NAMES, conditioning_features
from geocond_core.geometry import camera_centers, rotation_error_deg
from geocond_core.prediction import PredictionError
from geocond_core.data.synth import render_scene
from geocond_core.learn.teachers import orbit_variance

H, W, S = 48, 64, 4


@pytest.fixture(scope="module")
def scene():
    seq = render_scene("outdoor", S, "orbit", 1, width=W, height=H)
    assert (~seq.valid).any() and seq.valid.any()  # sky pixels: the valid mask matters
    return seq


def encode_vggt(T_cw: np.ndarray, K: np.ndarray, hw: tuple[int, int], rng: np.random.Generator,
                order: str = "xyzw") -> np.ndarray:
    """VGGT ``absT_quaR_FoV`` encoding ``(S, 9)`` of camera-from-world poses and intrinsics, with an
    arbitrary positive scale and sign on each quaternion (the network does not normalise)."""
    q = Rotation.from_matrix(T_cw[:, :3, :3]).as_quat(scalar_first=(order == "wxyz"))
    q = q * rng.uniform(0.3, 4.0, size=(len(q), 1)) * rng.choice([-1.0, 1.0], size=(len(q), 1))
    h, w = hw
    fov_h = 2.0 * np.arctan((h / 2.0) / K[:, 1, 1])
    fov_w = 2.0 * np.arctan((w / 2.0) / K[:, 0, 0])
    return np.concatenate([T_cw[:, :3, 3], q, fov_h[:, None], fov_w[:, None]], axis=-1)


def perturbed(T_cw: np.ndarray, deg: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = T_cw.copy()
    dR = Rotation.from_rotvec(np.radians(deg) * rng.normal(size=(len(T_cw), 3)) / np.sqrt(3)).as_matrix()
    out[:, :3, :3] = dR @ T_cw[:, :3, :3]
    out[:, :3, 3] += 0.05 * rng.normal(size=(len(T_cw), 3))
    return out


def make_outputs(seq, rng, *, batch=True, n_iter=4, to=np.asarray, order="xyzw"):
    """A VGGT forward dict: iterations 0..n-2 perturbed, the last one the ground truth."""
    T = seq.cam_from_world
    iters = [perturbed(T, 6.0 * (n_iter - 1 - k), seed=k) for k in range(n_iter - 1)] + [T]
    encs = [encode_vggt(Tk, seq.K, (H, W), rng, order) for Tk in iters]
    logits = rng.normal(size=(S, H, W))
    depth = np.where(seq.valid, seq.depth, 0.0)[..., None]  # VGGT: [S, H, W, 1]
    b = (lambda a: a[None]) if batch else (lambda a: a)
    out = {
        "pose_enc_list": [to(b(e)) for e in encs],
        "pose_enc": to(b(encs[-1])),
        "depth": to(b(depth)),
        "depth_conf": to(b(1.0 + np.exp(logits))),
    }
    return out, iters, logits


def test_roundtrip_exact_float64(scene):
    rng = np.random.default_rng(0)
    out, iters, logits = make_outputs(scene, rng)
    pred = prediction_from_vggt(out, frame_ids=[10, 11, 12, 13])
    assert pred.L == 4 and pred.S == S and (pred.H, pred.W) == (H, W)
    np.testing.assert_array_equal(pred.frame_ids, [10, 11, 12, 13])
    np.testing.assert_allclose(pred.extrinsics, scene.cam_from_world, atol=1e-6, rtol=0)
    for k in range(4):
        np.testing.assert_allclose(pred.iterations[k], iters[k], atol=1e-6, rtol=0)
    # focal lengths from the FoVs; principal point at VGGT's (W/2, H/2)
    np.testing.assert_allclose(pred.intrinsics[:, 0, 0], scene.K[:, 0, 0], rtol=1e-9)
    np.testing.assert_allclose(pred.intrinsics[:, 1, 1], scene.K[:, 1, 1], rtol=1e-9)
    np.testing.assert_array_equal(pred.intrinsics[:, 0, 2], W / 2.0)
    np.testing.assert_array_equal(pred.intrinsics[:, 1, 2], H / 2.0)
    pc = prediction_from_vggt(out, principal_point="pixel_centre")
    np.testing.assert_allclose(pc.intrinsics, scene.K, atol=1e-6, rtol=0)
    np.testing.assert_array_equal(pred.valid, scene.valid)
    np.testing.assert_allclose(pred.depth[scene.valid], scene.depth[scene.valid], rtol=1e-6)
    np.testing.assert_allclose(pred.confidence, 1.0 / (1.0 + np.exp(-logits)), atol=1e-6)
    assert not pred.lost.any() and pred.backbone == "vggt"


def test_batch_axis_optional_and_batch_index(scene):
    rng = np.random.default_rng(1)
    out_b, _, _ = make_outputs(scene, np.random.default_rng(1), batch=True)
    out_u, _, _ = make_outputs(scene, np.random.default_rng(1), batch=False)
    pb, pu = prediction_from_vggt(out_b), prediction_from_vggt(out_u)
    for f in ("extrinsics", "intrinsics", "depth", "confidence", "valid", "iterations"):
        np.testing.assert_array_equal(getattr(pb, f), getattr(pu, f))
    # a batch of two different tuples: batch_index picks one, omitting it is an error
    other, _, _ = make_outputs(scene, rng, batch=False, n_iter=4)
    other["pose_enc_list"][-1] = other["pose_enc"] = encode_vggt(perturbed(scene.cam_from_world, 20.0, 9),
                                                                 scene.K, (H, W), rng)
    two = {k: ([np.stack([a, b]) for a, b in zip(out_u[k], other[k])] if isinstance(out_u[k], list)
               else np.stack([out_u[k], other[k]])) for k in out_u}
    np.testing.assert_allclose(prediction_from_vggt(two, batch_index=0).extrinsics, scene.cam_from_world, atol=1e-6)
    assert np.abs(prediction_from_vggt(two, batch_index=1).extrinsics - scene.cam_from_world).max() > 0.05
    with pytest.raises(PredictionError, match="batch_index"):
        prediction_from_vggt(two)


def test_unnormalised_quaternion_is_normalised(scene):
    rng = np.random.default_rng(2)
    T = scene.cam_from_world
    enc = encode_vggt(T, scene.K, (H, W), rng)
    enc[:, 3:7] *= np.array([[0.01], [3.0], [-17.0], [250.0]])  # wildly different norms and signs
    out = {"pose_enc": enc, "depth": scene.depth[..., None]}
    pred = prediction_from_vggt(out)
    np.testing.assert_allclose(pred.extrinsics, T, atol=1e-6, rtol=0)
    # the unit-quaternion formula applied without normalising is not even a rotation
    x, y, z, w = enc[2, 3:7]
    R_naive = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    assert np.linalg.norm(R_naive.T @ R_naive - np.eye(3)) > 1.0


def test_quaternion_order_xyzw_known_value_and_flip(scene):
    s = np.sin(np.pi / 4)
    enc = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0],  # identity
                    [0.0, 0.0, 0.0, 0.0, 0.0, s, s, 1.0, 1.0]])     # 90 deg about +z, xyzw
    pred = prediction_from_vggt({"pose_enc": enc, "depth": np.ones((2, H, W, 1))})
    np.testing.assert_allclose(pred.extrinsics[1, :3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    # the same rotations encoded scalar-first (wrong for VGGT) decode to different rotations
    rng = np.random.default_rng(3)
    T = scene.cam_from_world
    wrong = prediction_from_vggt({"pose_enc": encode_vggt(T, scene.K, (H, W), rng, order="wxyz"),
                                  "depth": scene.depth[..., None]})
    assert (rotation_error_deg(wrong.extrinsics[:, :3, :3], T[:, :3, :3]) > 5.0).all()


def test_extrinsics_are_camera_from_world(scene):
    # identity rotation, t = (1, 2, 3): x_cam = x_world + t, so the camera sits at -t
    enc = np.array([[0.0, 0.0, 0.0, 0, 0, 0, 1.0, 1.0, 1.0], [1.0, 2.0, 3.0, 0, 0, 0, 1.0, 1.0, 1.0]])
    pred = prediction_from_vggt({"pose_enc": enc, "depth": np.ones((2, H, W, 1))})
    np.testing.assert_allclose(pred.extrinsics[1, :3, 3], [1.0, 2.0, 3.0])
    np.testing.assert_allclose(camera_centers(pred.extrinsics)[1], [-1.0, -2.0, -3.0])
    # encoding camera-to-world poses instead (wrong for VGGT) does not give the ground truth
    rng = np.random.default_rng(4)
    T = scene.cam_from_world
    wrong = prediction_from_vggt({"pose_enc": encode_vggt(np.linalg.inv(T), scene.K, (H, W), rng),
                                  "depth": scene.depth[..., None]})
    assert np.abs(wrong.extrinsics[:, :3, 3] - T[:, :3, 3]).max() > 0.1


def test_fov_to_focal_known_values_and_swap(scene):
    enc = np.array([[0, 0, 0, 0, 0, 0, 1.0, np.radians(60.0), np.radians(90.0)]] * 2)
    K = prediction_from_vggt({"pose_enc": enc, "depth": np.ones((2, H, W, 1))}).intrinsics
    np.testing.assert_allclose(K[:, 0, 0], W / 2.0, rtol=1e-12)  # fov_w = 90 deg -> fx = W/2
    np.testing.assert_allclose(K[:, 1, 1], (H / 2.0) * np.sqrt(3.0), rtol=1e-12)  # fov_h = 60 deg
    # swapping fov_h and fov_w (easy to get wrong for H != W) breaks the intrinsics
    rng = np.random.default_rng(5)
    enc = encode_vggt(scene.cam_from_world, scene.K, (H, W), rng)
    enc[:, [7, 8]] = enc[:, [8, 7]]
    Kw = prediction_from_vggt({"pose_enc": enc, "depth": scene.depth[..., None]}).intrinsics
    assert (np.abs(Kw[:, 0, 0] / scene.K[:, 0, 0] - 1.0) > 0.05).all()


def test_image_size_rescales_focal_to_depth_grid(scene):
    rng = np.random.default_rng(6)
    K2 = scene.K.copy()
    K2[:, :2, :] *= 2.0  # the same camera at twice the resolution: identical FoVs
    enc = encode_vggt(scene.cam_from_world, K2, (2 * H, 2 * W), rng)
    pred = prediction_from_vggt({"pose_enc": enc, "depth": scene.depth[..., None]}, image_size=(2 * H, 2 * W),
                                principal_point="pixel_centre")
    np.testing.assert_allclose(pred.intrinsics, scene.K, atol=1e-6)


@pytest.mark.parametrize("dtype,rot_tol_deg,rel_tol", [(torch.float32, 1e-3, 1e-5), (torch.bfloat16, 1.5, 2e-2)])
def test_torch_float32_and_bfloat16(scene, dtype, rot_tol_deg, rel_tol):
    out, _, logits = make_outputs(scene, np.random.default_rng(7),
                                  to=lambda a: torch.as_tensor(np.asarray(a)).to(dtype))
    pred = prediction_from_vggt(out)
    T = scene.cam_from_world
    assert rotation_error_deg(pred.extrinsics[:, :3, :3], T[:, :3, :3]).max() < rot_tol_deg
    np.testing.assert_allclose(pred.extrinsics[:, :3, 3], T[:, :3, 3], atol=10 * rel_tol, rtol=0)
    np.testing.assert_allclose(pred.intrinsics[:, 0, 0], scene.K[:, 0, 0], rtol=rel_tol)
    np.testing.assert_allclose(pred.depth[scene.valid], scene.depth[scene.valid], rtol=rel_tol)
    np.testing.assert_allclose(pred.confidence, 1.0 / (1.0 + np.exp(-logits)), atol=50 * rel_tol)


def test_world_points_fallback(scene):
    rng = np.random.default_rng(8)
    T, K = scene.cam_from_world, scene.K
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    d = np.where(scene.valid, scene.depth, np.nan)
    Xc = np.stack([(u - K[:, 0, 2, None, None]) / K[:, 0, 0, None, None] * d,
                   (v - K[:, 1, 2, None, None]) / K[:, 1, 1, None, None] * d, d], axis=-1)
    Xw = np.einsum("sji,shwj->shwi", T[:, :3, :3], Xc - T[:, None, None, :3, 3])  # R^T (x - t)
    logits = rng.normal(size=(S, H, W))
    pred = prediction_from_vggt({"pose_enc": encode_vggt(T, K, (H, W), rng), "world_points": Xw,
                                 "world_points_conf": 1.0 + np.exp(logits)})
    np.testing.assert_array_equal(pred.valid, scene.valid)
    np.testing.assert_allclose(pred.depth[scene.valid], scene.depth[scene.valid], rtol=1e-6)
    np.testing.assert_allclose(pred.confidence, 1.0 / (1.0 + np.exp(-logits)), atol=1e-6)


def test_pose_enc_only_and_inconsistent_last(scene):
    out, _, _ = make_outputs(scene, np.random.default_rng(9))
    only = prediction_from_vggt({"pose_enc": out["pose_enc"], "depth": out["depth"]})
    assert only.L == 1
    np.testing.assert_allclose(only.extrinsics, scene.cam_from_world, atol=1e-6)
    out["pose_enc"] = out["pose_enc_list"][0]
    with pytest.raises(PredictionError, match="pose_enc_list"):
        prediction_from_vggt(out)


def test_lost_frames_and_missing_fields(scene):
    out, _, _ = make_outputs(scene, np.random.default_rng(10), batch=False)
    for e in out["pose_enc_list"]:
        e[2, 3:7] = np.nan  # frame 2: no pose in any iteration
    out["pose_enc_list"][-1][3, 8] = 0.0  # frame 3: degenerate last FoV
    out["pose_enc"] = out["pose_enc_list"][-1]
    pred = prediction_from_vggt(out)
    np.testing.assert_array_equal(pred.lost, [False, False, True, True])
    assert not pred.valid[2:].any() and pred.confidence[2:].max() == 0.0
    np.testing.assert_array_equal(pred.iterations[:, 2], np.broadcast_to(np.eye(4), (4, 4, 4)))
    np.testing.assert_allclose(pred.extrinsics[:2], scene.cam_from_world[:2], atol=1e-6)
    with pytest.raises(PredictionError, match="pose_enc"):
        prediction_from_vggt({"depth": out["depth"]})
    with pytest.raises(PredictionError, match="depth"):
        prediction_from_vggt({"pose_enc": out["pose_enc"]})
    with pytest.raises(PredictionError, match="depth_conf"):
        prediction_from_vggt({"pose_enc": out["pose_enc"], "depth": out["depth"], "depth_conf": np.ones((S, 2, 2))})


def test_features_run_on_vggt_prediction(scene):
    out, _, _ = make_outputs(scene, np.random.default_rng(11))
    pairs, phi = conditioning_features(prediction_from_vggt(out))
    assert phi.shape == (S * (S - 1) // 2, len(FEATURE_NAMES)) and np.isfinite(phi).all()
    col = {n: k for k, n in enumerate(FEATURE_NAMES)}
    assert (phi[:, col["head_corr_rot"]] > 0).all()  # first vs last iteration differ
    assert (phi[:, col["covisibility"]] > 0.3).all()  # exact depth and poses are consistent


def test_preprocess_images_crop_and_pad_known_shapes():
    rgb = np.full((48, 64, 3), (10, 128, 250), np.uint8)
    x, m = preprocess_images([rgb, rgb], mode="crop")  # 518 wide, round(48 * 518 / 64 / 14) * 14 = 392
    assert x.shape == (2, 3, 392, 518) and x.dtype == np.float32 and m.all()
    np.testing.assert_allclose(x[0, :, 200, 300], np.array([10, 128, 250]) / 255.0, atol=1e-6)
    portrait = np.zeros((64, 48, 3), np.uint8)
    xc, mc = preprocess_images([portrait] * 2, mode="crop")  # height 686 -> centre crop to 518
    assert xc.shape == (2, 3, 518, 518) and mc.all()
    xp, mp = preprocess_images([portrait] * 2, mode="pad")  # height 518, width 392, white padding
    assert xp.shape == (2, 3, 518, 518)
    left = (518 - 392) // 2
    assert mp[0, :, left:left + 392].all() and not mp[0, :, :left].any() and not mp[0, :, left + 392:].any()
    assert (xp[0, :, :, :left] == 1.0).all() and (xp[0, :, :, left:left + 392] == 0.0).all()
    with pytest.raises(ValueError, match="images"):
        preprocess_images([rgb])


def test_runner_without_package_or_weights_is_a_clear_error(tmp_path):
    has_vggt = importlib.util.find_spec("vggt") is not None
    missing = tmp_path / "model.pt"
    with pytest.raises(BackboneUnavailableError) as exc:
        VGGTRunner(missing)
    msg = str(exc.value)
    assert str(missing) in msg and "Nothing is downloaded" in msg
    if not has_vggt:
        assert "`vggt` is not installed" in msg
    with pytest.raises(BackboneUnavailableError, match="no weights path"):
        make_backbone("vggt")
    if not has_vggt:  # an existing weights file still needs the package
        missing.write_bytes(b"")
        with pytest.raises(BackboneUnavailableError, match="`vggt` is not installed") as exc:
            make_backbone("vggt", weights=str(missing))
        assert "does not exist" not in str(exc.value)


class _TinyVGGT(torch.nn.Module):
    """A stand-in network with VGGT's input/output format (not VGGT's weights): per frame, the
    translation is a function of the frame's own pixels only, so it is permutation-equivariant."""

    def __init__(self) -> None:
        super().__init__()
        self.scale = torch.nn.Parameter(torch.ones(1))

    def forward(self, images: torch.Tensor) -> dict:
        B, S_, _, h, w = images.shape
        m = images.mean(dim=(2, 3, 4))  # (B, S)
        t = torch.stack([m, m * m, 1.0 + m], dim=-1) * self.scale
        q = torch.tensor([0.0, 0.0, 0.0, 2.0]).expand(B, S_, 4)
        fov = torch.tensor([1.0, 1.2]).expand(B, S_, 2)
        enc = torch.cat([t, q, fov], dim=-1)
        first = enc + torch.tensor([0.1, 0, 0, 0, 0, 0, 0, 0, 0])
        depth = (1.0 + m)[..., None, None, None].expand(B, S_, h, w, 1)
        return {"pose_enc_list": [first, enc], "pose_enc": enc, "depth": depth,
                "depth_conf": torch.full((B, S_, h, w), 2.0)}


class _TinyRunner(VGGTRunner):
    package = "torch"  # the stand-in needs only torch

    def _build_model(self):
        model = _TinyVGGT()
        model.load_state_dict(self._load_state_dict(), strict=True)
        return model.eval()


def test_runner_plumbing_checkpoint_preprocess_adapter_and_orbit_teacher(tmp_path, scene):
    net = _TinyVGGT()
    with torch.no_grad():
        net.scale.fill_(2.0)
    torch.save(net.state_dict(), tmp_path / "model.pt")
    runner = _TinyRunner(tmp_path, num_permutations=3)  # a directory holding model.pt
    assert float(runner.model.scale.detach()) == 2.0 and runner.backbone_id == f"vggt:{tmp_path.name}"
    images = list(scene.images)
    pred = runner(images, scene.K, frame_ids=[3, 1, 4, 2])
    assert (pred.H, pred.W) == (392, 518) and pred.L == 2 and pred.valid.all()
    np.testing.assert_array_equal(pred.frame_ids, [3, 1, 4, 2])
    x, _ = preprocess_images(images)
    np.testing.assert_allclose(pred.extrinsics[:, 0, 3], 2.0 * x.mean(axis=(1, 2, 3)), rtol=1e-5)
    np.testing.assert_allclose(pred.intrinsics[:, 0, 0], 259.0 / np.tan(0.6), rtol=1e-5)
    np.testing.assert_allclose(pred.confidence, 0.5, atol=1e-6)  # depth_conf 2 -> 1 - 1/2
    orbit = orbit_variance(runner, images, scene.K, [3, 1, 4, 2], num_permutations=runner.num_permutations,
                           seed=runner.seed)
    assert orbit.extrinsics.shape == (3, S, 4, 4) and len({tuple(p) for p in orbit.permutations}) == 3
    np.testing.assert_allclose(orbit.u, 0.0, atol=1e-3)  # equivariant stand-in: no orbit variance
    np.testing.assert_allclose(orbit.extrinsics[1], orbit.extrinsics[0], atol=1e-5)  # un-permuted
