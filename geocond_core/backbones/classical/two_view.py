"""Step 3 of the classical backbone: the two-view geometry of a pair (USAC essential matrix, twisted-pair choice by bearing alignment, cheirality), and the minimal-solver estimate."""

from __future__ import annotations


import cv2
import numpy as np

from geocond_core.backbones.classical.records import FrameFeatures, TwoViewGeometry
from geocond_core.geometry.two_view import bearings, decompose_essential, normalise_pixels


__all__ = ["TwoViewStage"]


class TwoViewStage:
    """Step 3 of the classical backbone: the two-view geometry of a pair (USAC essential matrix, twisted-pair choice by bearing alignment, cheirality), and the minimal-solver estimate.

    A mixin of :class:`~geocond_core.backbones.classical.backbone.ClassicalBackbone`: it reads the
    backbone's settings (``self.min_inliers``, ``self.ransac_threshold_px``, ...) and holds no state.
    """

    def two_view(
        self,
        f1: FrameFeatures,
        f2: FrameFeatures,
        K1: np.ndarray,
        K2: np.ndarray,
        *,
        i: int = 0,
        j: int = 1,
        matches: np.ndarray | None = None,
    ) -> TwoViewGeometry:
        """Independent two-view geometry ``T_ij`` of a frame pair (module doc, step 3)."""
        m = self.match(f1, f2) if matches is None else np.asarray(matches, dtype=np.int64)
        M = int(m.shape[0])
        if M < 5:
            return self._empty_two_view(i, j, f"too few matches ({M})", m)
        u1 = f1.keypoints[m[:, 0]]
        u2 = f2.keypoints[m[:, 1]]
        flow = float(np.median(np.linalg.norm(u1 - u2, axis=1)))
        x1 = normalise_pixels(np.asarray(K1, np.float64), u1)
        x2 = normalise_pixels(np.asarray(K2, np.float64), u2)
        E, mask = self._find_essential(x1, x2, K1, K2, cv2.USAC_ACCURATE)
        if E is None:
            return self._empty_two_view(i, j, "essential matrix estimation failed", m, flow=flow)
        inl = mask.reshape(-1).astype(bool)
        n_in = int(inl.sum())
        b1, b2 = bearings(x1[inl]), bearings(x2[inl])
        R, t, cheiral = decompose_essential(E, b1, b2)
        used = np.zeros(M, bool)
        used[np.flatnonzero(inl)[cheiral]] = True
        ok = int(used.sum()) >= self.min_inliers
        par = float("nan")
        if ok:
            c = np.clip(np.sum((b1[cheiral] @ R.T) * b2[cheiral], 1), -1.0, 1.0)
            par = float(np.degrees(np.median(np.arccos(c))))
        return TwoViewGeometry(
            i=i, j=j, matches=m, inliers=used, num_matches=M, num_inliers=n_in,
            inlier_ratio=n_in / M, rotation=R if ok else np.eye(3), translation=t if ok else np.zeros(3),
            median_flow_px=flow, ok=ok, reason="" if ok else f"too few cheiral inliers ({int(used.sum())})",
            median_parallax_deg=par,
        )

    def minimal_two_view(self, f1: FrameFeatures, f2: FrameFeatures, K1: np.ndarray, K2: np.ndarray,
                         matches: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Minimal-solver relative pose ``(R_ij, unit t_ij)``: plain ``cv2.RANSAC`` 5-point E
        (best minimal model, no local optimisation), decomposed as in :meth:`two_view`."""
        m = np.asarray(matches, dtype=np.int64)
        if m.shape[0] < 5:
            return None
        x1 = normalise_pixels(np.asarray(K1, np.float64), f1.keypoints[m[:, 0]])
        x2 = normalise_pixels(np.asarray(K2, np.float64), f2.keypoints[m[:, 1]])
        E, mask = self._find_essential(x1, x2, K1, K2, cv2.RANSAC)
        if E is None:
            return None
        inl = mask.reshape(-1).astype(bool)
        if inl.sum() < 5:
            return None
        R, t, _ = decompose_essential(E, bearings(x1[inl]), bearings(x2[inl]))
        return R, t

    def _find_essential(self, x1: np.ndarray, x2: np.ndarray, K1: np.ndarray, K2: np.ndarray,
                        method: int) -> tuple[np.ndarray | None, np.ndarray]:
        f = 0.25 * (K1[0, 0] + K1[1, 1] + K2[0, 0] + K2[1, 1])
        thr = self.ransac_threshold_px / f
        cv2.setRNGSeed(self.seed)
        try:
            E, mask = cv2.findEssentialMat(
                np.ascontiguousarray(x1), np.ascontiguousarray(x2), np.eye(3),
                method=method, prob=0.9999, threshold=thr, maxIters=2000,
            )
        except cv2.error:
            return None, np.zeros((x1.shape[0], 1), np.uint8)
        E = _first_E(E)
        if E is None or mask is None:
            return None, np.zeros((x1.shape[0], 1), np.uint8)
        return E, mask

    @staticmethod
    def _empty_two_view(i: int, j: int, reason: str, matches: np.ndarray | None = None,
                        flow: float = float("nan")) -> TwoViewGeometry:
        m = np.zeros((0, 2), np.int64) if matches is None else matches
        return TwoViewGeometry(
            i=i, j=j, matches=m, inliers=np.zeros(m.shape[0], bool), num_matches=int(m.shape[0]),
            num_inliers=0, inlier_ratio=0.0, rotation=np.eye(3), translation=np.zeros(3),
            median_flow_px=flow, ok=False, reason=reason,
        )


def _first_E(E: np.ndarray | None) -> np.ndarray | None:
    if E is None or E.ndim != 2 or E.shape[1] != 3 or E.shape[0] < 3:
        return None
    E = E[:3]
    if not np.isfinite(E).all() or np.linalg.norm(E) < 1e-12:
        return None
    return E
