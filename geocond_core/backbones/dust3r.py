"""DUSt3R / MASt3R adapter: a *globally aligned* scene -> :class:`~geocond_core.prediction.Prediction`.

DUSt3R and MASt3R predict **pairwise** point maps (``pred1["pts3d"]``, ``pred2["pts3d_in_other_view"]``)
with confidence ``conf = 1 + exp(x) >= 1`` (``dust3r/heads/postprocess.py``, ``reg_dense_conf``
with ``conf_mode = ("exp", 1, inf)``); a tuple of S frames needs the global alignment step,
whose result is what this adapter converts. Followed files:

* naver/dust3r ``dust3r/cloud_opt/optimizer.py`` (``PointCloudOptimizer``):
  ``get_im_poses()`` **camera-to-world** ``(N, 4, 4)`` (comment ``# cam to world``),
  ``get_focals()`` ``(N, 1)`` (one focal, square pixels), ``get_principal_points()`` ``(N, 2)``
  (default ``(W/2, H/2)``), ``get_intrinsics()`` ``(N, 3, 3)``, ``get_depthmaps()`` list of
  ``(H, W)`` z-depths (``depth_to_pts3d`` unprojects ``depth * (pixel - pp) / focal`` with
  integer pixel coordinates from ``xy_grid``);
* ``dust3r/cloud_opt/base_opt.py`` (``BasePCOptimizer``): ``im_conf`` list of ``(H, W)``
  **raw** confidences (per image, the max over the edges that contain it, ``>= 1``);
  ``get_conf()`` returns them *log-transformed* (``conf_trf``) -- pass ``im_conf``, not
  ``get_conf()``; ``get_masks()`` = ``im_conf > min_conf_thr``;
* naver/mast3r ``mast3r/cloud_opt/sparse_ga.py`` (``SparseGA``): ``get_im_poses()`` =
  ``cam2w`` camera-to-world, ``intrinsics`` list of ``(3, 3)`` (``fx = fy``),
  ``get_dense_pts3d(clean_depth, subsample)`` -> ``(pts3d, depthmaps, confs)`` with *flattened*
  ``(H*W,)`` depth maps and ``(H, W)`` raw confidences.

Conversion: extrinsics = ``inv(cam2world)`` (rotation projected onto SO(3)); intrinsics as given
(or from focals + principal points); depth = depth maps (``valid = isfinite & > 0``, AND an
optional ``masks``); confidence ``1 - 1/conf`` (= ``sigmoid`` of the head logit).

**Iteration history**: global alignment is a gradient-descent optimisation, not a camera
head; by default ``L = 1`` (camera-head-correction features 0). To expose the optimiser's
correction, pass ``cam2world_history (L, N, 4, 4)`` first..last *including* the final poses,
e.g. DUSt3R ``[poses after init="mst" with niter=0, poses after the full loop]`` or MASt3R
``[coarse stage (niter2=0), fine stage]``; its last entry must equal ``cam2world``.

:func:`dust3r_outputs_from_scene` / :func:`mast3r_outputs_from_scene` read those fields from the
aligned scene objects (duck-typed: no dust3r/mast3r import).
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

from geocond_core.prediction import Prediction, PredictionError
from geocond_core.backbones.feedforward import build_prediction, conf_from_expp1, rigid_from_matrices, stack_views, to_numpy

__all__ = ["prediction_from_dust3r", "prediction_from_mast3r", "dust3r_outputs_from_scene",
           "mast3r_outputs_from_scene"]


def _first(outputs: Mapping[str, Any], *keys: str) -> Any:
    for k in keys:
        if outputs.get(k) is not None:
            return outputs[k]
    return None


def prediction_from_dust3r(
    outputs: Mapping[str, Any],
    frame_ids: Sequence[int] | np.ndarray | None = None,
    *,
    backbone: str = "dust3r",
    history_tol: float = 1e-5,
) -> Prediction:
    """Convert a DUSt3R / MASt3R global-alignment result to a :class:`Prediction`.

    Args:
        outputs: mapping with

            * ``cam2world`` ``(N, 4, 4)`` camera-to-world (alias ``im_poses``; list accepted);
            * ``intrinsics`` ``(N, 3, 3)`` (list accepted), or ``focals`` ``(N,)``/``(N, 1)``/
              ``(N, 2)`` plus optional ``pp`` ``(N, 2)`` (default ``(W/2, H/2)``, DUSt3R's);
            * ``depthmaps`` ``(N, H, W)``, a list of ``(H, W)``, or flattened ``(N, H*W)`` /
              list of ``(H*W,)`` (MASt3R dense) -- then ``conf`` or ``imshape`` gives ``(H, W)``;
            * ``conf`` ``(N, H, W)`` or list: **raw** confidence ``>= 1`` (``scene.im_conf``);
              absent: ones;
            * optional ``masks`` ``(N, H, W)`` bool AND-ed into ``valid``;
            * optional ``cam2world_history`` ``(L, N, 4, 4)`` first..last (see module doc).
        frame_ids: ``(N,)`` unique ids (default ``0..N-1``).
        backbone: id stored in the prediction (``"mast3r"`` for MASt3R).
        history_tol: max ``|history[-1] - cam2world|`` accepted.
    """
    if not isinstance(outputs, Mapping):
        raise TypeError(f"outputs: expected a mapping (see dust3r_outputs_from_scene), got {type(outputs).__name__}")
    hist_raw = outputs.get("cam2world_history")
    c2w_raw = _first(outputs, "cam2world", "im_poses")
    if c2w_raw is None and hist_raw is None:
        raise PredictionError("cam2world: missing (scene.get_im_poses(), camera-to-world (N, 4, 4))")
    c2w = stack_views(c2w_raw, "cam2world") if c2w_raw is not None else None
    if hist_raw is not None:
        hist = stack_views(hist_raw, "cam2world_history")
        if hist.ndim != 4:
            raise PredictionError(f"cam2world_history: expected (L, N, 4, 4), got {hist.shape}")
        if c2w is None:
            c2w = hist[-1]
        elif hist.shape[1:] != c2w.shape or not np.allclose(hist[-1], c2w, rtol=0, atol=history_tol):
            raise PredictionError("cam2world_history: its last entry must equal cam2world (first..last, incl. final)")
    else:
        hist = c2w[None]
    It, bad = rigid_from_matrices(hist, "cam2world", camera_to_world=True)
    S = It.shape[1]

    d_raw = outputs.get("depthmaps")
    if d_raw is None:
        raise PredictionError("depthmaps: missing (scene.get_depthmaps(), z-depth per view)")
    depth = stack_views(d_raw, "depthmaps")
    conf_raw = outputs.get("conf")
    conf = None if conf_raw is None else stack_views(conf_raw, "conf")
    if depth.ndim == 2:  # flattened (N, H*W)
        shape = outputs.get("imshape")
        if shape is None and conf is not None and conf.ndim == 3:
            shape = conf.shape[1:]
        if shape is None:
            raise PredictionError("depthmaps: flattened (N, H*W) maps need 'imshape' (H, W) or (N, H, W) 'conf'")
        H, W = int(shape[0]), int(shape[1])
        if depth.shape[1] != H * W:
            raise PredictionError(f"depthmaps: {depth.shape[1]} values per view do not fit imshape {(H, W)}")
        depth = depth.reshape(-1, H, W)
    if depth.ndim != 3 or depth.shape[0] != S:
        raise PredictionError(f"depthmaps: expected ({S}, H, W), got {depth.shape}")
    H, W = depth.shape[1:]
    if conf is not None:
        if conf.shape != depth.shape:
            raise PredictionError(f"conf: expected shape {depth.shape}, got {conf.shape}")
        conf = conf_from_expp1(conf)

    if outputs.get("intrinsics") is not None:
        K = stack_views(outputs["intrinsics"], "intrinsics")
        if K.shape != (S, 3, 3):
            raise PredictionError(f"intrinsics: expected ({S}, 3, 3), got {K.shape}")
    elif outputs.get("focals") is not None:
        f = to_numpy(outputs["focals"], "focals")
        f = f.reshape(S, -1) if f.size in (S, 2 * S) else f
        if f.shape not in ((S, 1), (S, 2)):
            raise PredictionError(f"focals: expected ({S},), ({S}, 1) or ({S}, 2), got {f.shape}")
        pp = (np.broadcast_to([W / 2.0, H / 2.0], (S, 2)) if outputs.get("pp") is None
              else to_numpy(outputs["pp"], "pp"))
        if pp.shape != (S, 2):
            raise PredictionError(f"pp: expected ({S}, 2) (cx, cy), got {pp.shape}")
        K = np.zeros((S, 3, 3))
        K[:, 0, 0], K[:, 1, 1] = f[:, 0], f[:, -1]
        K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = pp[:, 0], pp[:, 1], 1.0
    else:
        raise PredictionError("intrinsics: missing (scene.get_intrinsics() or 'focals' [+ 'pp'])")
    masks = outputs.get("masks")
    if masks is not None:
        masks = stack_views(masks, "masks", dtype=bool)
        if masks.shape != depth.shape:
            raise PredictionError(f"masks: expected shape {depth.shape}, got {masks.shape}")
    return build_prediction(It, K, depth, conf, valid=masks, lost=bad, frame_ids=frame_ids, backbone=backbone)


def prediction_from_mast3r(outputs: Mapping[str, Any], frame_ids: Sequence[int] | np.ndarray | None = None,
                           **kw: Any) -> Prediction:
    """:func:`prediction_from_dust3r` with ``backbone="mast3r"`` (same conventions)."""
    kw.setdefault("backbone", "mast3r")
    return prediction_from_dust3r(outputs, frame_ids, **kw)


def dust3r_outputs_from_scene(scene: Any, *, with_masks: bool = False) -> dict[str, Any]:
    """Read a DUSt3R ``PointCloudOptimizer`` (after ``compute_global_alignment``) into the mapping
    :func:`prediction_from_dust3r` takes: ``get_im_poses()``, ``get_intrinsics()`` (else
    ``get_focals()`` + ``get_principal_points()``), ``get_depthmaps()``, raw ``im_conf`` and, with
    ``with_masks``, ``get_masks()`` (``im_conf > min_conf_thr``)."""
    out: dict[str, Any] = {"cam2world": scene.get_im_poses(), "depthmaps": list(scene.get_depthmaps()),
                           "conf": list(scene.im_conf)}
    if hasattr(scene, "get_intrinsics"):
        out["intrinsics"] = scene.get_intrinsics()
    else:
        out["focals"] = scene.get_focals()
        out["pp"] = scene.get_principal_points()
    if with_masks:
        out["masks"] = list(scene.get_masks())
    return out


def mast3r_outputs_from_scene(scene: Any, *, clean_depth: bool = True, subsample: int = 8) -> dict[str, Any]:
    """Read a MASt3R ``SparseGA`` (result of ``sparse_global_alignment``) into the mapping of
    :func:`prediction_from_dust3r`: dense depth maps and raw confidences from
    ``get_dense_pts3d(clean_depth, subsample)``, ``get_im_poses()`` (camera-to-world) and the
    per-view ``intrinsics``."""
    _, depthmaps, confs = scene.get_dense_pts3d(clean_depth=clean_depth, subsample=subsample)
    return {"cam2world": scene.get_im_poses(), "intrinsics": list(scene.intrinsics),
            "depthmaps": list(depthmaps), "conf": list(confs)}
