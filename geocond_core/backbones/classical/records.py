"""Records of the classical backbone: per-frame features, per-pair two-view geometry, the full run result (prediction + structure), and the observation arrays of tracks."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from geocond_core.geometry import make_se3
from geocond_core.prediction import Prediction
from geocond_core.geometry.two_view import normalise_pixels

__all__ = ["ClassicalResult", "FrameFeatures", "TwoViewGeometry"]


@dataclass(frozen=True, eq=False)
class FrameFeatures:
    """Local features of one frame.

    Attributes:
        keypoints: ``(N, 2)`` float64 pixel coordinates ``(u, v)``, OpenCV convention (pixel
            centres on integers).
        descriptors: ``(N, D)`` float32, L2-normalised rows (LightGlue: raw descriptors).
        extra: backend-specific data (e.g. LightGlue feature dict), or ``None``.
    """

    keypoints: np.ndarray
    descriptors: np.ndarray
    extra: Any = None

    @property
    def n(self) -> int:
        return int(self.keypoints.shape[0])


@dataclass(frozen=True, eq=False)
class TwoViewGeometry:
    """Independent two-view estimate for the ordered pair (i, j) of a tuple.

    Attributes:
        i, j: frame indices within the tuple (points of i play the role of "image 1").
        matches: ``(M, 2)`` int64 keypoint indices ``(k_i, k_j)``.
        inliers: ``(M,)`` bool, inliers of the refined essential matrix *and* cheiral.
        num_matches, num_inliers: counts (E inliers, before the cheirality test).
        inlier_ratio: ``num_inliers / num_matches`` (0 when there are no matches).
        rotation, translation: ``R_ij (3, 3)``, unit ``t_ij (3,)`` mapping camera i to camera j
            (``T_ij = T_j inv(T_i)`` convention); identity / zeros when not ``ok``.
        median_flow_px: median displacement of the matched keypoints (pixels).
        median_parallax_deg: median rotation-compensated bearing angle ``angle(x_j, R_ij x_i)``
            of the used inliers (a triangulation-angle proxy; NaN when not ``ok``).
        ok: whether the pair carries a usable relative pose.
        reason: why not (empty when ``ok``).
    """

    i: int
    j: int
    matches: np.ndarray
    inliers: np.ndarray
    num_matches: int
    num_inliers: int
    inlier_ratio: float
    rotation: np.ndarray
    translation: np.ndarray
    median_flow_px: float
    ok: bool
    reason: str = ""
    median_parallax_deg: float = float("nan")

    @property
    def pose(self) -> np.ndarray:
        """``T_ij`` as a ``(4, 4)`` matrix (unit translation)."""
        return make_se3(self.rotation, self.translation)


@dataclass(frozen=True, eq=False)
class ClassicalResult:
    """Full output of :meth:`ClassicalBackbone.run`: the ``Prediction`` plus the structure.

    Attributes:
        prediction: the :class:`~geocond_core.prediction.Prediction`.
        features: per-frame :class:`FrameFeatures` (tuple of S).
        tracks: ``(T, S)`` int64 keypoint index of track t in frame s, -1 where absent.
        observed: ``(T, S)`` bool, observations used for the point (registered frame,
            reprojection error <= ``max_reproj_px``); what bundle adjustment should use.
        points3d: ``(T, 3)`` float64 world (= frame-0 camera) coordinates in the prediction's
            scale; NaN where ``~point_valid``.
        point_valid: ``(T,)`` bool, triangulated from >= 2 observations and cheiral.
        reprojection_error: ``(T,)`` RMS reprojection error in pixels (NaN if not valid).
        two_view: mapping ``(i, j) -> TwoViewGeometry`` for all i < j.
        reference: index of the reference frame paired with frame 0 (-1 if none).
        registration_order: frame indices in the order they were placed (0 first).
        scale: the factor the translations were divided by (median depth normalisation).
        timings: seconds per stage.
    """

    prediction: Prediction
    features: tuple[FrameFeatures, ...]
    tracks: np.ndarray
    observed: np.ndarray
    points3d: np.ndarray
    point_valid: np.ndarray
    reprojection_error: np.ndarray
    two_view: Mapping[tuple[int, int], TwoViewGeometry]
    reference: int
    registration_order: tuple[int, ...]
    scale: float
    timings: Mapping[str, float] = field(default_factory=dict)

    def observations(self, s: int) -> tuple[np.ndarray, np.ndarray]:
        """Track ids ``(n,)`` and pixel coordinates ``(n, 2)`` of the used observations of frame s."""
        t = np.flatnonzero(self.observed[:, s] & self.point_valid)
        return t, self.features[s].keypoints[self.tracks[t, s]]


def _track_observations(tracks: np.ndarray, feats: Sequence["FrameFeatures"],
                        K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-track observations: pixel ``uv`` and normalised ``xn``, both ``(T, S, 2)``, zero where
    track ``t`` is not seen in frame ``s`` (``tracks[t, s] < 0``)."""
    n_tr, S = tracks.shape
    uv = np.zeros((n_tr, S, 2))
    xn = np.zeros((n_tr, S, 2))
    for s in range(S):
        o = tracks[:, s] >= 0
        if o.any():
            uv[o, s] = feats[s].keypoints[tracks[o, s]]
            xn[o, s] = normalise_pixels(K[s], uv[o, s])
    return uv, xn
