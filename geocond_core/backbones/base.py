"""The backbone protocol every adapter implements, and its feature-caching extension.

A *backbone* maps a tuple of S images to a :class:`~geocond_core.prediction.Prediction`:

* ``images``: S arrays ``(H, W, 3)`` RGB (or ``(H, W)`` grey) uint8, all the same size;
* ``intrinsics``: ``(S, 3, 3)`` (or a shared ``(3, 3)``) pinhole matrices in pixels, OpenCV
  convention (pixel centres on integers);
* ``frame_ids``: ``(S,)`` unique integers (default ``0 .. S-1``).

The prediction's extrinsics are camera-from-world, anchored on the tuple's first frame.

Teachers (orbit variance, cycle residuals), refinement and the table builder accept any
:class:`Backbone`. A :class:`FeatureCachingBackbone` additionally exposes its stages, because its
per-frame features and per-pair matches do not depend on the frame order: they are computed once
and reused by every permutation of the orbit teacher and every prefix of a capture sequence, its
independent two-view estimates give the cycle residuals without extra passes, and its run result
carries the tracks bundle adjustment starts from. The classical backbones implement it.
"""

from __future__ import annotations

from typing import Any, Mapping, Protocol, Sequence, runtime_checkable

import numpy as np

from geocond_core.prediction import Prediction

__all__ = ["Backbone", "FeatureCachingBackbone", "CachedRun", "PairEstimate"]


@runtime_checkable
class Backbone(Protocol):
    """``backbone(images, intrinsics, frame_ids) -> Prediction`` (conventions: module docstring)."""

    def __call__(self, images: Sequence[np.ndarray], intrinsics: np.ndarray,
                 frame_ids: Sequence[int] | np.ndarray | None = None) -> Prediction: ...


class PairEstimate(Protocol):
    """An independent two-view estimate of pair (i, j): ``T_ij`` rotation ``(3, 3)`` and unit
    translation ``(3,)`` (camera i -> camera j), valid when ``ok``."""

    ok: bool
    rotation: np.ndarray
    translation: np.ndarray
    num_inliers: int
    inlier_ratio: float


class CachedRun(Protocol):
    """A run's result: the prediction plus the structure bundle adjustment starts from
    (:func:`geocond_core.control.refine.bundle_adjust`): per-frame features, tracks ``(T, S)``,
    the observations used ``(T, S)``, points ``(T, 3)`` and the pairs' two-view estimates."""

    prediction: Prediction
    features: tuple[Any, ...]
    tracks: np.ndarray
    observed: np.ndarray
    points3d: np.ndarray
    point_valid: np.ndarray
    two_view: Mapping[tuple[int, int], PairEstimate]


@runtime_checkable
class FeatureCachingBackbone(Backbone, Protocol):
    """A :class:`Backbone` whose features and matches are independent of the frame order."""

    def validate_inputs(self, images: Sequence[np.ndarray], intrinsics: np.ndarray,
                        frame_ids: Sequence[int] | np.ndarray | None) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
        """The checked tuple: images, ``(S, 3, 3)`` intrinsics, ``(S,)`` frame ids (raises ``ValueError``)."""
        ...

    def extract(self, images: Sequence[np.ndarray]) -> list[Any]:
        """Per-frame features, in the order of ``images``."""
        ...

    def match(self, f1: Any, f2: Any) -> np.ndarray:
        """Putative matches ``(M, 2)`` (keypoint in frame 1, keypoint in frame 2)."""
        ...

    def run(self, images: Sequence[np.ndarray], intrinsics: np.ndarray, frame_ids: Sequence[int] | np.ndarray | None = None,
            *, features: Sequence[Any] | None = None,
            matches: Mapping[tuple[int, int], np.ndarray] | None = None) -> CachedRun:
        """Run on a tuple reusing precomputed ``features`` / ``matches`` (``{(i, j): (M, 2)}``, i < j)."""
        ...

    def two_view(self, f1: Any, f2: Any, K1: np.ndarray, K2: np.ndarray, *, i: int = 0, j: int = 1,
                 matches: np.ndarray | None = None) -> PairEstimate:
        """The independent two-view estimate of one pair."""
        ...
