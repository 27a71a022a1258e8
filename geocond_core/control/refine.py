"""Light bundle adjustment of one tuple from the backbone's own tracks (the REFINE action).

Joint refinement of camera poses and 3-D points minimising the (robustified) reprojection
error (Triggs et al., *Bundle Adjustment -- A Modern Synthesis*, 2000), solved with pycolmap
4.2.1 / Ceres (Levenberg-Marquardt, Schur complement). Used for the REFINE decision and to
build the gate target ``1[e_BA < e_FF]``.

Conventions:

* Extrinsics camera-from-world ``(S, 4, 4)`` float64; intrinsics ``(S, 3, 3)`` in image pixels
  with pixel centres on integers (OpenCV). pycolmap puts pixel centres at +0.5, so keypoints
  and principal points are shifted by +0.5 on the way in (and nothing comes back in pixels).
  Zero skew is required (COLMAP ``PINHOLE`` model).
* Gauge: frame ``fixed_frame`` (default 0, the tuple's anchor) is held constant; the remaining
  1-D scale freedom is left to the damping of LM and removed afterwards: translations and
  points are scaled about the world origin so that the median depth of the points seen by the
  fixed frame equals its value before BA (the backbone's normalisation, median depth in frame
  0 = 1, is thus kept; the fixed frame stays constant when it sits at the origin, as the
  anchor does). Relative rotations and translation directions, which the pose error
  measures, do not depend on this.
* Intrinsics are fixed by default (``refine_intrinsics=False``); with ``True`` focal lengths
  are refined (principal point kept).
* Lost frames (not registered) are left out and keep their placeholder pose.
* Reprojection errors are reported as the mean per-observation pixel error over the
  observations of the final pass, before and after (``reprojection_error_before/after``).
* Outliers: COLMAP's residual is zero for a point behind a camera, so on ill-conditioned
  (low-parallax) tuples a long LM step can throw points behind their cameras. After each pass
  points with such an observation or with an error > ``outlier_px`` are deleted and BA
  continues from the current state (at most ``max_passes`` passes), as in COLMAP's
  adjust-filter-adjust loop.
* Collapse: on a near-degenerate tuple LM can slide into another reconstruction (the baseline shrunk
  to nothing, most points then outliers) in which the few points left fit; its poses are not a
  refinement of the input. When the passes have deleted more than ``max_removed_fraction`` of the
  points BA started with (default: half), BA starts again from the input with ``retry_loss``
  (default Cauchy, which lets the far-off points pull less), and fails if that collapses too. On the
  rendered table cov-16, 4 of its 192 tuples collapsed with the Huber loss (59-99 % of the points
  deleted; the next worst tuple 19 %; ``scripts/ba_collapse_probe.py``); one of them had translation
  directions 167.5 deg off (median over its pairs) with the rotations right, and 6 deg off with the Cauchy
  retry; the two that collapse again are pure rotations
  (no direction to refine). Which tuples collapse turns on round-off (which points a pass deletes): on
  another host 1 of the 176 that BA adjusts did, a pure rotation.

Half-sample variances of the refined poses: :mod:`geocond_core.control.half_samples` (``half_samples`` of
:func:`bundle_adjust_tracks` solves the halves, :func:`~geocond_core.control.half_samples.half_sample_variances`
reads them).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import NamedTuple, Sequence

import numpy as np

from geocond_core.control.half_samples import HALF_SAMPLES, half_sample_variances, solve_halves
from geocond_core.geometry import relative_poses, reprojection_errors
from geocond_core.prediction import Prediction

__all__ = ["BAResult", "bundle_adjust", "bundle_adjust_tracks", "mean_reprojection_error", "refine_from_images",
           "refine_edges", "RefinedEdges"]

_LOSSES = ("trivial", "huber", "cauchy", "soft_l1")


@dataclass(frozen=True, eq=False)
class BAResult:
    """Outcome of :func:`bundle_adjust`.

    Attributes:
        extrinsics: ``(S, 4, 4)`` refined camera-from-world poses (FF scale convention).
        points3d: ``(T, 3)`` refined points in the same frame and scale (NaN where unused).
        intrinsics: ``(S, 3, 3)`` intrinsics after BA (unchanged unless refined).
        reprojection_error_before, reprojection_error_after: mean pixel error of the
            observations in BA (NaN when nothing was adjusted).
        num_observations, num_points, num_frames: problem size.
        time_s: wall time of building + solving, seconds.
        success: whether BA ran and Ceres reported a usable solution.
        message: reason when not ``success``; on success, empty unless BA collapsed and started again
            (``retry_loss`` of :func:`bundle_adjust_tracks`).
        num_removed_points: points dropped as outliers between passes.
        prediction: the input prediction with refined extrinsics (``None`` if not given);
            depth / confidence are the feed-forward ones.
    """

    extrinsics: np.ndarray
    points3d: np.ndarray
    intrinsics: np.ndarray
    reprojection_error_before: float
    reprojection_error_after: float
    num_observations: int
    num_points: int
    num_frames: int
    time_s: float
    success: bool
    message: str = ""
    num_removed_points: int = 0
    prediction: Prediction | None = None
    relative_covariance: np.ndarray | None = None
    half_sample_extrinsics: np.ndarray | None = None


def _reprojection(E, K, keypoints, tr, ob, X) -> tuple[np.ndarray, np.ndarray]:
    """Pixel errors and depths ``(T, S)`` of the observed entries ``ob`` of tracks ``tr`` (inf / -1 elsewhere)."""
    T_, S = tr.shape
    uv = np.full((T_, S, 2), np.nan)
    for s in range(S):
        t = np.flatnonzero(ob[:, s] & (tr[:, s] >= 0))
        uv[t, s] = np.asarray(keypoints[s])[tr[t, s]]
    err, z = reprojection_errors(X, uv, E, K)
    seen = ob & (tr >= 0)
    return np.where(seen, err, np.inf), np.where(seen, z, -1.0)


def mean_reprojection_error(
    extrinsics: np.ndarray,
    intrinsics: np.ndarray,
    keypoints: Sequence[np.ndarray],
    tracks: np.ndarray,
    observed: np.ndarray,
    points3d: np.ndarray,
) -> float:
    """Mean pixel reprojection error over the ``observed`` entries of ``tracks``.

    Args:
        extrinsics: ``(S, 4, 4)``; intrinsics: ``(S, 3, 3)``.
        keypoints: S arrays ``(N_s, 2)`` of pixel coordinates (OpenCV convention).
        tracks: ``(T, S)`` keypoint index per frame (-1 absent); observed: ``(T, S)`` bool.
        points3d: ``(T, 3)``.
    """
    tr = np.asarray(tracks)
    ob = np.asarray(observed, bool) & (tr >= 0)
    err, _ = _reprojection(np.asarray(extrinsics, np.float64), np.asarray(intrinsics, np.float64),
                           keypoints, tr, ob, np.asarray(points3d, np.float64))
    e = err[ob]
    return float(np.mean(e)) if e.size else float("nan")


def bundle_adjust_tracks(
    extrinsics: np.ndarray,
    intrinsics: np.ndarray,
    keypoints: Sequence[np.ndarray],
    tracks: np.ndarray,
    observed: np.ndarray,
    points3d: np.ndarray,
    image_size: tuple[int, int],
    *,
    registered: np.ndarray | None = None,
    fixed_frame: int = 0,
    refine_intrinsics: bool = False,
    loss: str = "huber",
    loss_scale_px: float = 2.0,
    max_iterations: int = 50,
    outlier_px: float = 4.0,
    max_passes: int = 3,
    max_removed_fraction: float = 0.5,
    retry_loss: str | None = "cauchy",
    function_tolerance: float = 1e-6,
    num_threads: int = 1,
    covariance: bool = False,
    half_samples: int = 0,
    half_sample_seed: int = 0,
    half_sample_iterations: int = 20,
) -> BAResult:
    """Bundle-adjust poses and points given tracks (backbone-agnostic core of :func:`bundle_adjust`).

    Args:
        extrinsics: ``(S, 4, 4)`` initial camera-from-world poses.
        intrinsics: ``(S, 3, 3)`` pinhole matrices (pixels, zero skew).
        keypoints: S arrays ``(N_s, 2)`` pixel coordinates (OpenCV convention).
        tracks: ``(T, S)`` int keypoint index of each track per frame, -1 where absent.
        observed: ``(T, S)`` bool observations to use.
        points3d: ``(T, 3)`` initial points (rows with NaN are skipped).
        image_size: ``(H, W)``.
        registered: ``(S,)`` bool frames to adjust (default all); others keep their pose.
        fixed_frame: frame held constant (gauge); must be registered.
        refine_intrinsics: also refine focal lengths.
        loss: robust loss ``"trivial" | "huber" | "cauchy" | "soft_l1"`` with scale ``loss_scale_px``.
        max_iterations: Ceres iteration cap.
        outlier_px: after a pass, points with an observation behind its camera or reprojecting
            worse than this are deleted and BA continues from the current state.
        max_passes: maximum number of such passes.
        max_removed_fraction: when the passes have deleted more than this fraction of the points BA
            started with (it found another reconstruction, not a refinement), BA starts again from the
            input with ``retry_loss`` (None: fails at once) and fails if that collapses too.
        retry_loss: the robust loss of that second start.
        function_tolerance: Ceres relative cost-decrease tolerance (the free scale direction
            keeps the gradient criterion from triggering).
        num_threads: Ceres threads.
        covariance: also estimate the relative-pose covariances of the solution
            (:attr:`BAResult.relative_covariance`, see :func:`_relative_covariances`).
        half_samples: also solve this many random halves of the final tracks (``half_sample_seed``), each
            from the solution, once (no outlier passes, at most ``half_sample_iterations`` iterations):
            :attr:`BAResult.half_sample_extrinsics` ``(B, S, 4, 4)`` of the halves that succeeded (NaN for
            frames not registered), read by :func:`half_sample_variances`.
    """
    import pycolmap

    t0 = time.perf_counter()
    E = np.array(extrinsics, dtype=np.float64)
    K = np.array(intrinsics, dtype=np.float64)
    S = E.shape[0]
    if E.shape != (S, 4, 4) or S < 2:
        raise ValueError(f"extrinsics: expected shape (S >= 2, 4, 4), got {E.shape}")
    if K.shape != (S, 3, 3):
        raise ValueError(f"intrinsics: expected shape ({S}, 3, 3), got {K.shape}")
    if np.abs(K[:, 0, 1]).max() > 1e-9:
        raise ValueError("intrinsics: non-zero skew is not supported by the PINHOLE model")
    tr = np.asarray(tracks)
    if tr.ndim != 2 or tr.shape[1] != S:
        raise ValueError(f"tracks: expected shape (T, {S}), got {tr.shape}")
    ob = np.asarray(observed, dtype=bool)
    if ob.shape != tr.shape:
        raise ValueError(f"observed: expected shape {tr.shape}, got {ob.shape}")
    X = np.array(points3d, dtype=np.float64)
    if X.shape != (tr.shape[0], 3):
        raise ValueError(f"points3d: expected shape ({tr.shape[0]}, 3), got {X.shape}")
    if len(keypoints) != S:
        raise ValueError(f"keypoints: expected {S} arrays, got {len(keypoints)}")
    reg = np.ones(S, bool) if registered is None else np.asarray(registered, dtype=bool)
    if reg.shape != (S,):
        raise ValueError(f"registered: expected shape ({S},), got {reg.shape}")
    if not 0 <= fixed_frame < S:
        raise ValueError(f"fixed_frame: expected in [0, {S}), got {fixed_frame}")
    if loss not in _LOSSES:
        raise ValueError(f"loss: expected one of {_LOSSES}, got {loss!r}")
    if not 0.0 <= max_removed_fraction <= 1.0:
        raise ValueError(f"max_removed_fraction: expected in [0, 1], got {max_removed_fraction}")
    if retry_loss is not None and retry_loss not in _LOSSES:
        raise ValueError(f"retry_loss: expected one of {_LOSSES} or None, got {retry_loss!r}")
    H, W = int(image_size[0]), int(image_size[1])

    use = ob & (tr >= 0) & reg[None, :] & np.isfinite(X).all(1)[:, None]
    use &= (use.sum(1) >= 2)[:, None]
    frames = np.flatnonzero(reg)

    def _fail(msg: str, u: np.ndarray, removed: int = 0) -> BAResult:
        b = mean_reprojection_error(E, K, keypoints, tr, u, X)
        return BAResult(E, X, K, b, b, int(u.sum()), int(u.any(1).sum()), int(reg.sum()),
                        time.perf_counter() - t0, False, msg, num_removed_points=removed)

    if not reg[fixed_frame]:
        return _fail(f"fixed frame {fixed_frame} is not registered", use)
    if reg.sum() < 2 or use.any(1).sum() < 3:
        return _fail(f"nothing to adjust ({int(reg.sum())} registered frames, {int(use.any(1).sum())} points)", use)

    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = bool(refine_intrinsics)
    opts.refine_principal_point = False
    opts.refine_extra_params = False
    opts.print_summary = False
    ceres = opts.ceres
    ceres.loss_function_type = {
        "trivial": pycolmap.LossFunctionType.TRIVIAL, "huber": pycolmap.LossFunctionType.HUBER,
        "cauchy": pycolmap.LossFunctionType.CAUCHY, "soft_l1": pycolmap.LossFunctionType.SOFT_L1,
    }[loss]
    ceres.loss_function_scale = float(loss_scale_px)
    ceres.solver_options.max_num_iterations = int(max_iterations)
    ceres.solver_options.num_threads = int(num_threads)
    ceres.solver_options.function_tolerance = float(function_tolerance)

    rec = pycolmap.Reconstruction()
    for s in frames:
        cam = pycolmap.Camera(
            model="PINHOLE", width=W, height=H, camera_id=int(s) + 1,
            params=[K[s, 0, 0], K[s, 1, 1], K[s, 0, 2] + 0.5, K[s, 1, 2] + 0.5],
        )
        rec.add_camera_with_trivial_rig(cam)
        kp = np.asarray(keypoints[s], dtype=np.float64).reshape(-1, 2) + 0.5
        img = pycolmap.Image(name=f"f{s}", keypoints=kp, camera_id=int(s) + 1, image_id=int(s) + 1)
        rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(E[s, :3, :]))
    pid = -np.ones(tr.shape[0], np.int64)
    for t in np.flatnonzero(use.any(1)):
        fs = np.flatnonzero(use[t])
        track = pycolmap.Track([pycolmap.TrackElement(int(s) + 1, int(tr[t, s])) for s in fs])
        pid[t] = rec.add_point3D(X[t], track)
    config = pycolmap.BundleAdjustmentConfig()
    for s in frames:
        config.add_image(int(s) + 1)
    config.set_constant_rig_from_world_pose(int(fixed_frame) + 1)
    if not refine_intrinsics:
        for s in frames:
            config.set_constant_cam_intrinsics(int(s) + 1)

    def _read() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        E2 = E.copy()
        for s in frames:
            E2[s, :3, :] = rec.image(int(s) + 1).cam_from_world().matrix()
            U, _, Vt = np.linalg.svd(E2[s, :3, :3])  # re-orthonormalise (quaternion round-off)
            E2[s, :3, :3] = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
        X2 = np.full_like(X, np.nan)
        for t in np.flatnonzero(use.any(1)):
            X2[t] = rec.point3D(int(pid[t])).xyz
        K2 = K.copy()
        for s in frames:
            p = rec.camera(int(s) + 1).params
            K2[s, 0, 0], K2[s, 1, 1] = p[0], p[1]
        return E2, X2, K2

    # COLMAP gives a zero residual to points behind a camera, so a long LM step can throw an
    # ill-conditioned (low-parallax) point behind its cameras. After each pass such points, and
    # points left with an error > outlier_px, are deleted and BA continues (adjust-filter-adjust).
    removed, started = 0, int(use.any(1).sum())
    for _ in range(max(1, int(max_passes))):
        summary = pycolmap.create_default_bundle_adjuster(opts, config, rec).solve()
        usable = bool(summary.is_solution_usable()) if hasattr(summary, "is_solution_usable") else True
        E2, X2, K2 = _read()
        if not (usable and np.isfinite(E2).all()):
            return _fail("Ceres returned no usable solution", use, removed)
        err, z = _reprojection(E2, K2, keypoints, tr, use, X2)
        bad = (use & ((z <= 0) | (err > outlier_px))).any(1)
        if not bad.any():
            break
        for t in np.flatnonzero(bad):
            rec.delete_point3D(int(pid[t]))
        use = use & ~bad[:, None]
        removed += int(bad.sum())
        if removed > max_removed_fraction * started:
            collapse = (f"the {loss} loss's passes removed {removed} of the {started} points as outliers (more than "
                        f"max_removed_fraction {max_removed_fraction:g}): not a refinement of the input")
            if retry_loss is None or retry_loss == loss:
                return _fail(collapse, use, removed)
            retry = bundle_adjust_tracks(
                extrinsics, intrinsics, keypoints, tracks, observed, points3d, image_size, registered=registered,
                fixed_frame=fixed_frame, refine_intrinsics=refine_intrinsics, loss=retry_loss,
                loss_scale_px=loss_scale_px, max_iterations=max_iterations, outlier_px=outlier_px,
                max_passes=max_passes, max_removed_fraction=max_removed_fraction, retry_loss=None,
                function_tolerance=function_tolerance, num_threads=num_threads, covariance=covariance,
                half_samples=half_samples, half_sample_seed=half_sample_seed,
                half_sample_iterations=half_sample_iterations)
            return replace(retry, time_s=time.perf_counter() - t0,
                           message=f"{collapse}; {'solved' if retry.success else 'then'} with the {retry_loss} loss"
                                   + ("" if retry.success else f": {retry.message}"))
        if use.any(1).sum() < 3:
            return _fail("too few points left after removing outliers", use, removed)
    else:
        E2, X2, K2 = _read()
    before = mean_reprojection_error(E, K, keypoints, tr, use, X)
    after = mean_reprojection_error(E2, K2, keypoints, tr, use, X2)
    rel_cov = None
    if covariance:  # the problem at the solution, built anew (not solved)
        rel_cov = _relative_covariances(pycolmap, rec, pycolmap.create_default_ceres_bundle_adjuster(opts, config, rec),
                                        frames, S, fixed_frame)

    # remove the scale drift of the free gauge direction: scale about the world origin so the
    # median depth of the points seen by the fixed frame is what it was before BA.
    sel = use[:, fixed_frame]
    z_b = (X[sel] @ E[fixed_frame, :3, :3].T + E[fixed_frame, :3, 3])[:, 2]
    z_a = (X2[sel] @ E2[fixed_frame, :3, :3].T + E2[fixed_frame, :3, 3])[:, 2]
    k = float(np.median(z_a) / np.median(z_b)) if z_b.size and np.median(z_b) > 0 and np.median(z_a) > 0 else 1.0
    if k != 1.0:
        E2[frames, :3, 3] /= k
        X2 = X2 / k
        if rel_cov is not None:  # translations scaled by 1 / k
            rel_cov[..., 3:, :] /= k
            rel_cov[..., :, 3:] /= k
    halves = None
    if half_samples:  # from the normalised solution, as a new problem of the half would start
        rec.transform(pycolmap.Sim3d(1.0 / k, pycolmap.Rotation3d(), np.zeros(3)))
        opts.ceres.solver_options.max_num_iterations = int(half_sample_iterations)
        halves = solve_halves(pycolmap, rec, opts, config, pid, np.flatnonzero(use.any(1)), frames, S,
                               int(half_samples), int(half_sample_seed))
    E2[~reg] = E[~reg]
    E2[:, 3] = (0.0, 0.0, 0.0, 1.0)
    return BAResult(E2, X2, K2, before, after, int(use.sum()), int(use.any(1).sum()), int(reg.sum()),
                    time.perf_counter() - t0, True, "", num_removed_points=removed, relative_covariance=rel_cov,
                    half_sample_extrinsics=halves)


def _relative_covariances(pycolmap, rec, adjuster, frames: np.ndarray, S: int, fixed_frame: int) -> np.ndarray | None:
    """``(S, S, 6, 6)`` covariance of each ``j_from_i`` of the solution (NaN where unavailable; None when
    the estimation fails) for unit pixel noise, tangent ``(d, dt)`` ordered rotation first:
    ``R_est = Exp(d) R_true`` (``d`` a rotation vector [rad], camera-j axes), ``t_est = t_true + dt``
    (camera-j axes, the units of the reconstruction).

    ``pycolmap.estimate_ba_covariance`` (Schur complement, points eliminated; the free scale
    direction is damped, so only its radial part along ``t`` is huge) gives the rotation in Ceres'
    quaternion tangent, half the rotation vector: the rotation rows / columns are doubled here
    (checked by Monte Carlo in ``tests/core/control/test_refine.py``).
    """
    opts = pycolmap.BACovarianceOptions()
    opts.params = pycolmap.BACovarianceOptionsParams.POSES
    est = pycolmap.estimate_ba_covariance(opts, rec, adjuster)
    if est is None:
        return None
    zero = np.zeros((6, 6))

    def cross(a: int, b: int) -> np.ndarray | None:  # frames a, b; the fixed frame has none
        if fixed_frame in (a, b):
            return zero
        c = est.get_cam_cov_from_world(a + 1) if a == b else est.get_cam_cross_cov_from_world(a + 1, b + 1)
        return None if c is None else np.asarray(c, np.float64)

    out = np.full((S, S, 6, 6), np.nan)
    for i in map(int, frames):
        for j in map(int, frames):
            blocks = [cross(i, i), cross(i, j), cross(j, i), cross(j, j)]
            if i == j or any(c is None or c.shape != (6, 6) for c in blocks):
                continue
            out[i, j] = pycolmap.get_covariance_for_relative_rigid3d(
                rec.image(i + 1).cam_from_world(), rec.image(j + 1).cam_from_world(), np.block([blocks[:2], blocks[2:]]))
    half = np.array([2.0, 2.0, 2.0, 1.0, 1.0, 1.0])  # quaternion tangent -> rotation vector
    return out * half[:, None] * half[None, :]


def bundle_adjust(result, **kwargs) -> BAResult:
    """Bundle-adjust a :class:`~geocond_core.backbones.classical.ClassicalResult`.

    Uses the result's tracks, used observations and points; the refined poses are also
    returned as ``BAResult.prediction`` (the FF prediction with ``extrinsics`` replaced, its
    ``iterations[-1]`` updated accordingly). Keyword arguments go to :func:`bundle_adjust_tracks`.
    """
    pred: Prediction = result.prediction
    ba = bundle_adjust_tracks(
        pred.extrinsics, pred.intrinsics, [f.keypoints for f in result.features], result.tracks,
        result.observed, result.points3d, (pred.H, pred.W), registered=~pred.lost, **kwargs,
    )
    refined = pred.replace(extrinsics=ba.extrinsics) if ba.success else pred
    return BAResult(**{**ba.__dict__, "prediction": refined})


def refine_from_images(images: Sequence[np.ndarray], intrinsics: np.ndarray, frame_ids: Sequence[int] | np.ndarray,
                       backbone=None, **kwargs) -> BAResult:
    """Refine a tuple from its images alone: classical tracks + bundle adjustment.

    The REFINE action of the ROS predictor, which sees images and any backbone's output but not
    that backbone's internals: the classical front-end (``backbone``, default
    :class:`~geocond_core.backbones.classical.ClassicalBackbone`) builds tracks and an initial
    reconstruction anchored on frame 0, and :func:`bundle_adjust` refines it. For the classical
    backbone this is exactly its feed-forward pass followed by BA, as in the training table.
    Refined poses are in that reconstruction's frame and scale (relative rotations and
    translation directions are what consumers compare).
    """
    from geocond_core.backbones.classical import ClassicalBackbone

    backbone = backbone or ClassicalBackbone()
    result = backbone.run(list(images), intrinsics, frame_ids)
    return bundle_adjust(result, **kwargs)


class RefinedEdges(NamedTuple):
    """What :func:`refine_edges` returns for one tuple's ``P`` edges."""

    #: ``(P, 4, 4)`` the bundle-adjusted ``j_from_i`` where refined, rescaled to the feed-forward
    #: translation length (only directions are comparable), the feed-forward pose elsewhere
    T_refined: np.ndarray
    #: ``(P,)`` bool: BA succeeded and placed both frames
    refined: np.ndarray
    #: ``(P, 5)`` the variances of the refined poses that were asked for (NaN elsewhere)
    ba_var: np.ndarray
    #: whether BA ran and solved (:attr:`BAResult.success`)
    success: bool
    #: what BA said: empty after a clean solve, else why it failed or that it started again
    #: (:attr:`BAResult.message`)
    message: str


def refine_edges(images: Sequence[np.ndarray], intrinsics: np.ndarray, frame_ids: Sequence[int] | np.ndarray,
                 pairs: np.ndarray, T_ff: np.ndarray, *, covariance: bool | str | None = False,
                 backbone=None, half_samples: int | None = None) -> RefinedEdges:
    """The REFINE action on one tuple's edges: :func:`refine_from_images`, then each edge's pose.

    ``pairs (P, 2)`` indices into the tuple, ``T_ff (P, 4, 4)`` their feed-forward ``j_from_i``.
    Returns :class:`RefinedEdges`: ``T_refined (P, 4, 4)``: the bundle-adjusted relative pose of every
    edge whose two frames BA placed, rescaled to the feed-forward translation length, the feed-forward
    pose elsewhere; ``refined (P,)`` bool; ``ba_var (P, 5)``: the variances of the refined
    poses that ``covariance`` names (a key of :data:`geocond_core.control.covariance.BA_SOURCES`;
    ``True``: ``"hessian"``, BA's own for unit pixel noise,
    :func:`geocond_core.control.ba_covariance.pair_ba_variances`; ``"half_sample"``:
    :func:`half_sample_variances` of ``half_samples`` halves, None: :data:`HALF_SAMPLES`; ``False`` / ``None``:
    none), NaN elsewhere;
    ``success`` and ``message``: BA's (:class:`BAResult`).
    """
    from geocond_core.control.covariance import BA_SOURCES

    kind = "hessian" if covariance is True else (covariance or None)
    if kind is not None and kind not in BA_SOURCES:
        raise ValueError(f"covariance: expected one of {list(BA_SOURCES)}, True, False or None, got {covariance!r}")
    pairs = np.asarray(pairs, np.int64)
    T_ref = np.array(T_ff, np.float64)
    refined = np.zeros(len(pairs), bool)
    ba_var = np.full((len(pairs), 5), np.nan)
    ba = refine_from_images(images, intrinsics, frame_ids, backbone=backbone, covariance=kind == "hessian",
                            half_samples=(HALF_SAMPLES if half_samples is None else int(half_samples))
                            if kind == "half_sample" else 0)
    if not (ba.success and ba.prediction is not None):
        return RefinedEdges(T_ref, refined, ba_var, False, ba.message or "bundle adjustment failed")
    placed = ~ba.prediction.lost
    refined = placed[pairs[:, 0]] & placed[pairs[:, 1]]
    T_ba = relative_poses(ba.extrinsics, pairs)
    if kind == "hessian":  # scale-free (rotation, direction): BA's own poses
        from geocond_core.control.ba_covariance import pair_ba_variances

        ba_var = np.where(refined[:, None], pair_ba_variances(ba.relative_covariance, pairs, T_ba), np.nan)
    elif kind == "half_sample":
        ba_var = np.where(refined[:, None], half_sample_variances(ba, pairs), np.nan)
    n_ff = np.linalg.norm(T_ref[:, :3, 3], axis=1)
    n_ba = np.linalg.norm(T_ba[:, :3, 3], axis=1)
    T_ba[:, :3, 3] *= np.where(n_ba > 0, n_ff / np.where(n_ba > 0, n_ba, 1.0), 0.0)[:, None]
    T_ref[refined] = T_ba[refined]
    return RefinedEdges(T_ref, refined, ba_var, True, ba.message)
