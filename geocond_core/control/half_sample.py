"""Half-sample variances of bundle adjustment's relative poses: what the tuple's own points say.

Bundle adjustment's Hessian (:mod:`geocond_core.control.ba_covariance`) is the covariance for
independent, Gaussian pixel noise of one known variance. Real tracks break that: a few points carry
a pose, matches are wrong by more than noise, errors correlate along a track, so on real photos the
unit-noise covariance's NEES spans four decades between tuples of one scene (``scripts/ba_residual_probe.py``)
while the reprojection error stays within 0.1-0.2 px. Resampling the tracks measures the spread
they actually cause: BA is re-run on ``samples`` random halves of the tuple's tracks, and the mean
squared deviation of each half's relative pose from the full solution is the delete-half jackknife
estimate of the full solution's variance (Shao & Wu, "A General Theory for Jackknife Variance
Estimation", *Ann. Statist.* 17(3), 1989: for ``d = n / 2`` deleted of ``n`` the factor
``(n - d) / d`` is 1).

Convention: the five variances ``(rx, ry, rz, b1, b2)`` [rad^2] of the edge covariance
(:mod:`geocond_core.control.covariance`): the rotation about camera-i axes, the translation
direction in :func:`~geocond_core.control.covariance.tangent_basis` at the full solution's
direction, for the relative poses ``T_j inv(T_i)`` of the full solution. Scale-free (each half's
tuple scale drops out of rotations and directions).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from geocond_core.control.covariance import error_vectors, valid_ba_rows
from geocond_core.geometry import relative_poses

__all__ = ["HALF_SAMPLES", "MIN_HALF_SAMPLES", "half_sample_variances"]

#: halves drawn per tuple (each one bundle adjustment from the full solution)
HALF_SAMPLES = 8
#: fewer successful halves than this: no variance (NaN rows)
MIN_HALF_SAMPLES = 4


def half_sample_variances(result: Any, ba: Any, pairs: np.ndarray, *, samples: int = HALF_SAMPLES, seed: int = 0,
                          max_iterations: int = 20, loss: str = "huber", loss_scale_px: float = 2.0) -> np.ndarray:
    """Half-sample variances ``(P, 5)`` of the relative poses of ``pairs (P, 2)`` (indices into the tuple).

    ``result``: the tuple's :class:`~geocond_core.backbones.classical.ClassicalResult` (tracks, keypoints,
    the prediction's intrinsics and lost frames); ``ba``: its successful
    :class:`~geocond_core.control.refine.BAResult` (:func:`~geocond_core.control.refine.bundle_adjust`),
    whose poses and points start every half (its outlier points, NaN, stay out). Each half keeps a
    random half of the tracks (``seed``), holds frame 0 and is solved once (no outlier passes). Rows are
    NaN where a frame of the pair was not placed, where fewer than :data:`MIN_HALF_SAMPLES` halves
    succeeded, or where a variance is not positive.
    """
    from geocond_core.control.refine import bundle_adjust_tracks

    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    out = np.full((len(pairs), 5), np.nan)
    if samples < MIN_HALF_SAMPLES:
        raise ValueError(f"samples: expected >= {MIN_HALF_SAMPLES}, got {samples}")
    if not getattr(ba, "success", False) or not len(pairs):
        return out
    pred = result.prediction
    keypoints = [f.keypoints for f in result.features]
    points = np.asarray(ba.points3d, np.float64)
    alive = np.flatnonzero(np.isfinite(points).all(1))
    if len(alive) < 6:  # halves of at least 3 points, the fewest bundle_adjust_tracks adjusts
        return out
    T_full = relative_poses(ba.extrinsics, pairs)
    rng = np.random.default_rng(seed)
    dev = []
    for _ in range(int(samples)):
        keep = np.sort(rng.permutation(alive)[: len(alive) // 2])
        half = bundle_adjust_tracks(ba.extrinsics, ba.intrinsics, keypoints, result.tracks[keep], result.observed[keep],
                                    points[keep], (pred.H, pred.W), registered=~pred.lost,
                                    max_iterations=max_iterations, max_passes=1, loss=loss,
                                    loss_scale_px=loss_scale_px)
        if half.success:
            phi, delta = error_vectors(T_full, relative_poses(half.extrinsics, pairs))
            dev.append(np.column_stack([phi, delta]))
    if len(dev) < MIN_HALF_SAMPLES:
        return out
    var = np.mean(np.stack(dev) ** 2, axis=0)
    placed = ~np.asarray(pred.lost, bool)
    ok = placed[pairs[:, 0]] & placed[pairs[:, 1]] & valid_ba_rows(var)
    out[ok] = var[ok]
    return out
