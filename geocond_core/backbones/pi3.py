"""pi3 adapter: the output dict of ``Pi3.forward`` -> :class:`~geocond_core.prediction.Prediction`.

Follows yyfz233/Pi3 (Wang et al., *pi^3: Scalable Permutation-Equivariant Visual Geometry
Learning*, 2025), files:

* ``pi3/models/pi3.py`` -- ``Pi3.forward(imgs)`` with ``imgs [B, N, 3, H, W]`` in [0, 1]
  returns ``dict(points, local_points, conf, camera_poses)``:

  - ``camera_poses [B, N, 4, 4]``: **camera-to-world** (OpenCV axes) -- the code maps
    ``points = camera_poses @ homogenize(local_points)``;
  - ``local_points [B, N, H, W, 3]``: camera-frame points, ``z = exp(.) > 0`` (z-depth),
    ``xy = xy_hat * z``: there is no intrinsics output, rays are free per pixel;
  - ``points [B, N, H, W, 3]``: world points; ``conf [B, N, H, W, 1]``: raw **logits**
    (``example.py`` thresholds ``sigmoid(conf) > 0.1``).
* ``pi3/models/layers/camera_head.py`` -- one MLP pass (9-D rotation, SVD-orthogonalised, plus
  translation): **no iterative refinement**.
* ``pi3/utils/basic.py`` -- ``load_images_as_tensor`` (mirrored by :func:`preprocess_images`).

Conversion (this module):

* extrinsics = ``inv(camera_poses)`` (rotation projected onto SO(3) first, a no-op up to rounding);
  **L = 1** (single-pass head: the camera-head-correction features are 0).
* depth = ``local_points[..., 2]`` (or, without ``local_points``, the z of ``points`` in the
  camera); ``valid = isfinite & depth > 0`` (AND an optional ``mask``).
* intrinsics estimated from ``local_points`` by
  :func:`~geocond_core.backbones.feedforward.intrinsics_from_pointmap` (default: principal point
  at the image centre ``((W-1)/2, (H-1)/2)``, one focal, robust Weiszfeld fit over valid
  pixels; ``principal_point="estimate"`` fits ``fx, fy, cx, cy``).
* confidence = ``sigmoid(conf)`` (same scale as the ``1 - 1/c`` of the ``1 + exp`` models).
* pi3 is **permutation-equivariant**: re-ordering the frames permutes the outputs, so the
  frame-permutation orbit variance vanishes and carries no signal -- label with the cycle
  teacher (:func:`geocond_core.learn.teachers.cycle_residuals`) or ground truth instead.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from geocond_core.prediction import Prediction, PredictionError
from geocond_core.backbones.feedforward import (
    LocalCheckpointRunner,
    build_prediction,
    conf_from_logits,
    intrinsics_from_pointmap,
    rigid_from_matrices,
    take_batch,
    to_numpy,
    validate_images,
)

__all__ = ["PI3_PIXEL_LIMIT", "prediction_from_pi3", "preprocess_images", "Pi3Runner"]

PI3_PIXEL_LIMIT: int = 255_000
"""Pixel budget of pi3's ``load_images_as_tensor``."""


def prediction_from_pi3(
    outputs: Mapping[str, Any],
    frame_ids: Sequence[int] | np.ndarray | None = None,
    *,
    batch_index: int | None = None,
    principal_point: Any = "centre",
    focal_method: str = "weiszfeld",
    conf_is_logits: bool = True,
    mask: np.ndarray | None = None,
    backbone: str = "pi3",
) -> Prediction:
    """Convert pi3's output dict to a :class:`Prediction` (conventions in the module doc).

    Args:
        outputs: dict with ``camera_poses`` and ``local_points`` (or ``points``), optional
            ``conf``; torch tensors (any float dtype) or numpy, batch axis optional.
        frame_ids: ``(S,)`` unique ids (default ``0..S-1``).
        batch_index: element of a batch ``B > 1``.
        principal_point, focal_method: see
            :func:`~geocond_core.backbones.feedforward.intrinsics_from_pointmap`.
        conf_is_logits: ``conf`` holds pi3's raw logits (default); False if already sigmoided.
        mask: optional ``(S, H, W)`` bool AND-ed into ``valid``.
    """
    if not isinstance(outputs, Mapping):
        raise TypeError(f"outputs: expected the pi3 output dict, got {type(outputs).__name__}")
    if outputs.get("camera_poses") is None:
        raise PredictionError("camera_poses: missing (pi3 output key, [B, N, 4, 4] camera-to-world)")
    c2w_raw = to_numpy(outputs["camera_poses"], "camera_poses")
    batched = c2w_raw.ndim == 4

    def _get(key: str) -> np.ndarray | None:
        """``outputs[key]`` without the batch axis (present iff ``camera_poses`` has one)."""
        if outputs.get(key) is None:
            return None
        a = to_numpy(outputs[key], key)
        return take_batch(a, key, max(a.ndim - 1, 0), batch_index) if batched else a

    c2w = _get("camera_poses")
    E, bad = rigid_from_matrices(c2w, "camera_poses", camera_to_world=True)
    S = E.shape[0]
    local = _get("local_points")
    if local is None:
        pts = _get("points")
        if pts is None:
            raise PredictionError("outputs: needs 'local_points' (or 'points') for the depth maps")
        if pts.ndim != 4 or pts.shape[0] != S or pts.shape[-1] != 3:
            raise PredictionError(f"points: expected [B, N, H, W, 3] with N = {S}, got {pts.shape}")
        local = np.einsum("sij,shwj->shwi", E[:, :3, :3], pts) + E[:, None, None, :3, 3]
    if local.ndim != 4 or local.shape[0] != S or local.shape[-1] != 3:
        raise PredictionError(f"local_points: expected [B, N, H, W, 3] with N = {S}, got {local.shape}")
    depth = local[..., 2]
    conf = _get("conf")
    if conf is not None:
        if conf.ndim == 4 and conf.shape[-1] == 1:
            conf = conf[..., 0]
        if conf.shape != depth.shape:
            raise PredictionError(f"conf: expected [B, N, H, W, 1] matching {depth.shape}, got {conf.shape}")
        conf = conf_from_logits(conf) if conf_is_logits else np.clip(conf, 0.0, 1.0)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != depth.shape:
            raise PredictionError(f"mask: expected shape {depth.shape}, got {mask.shape}")
    with np.errstate(invalid="ignore"):
        usable = np.isfinite(depth) & (depth > 0) & (True if mask is None else mask)
    K = intrinsics_from_pointmap(local, usable, principal_point, focal_method)
    return build_prediction(E[None], K, depth, conf, valid=mask, lost=bad, frame_ids=frame_ids,
                            backbone=backbone)


def preprocess_images(images: Sequence[np.ndarray], pixel_limit: int = PI3_PIXEL_LIMIT) -> np.ndarray:
    """Resize S RGB uint8 images the way pi3's ``load_images_as_tensor`` does.

    The target size keeps the aspect ratio under ``pixel_limit`` pixels with both sides
    multiples of 14 (start from ``round(W s / 14), round(H s / 14)`` patches with
    ``s = sqrt(limit / (W H))``, then drop patches along the side that exceeds the aspect ratio
    until the budget holds); PIL Lanczos. Returns ``(S, 3, H', W')`` float32 in [0, 1].
    """
    from PIL import Image

    imgs = validate_images(images)
    h, w = imgs[0].shape[:2]
    scale = math.sqrt(pixel_limit / (w * h))
    wt, ht = w * scale, h * scale
    k, m = round(wt / 14), round(ht / 14)
    while (k * 14) * (m * 14) > pixel_limit:
        if k / m > wt / ht:
            k -= 1
        else:
            m -= 1
    tw, th = max(1, k) * 14, max(1, m) * 14
    out = [np.transpose(np.asarray(Image.fromarray(im).resize((tw, th), Image.Resampling.LANCZOS),
                                   np.float32) / 255.0, (2, 0, 1)) for im in imgs]
    return np.ascontiguousarray(np.stack(out), dtype=np.float32)


class Pi3Runner(LocalCheckpointRunner):
    """Run pi3 from a local checkpoint; a backbone callable ``(images, intrinsics, frame_ids)``.

    Needs the ``pi3`` package (yyfz233/Pi3, imported lazily) and a local ``model.safetensors``
    / ``.pt`` state dict (or a directory holding one); never downloads. Images are resized by
    :func:`preprocess_images`, ``intrinsics`` are ignored (pi3 estimates its own geometry; the
    prediction's intrinsics are in pixels of the resized grid). pi3 is permutation-equivariant:
    its orbit variance (:func:`geocond_core.learn.teachers.orbit_variance`) is ~0 by construction -- use the cycle teacher.
    """

    name = "pi3"
    package = "pi3"
    install_hint = "install yyfz233/Pi3 from a local clone"
    weights_hint = "e.g. model.safetensors of yyfz233/Pi3"

    def __init__(self, weights_path: str | Path | None, device: str = "cpu", num_permutations: int = 6,
                 *, seed: int = 0, amp: str = "auto") -> None:
        super().__init__(weights_path, device, num_permutations, seed, amp)

    def _build_model(self):
        from pi3.models.pi3 import Pi3  # lazy: optional dependency

        model = Pi3()
        model.load_state_dict(self._load_state_dict(), strict=True)
        return model.to(self.device).eval()

    def __call__(self, images: Sequence[np.ndarray], intrinsics: np.ndarray | None = None,
                 frame_ids: Sequence[int] | np.ndarray | None = None) -> Prediction:
        import torch

        x = preprocess_images(images)
        with torch.no_grad(), self._autocast():
            out = self.model(torch.from_numpy(x).to(self.device)[None])
        return prediction_from_pi3(out, frame_ids, batch_index=0, backbone=self.backbone_id)
