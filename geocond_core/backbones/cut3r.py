"""CUT3R adapter: recurrent-inference outputs -> :class:`~geocond_core.prediction.Prediction`.

Follows CUT3R/CUT3R (Wang et al., *Continuous 3D Perception Model with Persistent State*,
CVPR 2025), files:

* ``demo.py`` (``prepare_output``): ``outputs, state = inference(views, model, device)`` gives
  ``outputs["pred"]``, one dict per processed view (``revisit`` passes over the S views are
  concatenated: ``len(pred) = revisit * S``, the last ``S`` are the final pass), with

  - ``camera_pose [B, 7]``: pose encoding ``"absT_quaR"`` = ``[t (3), q (4)]``;
  - ``pts3d_in_self_view [B, H, W, 3]``: camera-frame points (``depth = [..., 2]``);
  - ``conf_self [B, H, W]``: confidence of those, ``1 + exp(x) >= 1`` (the demo's
    ``--vis_threshold`` "ranging from 1 to INF");
  - intrinsics are *not* predicted: the demo estimates ``focal`` from ``pts3d_in_self_view`` with
    ``estimate_focal_knowing_depth(..., focal_mode="weiszfeld")`` at ``pp = (W // 2, H // 2)``.
* ``src/dust3r/utils/camera.py``: ``pose_encoding_to_camera`` builds ``c2w = [R(q) | t]`` with
  PyTorch3D's ``quaternion_to_matrix`` -- quaternion **scalar-first (w, x, y, z)**, ``2 / |q|^2``
  form (any norm); ``camera_to_pose_encoding`` documents the pose as "opencv, cam2world".

Conversion (this module): ``extrinsics = inv([R(q_wxyz / |q|) | t])``; **iterations = the
revisit passes** (``L = revisit``; pass ``l`` re-estimates every view with the state updated by
all views of pass ``l - 1``; ``revisit = 1`` gives ``L = 1``); depth ``pts3d_in_self_view[..., 2]``,
confidence ``1 - 1/conf_self`` and intrinsics (estimated as in
:func:`~geocond_core.backbones.feedforward.intrinsics_from_pointmap`; default principal point at the
image centre ``((W-1)/2, (H-1)/2)``, Weiszfeld focal; pass ``principal_point=(W // 2, H // 2)`` to
reproduce the demo) from the last pass. Sequences with state resets (``views[k]["reset"]``) are
not supported (poses would live in different world frames).
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

from geocond_core.geometry import invert_se3, make_se3
from geocond_core.prediction import Prediction, PredictionError
from geocond_core.backbones.feedforward import build_prediction, conf_from_expp1, intrinsics_from_pointmap, quat_to_rotation, take_batch, to_numpy

__all__ = ["prediction_from_cut3r"]


def prediction_from_cut3r(
    outputs: Mapping[str, Any] | Sequence[Mapping[str, Any]],
    frame_ids: Sequence[int] | np.ndarray | None = None,
    *,
    revisit: int = 1,
    batch_index: int | None = None,
    principal_point: Any = "centre",
    focal_method: str = "weiszfeld",
    backbone: str = "cut3r",
) -> Prediction:
    """Convert CUT3R's inference outputs to a :class:`Prediction` (conventions in the module doc).

    Args:
        outputs: the ``outputs`` dict of ``inference`` (``{"pred": [...], "views": [...]}``) or the
            list of per-view prediction dicts; values torch tensors or numpy, batch axis optional.
        frame_ids: ``(S,)`` unique ids (default ``0..S-1``).
        revisit: number of passes over the views in ``pred`` (``len(pred) = revisit * S``).
        batch_index: element of a batch ``B > 1``.
        principal_point, focal_method: see
            :func:`~geocond_core.backbones.feedforward.intrinsics_from_pointmap`.
    """
    if isinstance(outputs, Mapping):
        if outputs.get("pred") is None:
            raise PredictionError("outputs: expected CUT3R's {'pred': [...], 'views': [...]} dict")
        preds = list(outputs["pred"])
        for k, v in enumerate(outputs.get("views") or []):
            r = v.get("reset") if isinstance(v, Mapping) else None
            if r is not None and bool(np.any(to_numpy(r, f"views[{k}].reset", bool))):
                raise PredictionError(f"views[{k}]: state reset inside the sequence is not supported")
    else:
        preds = list(outputs)
    n = len(preds)
    if int(revisit) < 1 or n == 0 or n % int(revisit):
        raise PredictionError(f"pred: {n} view outputs are not revisit = {revisit} passes over the same views")
    S = n // int(revisit)

    def _get(k: int, key: str, core: int) -> np.ndarray:
        p = preds[k]
        if not isinstance(p, Mapping) or p.get(key) is None:
            raise PredictionError(f"pred[{k}].{key}: missing")
        return take_batch(to_numpy(p[key], f"pred[{k}].{key}"), f"pred[{k}].{key}", core, batch_index)

    enc = np.stack([_get(k, "camera_pose", 1) for k in range(n)])  # (n, 7)
    if enc.shape[-1] != 7:
        raise PredictionError(f"camera_pose: expected [B, 7] = [t, q_wxyz], got {enc.shape[1:]}")
    R, bad = quat_to_rotation(enc[:, 3:7], order="wxyz")
    t = enc[:, :3]
    bad = bad | ~np.isfinite(t).all(axis=-1)
    E = invert_se3(make_se3(R, np.where(np.isfinite(t), t, 0.0)))  # camera-to-world -> w2c
    It = E.reshape(int(revisit), S, 4, 4)
    lost = bad.reshape(int(revisit), S).any(axis=0)
    last = range(n - S, n)
    pts = np.stack([_get(k, "pts3d_in_self_view", 3) for k in last])
    if pts.ndim != 4 or pts.shape[-1] != 3:
        raise PredictionError(f"pts3d_in_self_view: expected [B, H, W, 3], got {pts.shape[1:]}")
    depth = pts[..., 2]
    conf = None
    if all(isinstance(preds[k], Mapping) and preds[k].get("conf_self") is not None for k in last):
        c = np.stack([_get(k, "conf_self", 2) for k in last])
        if c.shape != depth.shape:
            raise PredictionError(f"conf_self: expected [B, H, W] matching {depth.shape[1:]}, got {c.shape[1:]}")
        conf = conf_from_expp1(c)
    with np.errstate(invalid="ignore"):
        usable = np.isfinite(depth) & (depth > 0)
    K = intrinsics_from_pointmap(pts, usable, principal_point, focal_method)
    return build_prediction(It, K, depth, conf, lost=lost, frame_ids=frame_ids, backbone=backbone)
