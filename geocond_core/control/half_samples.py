"""Half-sample variances of bundle-adjusted poses (the REFINE action, :mod:`geocond_core.control.refine`).

BA's Hessian (:mod:`geocond_core.control.ba_covariance`) is the covariance for independent, Gaussian pixel
noise of one known variance. Real tracks break that: a few points carry a pose, matches are wrong by more than
noise, errors correlate along a track, so on real photos the unit-noise covariance's NEES spans four
decades between tuples of one scene (``scripts/ba_residual_probe.py``) while the reprojection error
stays within 0.1-0.2 px. Resampling the tracks measures the spread they actually cause: BA is re-run
on ``half_samples`` random halves of the final tracks (:func:`solve_halves`, called by
:func:`~geocond_core.control.refine.bundle_adjust_tracks`: each half a copy of the solved problem without the
other half's points, solved once from the solution), and the mean squared deviation of each half's relative
pose from the full solution is the delete-half jackknife estimate of the full solution's variance (Shao & Wu, "A
General Theory for Jackknife Variance Estimation", *Ann. Statist.* 17(3), 1989: for ``d = n / 2`` deleted of ``n``
the factor ``(n - d) / d`` is 1). Their convention: the five variances ``(rx, ry, rz, b1, b2)`` [rad^2] of the edge
covariance (:mod:`geocond_core.control.covariance`), the rotation about camera-i axes, the translation direction in
:func:`~geocond_core.control.covariance.tangent_basis` at the full solution's direction, for the relative poses
``T_j inv(T_i)`` of the full solution; scale-free (each half's tuple scale drops out of rotations and directions).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from geocond_core.geometry import relative_poses

__all__ = ["HALF_SAMPLES", "MIN_HALF_SAMPLES", "solve_halves", "half_sample_variances"]

#: halves the REFINE path and the table builder draw per tuple (``half_samples`` of
#: :func:`~geocond_core.control.refine.bundle_adjust_tracks`).
#: The mean of ``B`` squared deviations is itself an estimate with about ``B`` degrees of freedom (relative
#: std ``sqrt(2 / B)``), and a consumer's NEES under it is heavier-tailed than chi2 the fewer halves there are:
#: with 8 the rendered test split's 95 % coverage (rotation) ranged over 0.847-0.913 between draws of the
#: halves, with 32 over 0.907-0.913 (``scripts/half_sample_noise_probe.py``); each half costs about a quarter of
#: the BA it resamples (``benchmarks/bench_refine.py --covariance half_sample --half-samples B``)
HALF_SAMPLES = 32
#: fewer successful halves than this: no variance (NaN rows)
MIN_HALF_SAMPLES = 4


def half_sample_variances(ba: Any, pairs: np.ndarray) -> np.ndarray:
    """Half-sample variances ``(P, 5)`` of the relative poses of ``pairs (P, 2)`` (indices into the tuple):
    the mean squared deviation of each half's relative pose from the full solution
    (:attr:`~geocond_core.control.refine.BAResult.half_sample_extrinsics` of a
    :func:`~geocond_core.control.refine.bundle_adjust_tracks` run with ``half_samples``).

    Rows are NaN where BA failed or has no halves, where fewer than :data:`MIN_HALF_SAMPLES` halves
    solved, where a frame of the pair was not placed, or where a variance is not positive.
    """
    from geocond_core.control.covariance import error_vectors, valid_ba_rows  # (its import pulls numba in)

    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    out = np.full((len(pairs), 5), np.nan)
    halves = getattr(ba, "half_sample_extrinsics", None)
    if not getattr(ba, "success", False) or halves is None or len(halves) < MIN_HALF_SAMPLES or not len(pairs):
        return out
    T_full = relative_poses(ba.extrinsics, pairs)
    placed = np.isfinite(halves[0]).all(axis=(1, 2))
    ok = placed[pairs[:, 0]] & placed[pairs[:, 1]]
    if not ok.any():
        return out
    dev = []
    for E in halves:
        phi, delta = error_vectors(T_full[ok], relative_poses(E, pairs[ok]))
        dev.append(np.column_stack([phi, delta]))
    var = np.mean(np.stack(dev) ** 2, axis=0)
    good = valid_ba_rows(var)
    out[np.flatnonzero(ok)[good]] = var[good]
    return out


def solve_halves(pycolmap, rec, opts, config, pid: np.ndarray, alive: np.ndarray, frames: np.ndarray, S: int,
                 samples: int, seed: int) -> np.ndarray:
    """Camera-from-world poses ``(B, S, 4, 4)`` of the halves of ``alive`` tracks (point ids ``pid``) that
    solved (NaN rows: frames not in ``frames``): each a copy of the solved ``rec`` without the other half's
    points, adjusted once with ``opts`` / ``config``; halves drawn as ``permutation(alive)[: n // 2]``."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(samples):
        keep = np.zeros(len(pid), bool)
        keep[np.sort(rng.permutation(alive)[: len(alive) // 2])] = True
        half = pycolmap.Reconstruction(rec)
        for t in alive[~keep[alive]]:
            half.delete_point3D(int(pid[t]))
        summary = pycolmap.create_default_bundle_adjuster(opts, config, half).solve()
        if hasattr(summary, "is_solution_usable") and not summary.is_solution_usable():
            continue
        E = np.full((S, 4, 4), np.nan)
        for s in frames:
            E[s] = np.eye(4)
            E[s, :3, :] = half.image(int(s) + 1).cam_from_world().matrix()
        if np.isfinite(E[frames]).all():
            out.append(E)
    return np.stack(out) if out else np.zeros((0, S, 4, 4))
