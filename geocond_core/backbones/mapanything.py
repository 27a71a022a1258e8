"""MapAnything adapter: per-view prediction dicts -> :class:`~geocond_core.prediction.Prediction`.

Follows facebookresearch/map-anything (Keetha et al., *MapAnything: Universal Feed-Forward
Metric 3D Reconstruction*, 2025), files:

* ``README.md`` / ``mapanything/utils/inference.py`` (``postprocess_model_outputs_for_inference``):
  ``model.infer(views)`` returns one dict per view with (B = batch)

  - ``camera_poses [B, 4, 4]``: OpenCV **cam2world** poses, built from ``cam_trans [B, 3]``
    and ``cam_quats [B, 4]`` (also cam2world);
  - ``intrinsics [B, 3, 3]``: pinhole recovered from ``ray_directions [B, H, W, 3]`` (unit rays
    in the camera frame, integer pixel grid) by least squares
    (``recover_pinhole_intrinsics_from_ray_directions``);
  - ``depth_z [B, H, W, 1]`` (= ``pts3d_cam[..., 2]``), ``pts3d_cam``, ``pts3d``,
    ``depth_along_ray``; masked pixels are **zeroed** when ``apply_mask=True``;
  - ``conf [B, H, W]``: confidence ``>= 1``; ``mask [B, H, W, 1]``: combined validity mask.
* ``mapanything/utils/geometry.py``: ``quaternion_to_rotation_matrix`` -- quaternions
  **(x, y, z, w)**, normalised before use.

Conversion (this module): ``extrinsics = inv(camera_poses)`` (rotation projected onto SO(3)),
else ``inv([R(cam_quats_xyzw) | cam_trans])``; **L = 1** (no iterative camera head); intrinsics
``intrinsics``, else recovered from ``ray_directions`` or ``pts3d_cam`` (per-axis least
squares, :func:`~geocond_core.backbones.feedforward.intrinsics_from_pointmap` with
``principal_point="estimate"``); depth ``depth_z`` (else ``pts3d_cam[..., 2]``, else
``depth_along_ray * ray_z / |ray|``); ``valid = isfinite & depth > 0`` AND ``mask``;
confidence ``1 - 1/conf``.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

from geocond_core.geometry import make_se3
from geocond_core.prediction import Prediction, PredictionError
from geocond_core.backbones.feedforward import (
    build_prediction,
    conf_from_expp1,
    intrinsics_from_pointmap,
    quat_to_rotation,
    rigid_from_matrices,
    take_batch,
    to_numpy,
)

__all__ = ["prediction_from_mapanything"]


def prediction_from_mapanything(
    predictions: Sequence[Mapping[str, Any]],
    frame_ids: Sequence[int] | np.ndarray | None = None,
    *,
    batch_index: int | None = None,
    use_mask: bool = True,
    backbone: str = "mapanything",
) -> Prediction:
    """Convert MapAnything's list of per-view outputs to a :class:`Prediction`.

    Args:
        predictions: ``model.infer(...)`` result, one mapping per view (S views); values torch
            tensors or numpy, batch axis optional.
        frame_ids: ``(S,)`` unique ids (default ``0..S-1``).
        batch_index: element of a batch ``B > 1``.
        use_mask: AND the model's ``mask`` into ``valid`` (when present).
    """
    if isinstance(predictions, Mapping) or not isinstance(predictions, Sequence):
        raise TypeError("predictions: expected MapAnything's list of per-view dicts")
    views = list(predictions)
    S = len(views)
    if S == 0:
        raise PredictionError("predictions: empty list")

    batched = []
    for k, v in enumerate(views):
        if not isinstance(v, Mapping):
            raise PredictionError(f"predictions[{k}]: expected a mapping, got {type(v).__name__}")
        if v.get("camera_poses") is not None:
            batched.append(to_numpy(v["camera_poses"], f"predictions[{k}].camera_poses").ndim == 3)
        elif v.get("cam_quats") is not None:
            batched.append(to_numpy(v["cam_quats"], f"predictions[{k}].cam_quats").ndim == 2)
        else:
            raise PredictionError(f"predictions[{k}]: needs 'camera_poses' or 'cam_quats' + 'cam_trans'")

    def _get(k: int, key: str) -> np.ndarray | None:
        """``views[k][key]`` without the batch axis (present iff the view's pose has one)."""
        if views[k].get(key) is None:
            return None
        name = f"predictions[{k}].{key}"
        a = to_numpy(views[k][key], name)
        if batched[k]:
            a = take_batch(a, name, a.ndim - 1, batch_index) if a.ndim >= 1 else a
        return a

    c2w, bad = [], np.zeros(S, bool)
    for k in range(S):
        T = _get(k, "camera_poses")
        if T is None:
            q, t = _get(k, "cam_quats"), _get(k, "cam_trans")
            if q is None or t is None:
                raise PredictionError(f"predictions[{k}]: needs 'camera_poses' or 'cam_quats' + 'cam_trans'")
            R, b = quat_to_rotation(q, order="xyzw")
            bad[k] = bool(b) or not np.isfinite(t).all()
            T = make_se3(R, np.where(np.isfinite(t), t, 0.0))
        c2w.append(T)
    E, bad_m = rigid_from_matrices(np.stack(c2w), "camera_poses", camera_to_world=True)
    bad |= bad_m

    depth, K, conf, masks = [], [], [], []
    for k in range(S):
        dz = _get(k, "depth_z")
        pc = _get(k, "pts3d_cam")
        rays = _get(k, "ray_directions")
        if dz is not None:
            d = dz[..., 0] if dz.ndim == 3 and dz.shape[-1] == 1 else dz
        elif pc is not None:
            d = pc[..., 2]
        else:
            dr = _get(k, "depth_along_ray")
            if dr is None or rays is None:
                raise PredictionError(
                    f"predictions[{k}]: needs 'depth_z', 'pts3d_cam' or 'depth_along_ray' + 'ray_directions'"
                )
            dr = dr[..., 0] if dr.ndim == 3 and dr.shape[-1] == 1 else dr
            with np.errstate(invalid="ignore", divide="ignore"):
                d = dr * rays[..., 2] / np.linalg.norm(rays, axis=-1)
        if d.ndim != 2:
            raise PredictionError(f"predictions[{k}].depth_z: expected [B, H, W, 1], got {d.shape}")
        depth.append(d)
        Kk = _get(k, "intrinsics")
        if Kk is None:
            src = rays if rays is not None else pc
            if src is None:
                raise PredictionError(f"predictions[{k}]: needs 'intrinsics', 'ray_directions' or 'pts3d_cam'")
            if src.shape[:2] != d.shape or src.shape[-1] != 3:
                raise PredictionError(f"predictions[{k}]: rays/points {src.shape} do not match depth {d.shape}")
            Kk = intrinsics_from_pointmap(src[None], None, "estimate")[0]
        if Kk.shape != (3, 3):
            raise PredictionError(f"predictions[{k}].intrinsics: expected [B, 3, 3], got {Kk.shape}")
        K.append(Kk)
        c = _get(k, "conf")
        conf.append(None if c is None else (c[..., 0] if c.ndim == 3 and c.shape[-1] == 1 else c))
        m = _get(k, "mask") if use_mask else None
        masks.append(None if m is None else (m[..., 0] if m.ndim == 3 and m.shape[-1] == 1 else m) > 0.5)
    shapes = {d.shape for d in depth}
    if len(shapes) != 1:
        raise PredictionError(f"predictions: views have different depth grids {sorted(shapes)}")
    D = np.stack(depth)
    C = None
    if any(c is not None for c in conf):
        if any(c is None or c.shape != D.shape[1:] for c in conf):
            raise PredictionError("predictions[*].conf: present for some views only, or of the wrong shape")
        C = conf_from_expp1(np.stack(conf))
    V = None
    if any(m is not None for m in masks):
        V = np.stack([np.ones(D.shape[1:], bool) if m is None else m for m in masks])
        if V.shape != D.shape:
            raise PredictionError(f"predictions[*].mask: expected [B, H, W, 1] matching {D.shape[1:]}")
    return build_prediction(E[None], np.stack(K), D, C, valid=V, lost=bad, frame_ids=frame_ids, backbone=backbone)
