"""VGGT adapter: the forward-output dict of VGGT -> :class:`~geocond_core.prediction.Prediction`.

Follows facebookresearch/vggt (Wang et al., *VGGT: Visual Geometry Grounded Transformer*,
CVPR 2025), files:

* ``vggt/models/vggt.py`` -- ``VGGT.forward(images)`` returns a dict with ``pose_enc``
  ``[B, S, 9]`` (last camera-head iteration), ``pose_enc_list`` (list of the camera-head
  iterations, 4 by default, first..last, each ``[B, S, 9]``), ``depth`` ``[B, S, H, W, 1]``,
  ``depth_conf`` ``[B, S, H, W]``, ``world_points`` ``[B, S, H, W, 3]``,
  ``world_points_conf`` ``[B, S, H, W]`` and ``images``; the batch axis is added when the
  input has none. The heads run in float32 (autocast disabled), but users often cast to
  bfloat16 -- both are accepted here.
* ``vggt/heads/camera_head.py`` -- ``CameraHead`` refines the pose encoding over
  ``num_iterations`` (4) trunk passes and returns the list of all of them (``pose_enc_list``).
* ``vggt/utils/pose_enc.py`` -- ``pose_encoding_to_extri_intri`` (encoding
  ``"absT_quaR_FoV"``): ``[t (3), q (4), fov_h, fov_w]`` with ``extrinsic = [R(q) | t]``
  camera-from-world (OpenCV, "world" = first camera), ``fy = (H/2) / tan(fov_h/2)``,
  ``fx = (W/2) / tan(fov_w/2)``, principal point ``(W/2, H/2)``, ``(H, W)`` the image size.
* ``vggt/utils/rotation.py`` -- ``quat_to_mat``: quaternion **scalar-last (x, y, z, w)**, not
  normalised by the network; ``R = quat_to_mat(q)`` uses ``2 / |q|^2``, i.e. the rotation of
  ``q / |q|`` (normalised here the same way).
* ``vggt/heads/head_act.py`` -- ``activate_head(conf_activation="expp1")``: ``depth_conf =
  1 + exp(x) >= 1``.
* ``vggt/utils/load_fn.py`` -- ``load_and_preprocess_images`` (mirrored by
  :func:`preprocess_images`).

Conversion (this module):

* **Iterations**: every entry of ``pose_enc_list`` is decoded, ``iterations[l] = [R(q_l) | t_l]``
  (already camera-from-world: no inversion), ``L = len(pose_enc_list)``; with only
  ``pose_enc``, ``L = 1``. If both are given, ``pose_enc`` must equal the last list entry.
* **Intrinsics** from the *last* iteration's FoVs at ``image_size`` (default: the depth grid),
  rescaled to the depth grid when they differ. ``principal_point="vggt"`` (default) keeps VGGT's
  ``(W/2, H/2)``; ``"pixel_centre"`` uses ``((W-1)/2, (H-1)/2)``, the image centre with pixel
  centres on integers (the project's :mod:`~geocond_core.geometry` convention); the two differ
  by half a pixel.
* **Depth** ``depth[..., 0]``; without ``depth``, the z of ``world_points`` in the last-iteration
  camera. ``valid = isfinite & depth > 0`` (AND an optional ``mask``, e.g. the padding mask of
  :func:`preprocess_images`).
* **Confidence**: ``depth_conf >= 1`` -> ``1 - 1/depth_conf`` (= ``sigmoid`` of the head's logit),
  in [0, 1]; ``world_points_conf`` is used the same way when only ``world_points`` is given;
  ones when no confidence is present.
* **Lost** frames: non-finite or zero quaternion / non-finite translation in any iteration, or a
  last-iteration FoV outside (0, pi) -- identity placeholder pose, no valid pixel, zero
  confidence.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from geocond_core.geometry import make_se3
from geocond_core.prediction import Prediction, PredictionError
from geocond_core.backbones.feedforward import (
    BackboneUnavailableError,
    LocalCheckpointRunner,
    build_prediction,
    conf_from_expp1,
    quat_to_rotation,
    take_batch,
    to_numpy,
    validate_images,
)

__all__ = [
    "VGGT_TARGET_SIZE",
    "VGGT_PATCH",
    "decode_pose_encoding",
    "prediction_from_vggt",
    "preprocess_images",
    "VGGTRunner",
    "BackboneUnavailableError",
]

VGGT_TARGET_SIZE: int = 518
"""Input width (``mode="crop"``) or largest side (``mode="pad"``) expected by VGGT."""
VGGT_PATCH: int = 14
"""Patch size: input heights/widths are multiples of it."""


def decode_pose_encoding(
    pose_enc: np.ndarray, image_size: tuple[int, int], principal_point: str = "vggt"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Decode VGGT ``absT_quaR_FoV`` encodings ``(*, 9)``.

    Returns camera-from-world extrinsics ``(*, 4, 4)``, intrinsics ``(*, 3, 3)`` at
    ``image_size = (H, W)`` (NaN focal lengths where a FoV is outside (0, pi)) and a bad-pose
    mask ``(*)`` (non-finite / zero quaternion, non-finite translation).
    """
    enc = np.asarray(pose_enc, dtype=np.float64)
    if enc.shape[-1:] != (9,):
        raise PredictionError(f"pose_enc: expected shape (*, 9) = [t, q_xyzw, fov_h, fov_w], got {enc.shape}")
    H, W = (int(image_size[0]), int(image_size[1]))
    t = enc[..., :3]
    R, bad = quat_to_rotation(enc[..., 3:7], order="xyzw")
    fov_h, fov_w = enc[..., 7], enc[..., 8]
    with np.errstate(invalid="ignore"):
        bad = bad | ~np.isfinite(t).all(axis=-1)
        fov_bad = ~((fov_h > 0) & (fov_h < np.pi) & (fov_w > 0) & (fov_w < np.pi))
    E = make_se3(R, np.where(np.isfinite(t), t, 0.0))
    K = np.zeros(enc.shape[:-1] + (3, 3))
    with np.errstate(invalid="ignore", divide="ignore"):
        K[..., 0, 0] = np.where(fov_bad, np.nan, (W / 2.0) / np.tan(fov_w / 2.0))
        K[..., 1, 1] = np.where(fov_bad, np.nan, (H / 2.0) / np.tan(fov_h / 2.0))
    if principal_point == "vggt":
        K[..., 0, 2], K[..., 1, 2] = W / 2.0, H / 2.0
    elif principal_point == "pixel_centre":
        K[..., 0, 2], K[..., 1, 2] = (W - 1) / 2.0, (H - 1) / 2.0
    else:
        raise ValueError(f"principal_point: expected 'vggt' or 'pixel_centre', got {principal_point!r}")
    K[..., 2, 2] = 1.0
    return E, K, bad


def prediction_from_vggt(
    outputs: Mapping[str, Any],
    frame_ids: Sequence[int] | np.ndarray | None = None,
    image_size: tuple[int, int] | None = None,
    *,
    batch_index: int | None = None,
    principal_point: str = "vggt",
    mask: np.ndarray | None = None,
    backbone: str = "vggt",
) -> Prediction:
    """Convert VGGT's forward-output dict to a :class:`Prediction` (conventions in the module doc).

    Args:
        outputs: ``VGGT.forward`` dict; values torch tensors (any float dtype, any device) or
            numpy arrays, with (``[B, S, ...]``) or without (``[S, ...]``) the batch axis. Used
            keys: ``pose_enc_list`` and/or ``pose_enc``; ``depth`` (or ``world_points``);
            ``depth_conf`` (or ``world_points_conf``).
        frame_ids: ``(S,)`` unique ids (default ``0..S-1``).
        image_size: ``(H, W)`` of the images the FoVs refer to (default: the depth grid).
        batch_index: element of a batch ``B > 1`` to convert (``B == 1``: 0).
        principal_point: ``"vggt"`` ``(W/2, H/2)`` or ``"pixel_centre"`` ``((W-1)/2, (H-1)/2)``.
        mask: optional ``(S, H, W)`` bool, AND-ed into ``valid``.
        backbone: id stored in the prediction.
    """
    if not isinstance(outputs, Mapping):
        raise TypeError(f"outputs: expected the VGGT output dict, got {type(outputs).__name__}")
    enc_list = outputs.get("pose_enc_list")
    enc_last = outputs.get("pose_enc")
    if enc_list is None and enc_last is None:
        raise PredictionError("outputs: needs 'pose_enc_list' (camera-head iterations) or 'pose_enc'")
    if enc_list is not None:
        if not isinstance(enc_list, (list, tuple)) or len(enc_list) == 0:
            raise PredictionError("pose_enc_list: expected a non-empty list of [B, S, 9] encodings")
        raws = [to_numpy(e, f"pose_enc_list[{k}]") for k, e in enumerate(enc_list)]
    else:
        raws = [to_numpy(enc_last, "pose_enc")]
    batched = raws[0].ndim == 3
    encs = []
    for k, r in enumerate(raws):
        name = f"pose_enc_list[{k}]" if enc_list is not None else "pose_enc"
        if r.ndim != raws[0].ndim:
            raise PredictionError(f"{name}: shape {r.shape} inconsistent with {raws[0].shape}")
        encs.append(take_batch(r, name, 2, batch_index))
    if len({e.shape for e in encs}) != 1 or encs[0].shape[-1] != 9:
        raise PredictionError(f"pose_enc_list: expected equal [S, 9] entries, got {[e.shape for e in encs]}")
    enc = np.stack(encs)  # (L, S, 9)
    S = enc.shape[1]
    if enc_list is not None and enc_last is not None:
        last = take_batch(to_numpy(enc_last, "pose_enc"), "pose_enc", 2, batch_index)
        if last.shape != enc[-1].shape or not np.allclose(last, enc[-1], rtol=1e-5, atol=1e-6, equal_nan=True):
            raise PredictionError("pose_enc: differs from pose_enc_list[-1] (mixed outputs of different passes?)")

    def _dense(key: str) -> np.ndarray | None:
        """``outputs[key]`` without the batch axis (present iff the pose encodings have one)."""
        if outputs.get(key) is None:
            return None
        a = to_numpy(outputs[key], key)
        return take_batch(a, key, max(a.ndim - 1, 0), batch_index) if batched else a

    depth = _dense("depth")
    conf_key = "depth_conf"
    if depth is not None:
        if depth.ndim == 4 and depth.shape[-1] == 1:
            depth = depth[..., 0]
        if depth.ndim != 3 or depth.shape[0] != S:
            raise PredictionError(f"depth: expected [B, S, H, W, 1] with S = {S}, got {tuple(depth.shape)}")
        Hd, Wd = depth.shape[1:]
    else:
        wp = _dense("world_points")
        if wp is None:
            raise PredictionError("outputs: needs 'depth' (or 'world_points') for the depth maps")
        if wp.ndim != 4 or wp.shape[0] != S or wp.shape[-1] != 3:
            raise PredictionError(f"world_points: expected [B, S, H, W, 3] with S = {S}, got {tuple(wp.shape)}")
        Hd, Wd = wp.shape[1:3]
        conf_key = "world_points_conf"
    if image_size is None:
        image_size = (Hd, Wd)
    H, W = int(image_size[0]), int(image_size[1])
    if H < 1 or W < 1:
        raise ValueError(f"image_size: expected positive (H, W), got {image_size}")

    E, K_all, bad = decode_pose_encoding(enc, (H, W), principal_point)
    lost = bad.any(axis=0)
    K = K_all[-1].copy()
    if (H, W) != (Hd, Wd):  # focal lengths to the depth grid; principal point by convention
        K[:, 0, 0] *= Wd / W
        K[:, 1, 1] *= Hd / H
        if principal_point == "vggt":
            K[:, 0, 2], K[:, 1, 2] = Wd / 2.0, Hd / 2.0
        else:
            K[:, 0, 2], K[:, 1, 2] = (Wd - 1) / 2.0, (Hd - 1) / 2.0
    if depth is None:
        R, t = E[-1, :, :3, :3], E[-1, :, :3, 3]
        depth = np.einsum("sj,shwj->shw", R[:, 2, :], wp) + t[:, 2, None, None]

    conf_raw = _dense(conf_key)
    if conf_raw is not None:
        if conf_raw.ndim == 4 and conf_raw.shape[-1] == 1:
            conf_raw = conf_raw[..., 0]
        if conf_raw.shape != depth.shape:
            raise PredictionError(f"{conf_key}: expected shape {depth.shape}, got {conf_raw.shape}")
        conf = conf_from_expp1(conf_raw)
    else:
        conf = None
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != depth.shape:
            raise PredictionError(f"mask: expected shape {depth.shape}, got {mask.shape}")
    return build_prediction(E, K, depth, conf, valid=mask, lost=lost, frame_ids=frame_ids, backbone=backbone)


# --------------------------------------------------------------------------- preprocessing
def preprocess_images(
    images: Sequence[np.ndarray], mode: str = "crop", target_size: int = VGGT_TARGET_SIZE
) -> tuple[np.ndarray, np.ndarray]:
    """Resize S RGB uint8 images the way VGGT's ``load_and_preprocess_images`` does.

    * ``mode="crop"`` (VGGT's default): width -> ``target_size`` (518), height ->
      ``round(h * 518 / w / 14) * 14`` (aspect kept, multiple of 14; Python ``round``), PIL
      bicubic; a height above 518 is centre-cropped to 518 (start ``(h' - 518) // 2``).
    * ``mode="pad"``: the larger side -> 518, the other ``round(. / 14) * 14``; then padded
      with white (1.0) to 518 x 518, ``pad_top = (518 - h') // 2``, ``pad_left = (518 - w') // 2``.

    Returns ``images (S, 3, H', W')`` float32 in [0, 1] (``ToTensor`` scaling ``/ 255``) and
    ``mask (S, H', W')`` bool, True on image pixels (False on padding). Needs Pillow.
    """
    try:
        from PIL import Image
    except ImportError as exc:  # pragma: no cover - Pillow ships with the project venv
        raise BackboneUnavailableError("VGGT preprocessing needs Pillow (`pip install pillow`)") from exc
    if mode not in ("crop", "pad"):
        raise ValueError(f"mode: expected 'crop' or 'pad', got {mode!r}")
    imgs = validate_images(images)
    h, w = imgs[0].shape[:2]
    T, P = int(target_size), VGGT_PATCH
    if mode == "pad" and h > w:
        new_h, new_w = T, round(w * (T / h) / P) * P
    else:
        new_w, new_h = T, round(h * (T / w) / P) * P
    if new_h < P or new_w < P:
        raise ValueError(f"images: {w}x{h} is too elongated for a {T}-pixel VGGT input")
    out, masks = [], []
    for im in imgs:
        r = np.asarray(Image.fromarray(im).resize((new_w, new_h), Image.Resampling.BICUBIC), np.float32) / 255.0
        m = np.ones((new_h, new_w), bool)
        if mode == "crop" and new_h > T:
            y0 = (new_h - T) // 2
            r, m = r[y0:y0 + T], m[y0:y0 + T]
        if mode == "pad":
            ph, pw = T - r.shape[0], T - r.shape[1]
            pads = ((ph // 2, ph - ph // 2), (pw // 2, pw - pw // 2))
            r = np.pad(r, pads + ((0, 0),), constant_values=1.0)
            m = np.pad(m, pads, constant_values=False)
        out.append(np.transpose(r, (2, 0, 1)))
        masks.append(m)
    return np.ascontiguousarray(np.stack(out), dtype=np.float32), np.stack(masks)


# --------------------------------------------------------------------------- runner
class VGGTRunner(LocalCheckpointRunner):
    """Run VGGT from a local checkpoint; a backbone callable ``(images, intrinsics, frame_ids)``.

    Needs the ``vggt`` package (facebookresearch/vggt, imported lazily) and a local checkpoint:
    a ``.pt``/``.pth`` state dict (e.g. ``model.pt`` of the VGGT-1B release), a
    ``.safetensors`` file (needs ``safetensors``) or a directory holding one. Nothing is
    downloaded. A missing package or weights file raises :class:`BackboneUnavailableError`.

    Each call preprocesses the images with :func:`preprocess_images` (``mode``), runs one
    forward pass under ``torch.no_grad`` (CUDA autocast: bf16 on compute capability >= 8, else
    fp16; CPU: fp32) and converts with :func:`prediction_from_vggt` (padding masked out of
    ``valid``). The ``intrinsics`` argument is accepted for the backbone protocol and ignored:
    VGGT predicts its own, in pixels of the preprocessed grid (``Prediction.H x W``).
    ``num_permutations`` is the K it suggests to :func:`geocond_core.learn.teachers.orbit_variance`.
    """

    name = "vggt"
    package = "vggt"
    install_hint = "install facebookresearch/vggt, e.g. `pip install -e .` in a local clone"
    weights_hint = "e.g. model.pt of facebook/VGGT-1B"

    def __init__(self, weights_path: str | Path | None, device: str = "cpu", num_permutations: int = 6,
                 *, mode: str = "crop", principal_point: str = "vggt", seed: int = 0, amp: str = "auto") -> None:
        if mode not in ("crop", "pad"):
            raise ValueError(f"mode: expected 'crop' or 'pad', got {mode!r}")
        if principal_point not in ("vggt", "pixel_centre"):
            raise ValueError(f"principal_point: expected 'vggt' or 'pixel_centre', got {principal_point!r}")
        self.mode = mode
        self.principal_point = principal_point
        super().__init__(weights_path, device, num_permutations, seed, amp)

    def _build_model(self):
        from vggt.models.vggt import VGGT  # lazy: optional dependency

        model = VGGT()
        model.load_state_dict(self._load_state_dict(), strict=True)
        return model.to(self.device).eval()

    def __call__(self, images: Sequence[np.ndarray], intrinsics: np.ndarray | None = None,
                 frame_ids: Sequence[int] | np.ndarray | None = None) -> Prediction:
        import torch

        x, mask = preprocess_images(images, self.mode)
        with torch.no_grad(), self._autocast():
            out = self.model(torch.from_numpy(x).to(self.device)[None])
        return prediction_from_vggt(out, frame_ids, batch_index=0, principal_point=self.principal_point,
                                    mask=mask, backbone=self.backbone_id)
