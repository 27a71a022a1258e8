"""``classical-silent``: the classical front-end without its failure flag, as feed-forward backbones behave.

VGGT and its peers give every frame a plausible pose and never say "lost"; the classical
backbone (:mod:`geocond_core.backbones.classical`) announces most of its failures itself
(frames it cannot place are flagged lost, weak pairs are refused). :class:`SilentClassicalBackbone`
is the same pipeline with that flag removed, so GeoCond can be measured on failures nobody
announces:

* **Relaxed gates**, to what the minimal solvers need: a pair is usable with 5 cheiral
  essential-matrix inliers (``min_inliers=5``), PnP registers a frame with 6 inliers
  (``min_pnp_inliers=6``), the reference pair needs no minimum flow (``min_flow_px=0``).
* **Best hypothesis for every frame.** After the classical initialisation and PnP registration,
  every frame still unplaced is placed, repeatedly (until no frame can be placed this way), by
  the two-view estimate to the placed frame it shares most cheiral inliers with (at least 5):
  ``T_s = T_rs T_r`` with the unit two-view translation scaled by the median distance of the
  placed cameras from camera 0 (1 when only frame 0 is placed; the tuple's scale is fixed by the
  final median-depth normalisation as usual). Its first iteration is the same composition with the
  minimal-solver (plain RANSAC) two-view estimate.
* **Documented fallback pose** when no unplaced frame has a usable match to a placed frame
  (blank or textureless image, no overlap): the first unplaced frame gets, if it is an exact
  duplicate of an earlier image, that image's pose, else the pose of the nearest placed frame in
  tuple order (earlier one on ties), i.e. a "did not move" hypothesis, in both iterations; then
  two-view placement resumes (later frames may be placed relative to it). When frame 0 itself
  relates to no frame it keeps the identity (it anchors the world) and the others follow as above.
* After placing, the structure is re-triangulated from all frames (observations reprojecting
  worse than ``max_reproj_px`` dropped, as in the classical step 6) and the tuple re-normalised
  to median depth 1 in frame 0. The native confidence is then computed exactly as in the
  classical backbone from the points each frame observes: there is no lost-frame shortcut, so a
  frame placed by a wrong hypothesis keeps whatever confidence its consistent points give it.

Guarantees: ``Prediction.lost`` is all False, every extrinsic / iteration / intrinsic is finite.
Input errors raise ``ValueError`` exactly as the classical backbone does.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

from geocond_core.geometry import make_se3
from geocond_core.backbones.classical import ClassicalBackbone, FrameFeatures, TwoViewGeometry, _track_observations

__all__ = ["SilentClassicalBackbone", "MIN_TWO_VIEW_INLIERS"]

#: cheiral inliers a two-view hypothesis needs to place a frame (the 5-point solver's minimum).
MIN_TWO_VIEW_INLIERS = 5


def _pair_pose(two_view: Mapping[tuple[int, int], TwoViewGeometry], r: int, s: int,
               R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``T_rs`` (camera r -> camera s) from a two-view ``(R, t)`` stored for ``(min, max)``."""
    T = make_se3(R, t)
    return T if r < s else np.linalg.inv(T)


class SilentClassicalBackbone(ClassicalBackbone):
    """Classical backbone that never flags a frame lost (see the module docstring).

    Takes the :class:`~geocond_core.backbones.classical.ClassicalBackbone` arguments; the gates
    default to their minimal values (``min_inliers=5``, ``min_pnp_inliers=6``, ``min_flow_px=0``).
    """

    def __init__(self, features: str = "sift", max_keypoints: int = 2048, *, min_inliers: int = MIN_TWO_VIEW_INLIERS,
                 min_pnp_inliers: int = 6, min_flow_px: float = 0.0, **kw: Any) -> None:
        super().__init__(features, max_keypoints, min_inliers=min_inliers, min_pnp_inliers=min_pnp_inliers,
                         min_flow_px=min_flow_px, **kw)

    @property
    def name(self) -> str:
        """Backbone id written into ``Prediction.backbone``."""
        return f"classical-silent-{self.features}-usac"

    def __repr__(self) -> str:
        return f"SilentClassicalBackbone(features={self.features!r}, max_keypoints={self.max_keypoints})"

    # ------------------------------------------------------------------ reconstruction
    def _reconstruct(self, feats: Sequence[FrameFeatures], K: np.ndarray,
                     two_view: Mapping[tuple[int, int], TwoViewGeometry], unusable: np.ndarray) -> dict[str, Any]:
        out = dict(super()._reconstruct(feats, K, two_view, unusable))
        S = len(feats)
        reg = out["reg"].copy()
        T, T_init = out["T"].copy(), out["T_init"].copy()
        order = list(out["order"])
        if not reg[0]:  # frame 0 anchors the world even when it relates to nothing
            reg[0] = True
            order = [0]
            T[0] = T_init[0] = np.eye(4)
        if reg.all():
            return out
        placed_by_hypothesis: list[int] = []
        while not reg.all():  # two-view hypotheses first; a fallback pose only when none is left
            placed_by_hypothesis += self._place_by_two_view(feats, K, two_view, T, T_init, reg, order)
            if not reg.all():
                self._place_fallback(feats, T, T_init, reg, order)
        # structure from all frames, then the classical median-depth normalisation again
        tracks = out["tracks"]
        uv, xn = _track_observations(tracks, feats, K)
        X, obs, rms = self._triangulate(tracks, xn, uv, T, K, reg, np.arange(tracks.shape[0]))
        valid = np.isfinite(X).all(1)
        z0 = X[obs[:, 0] & valid, 2]
        scale = float(np.median(z0)) if z0.size and np.median(z0) > 0 else 1.0
        T[:, :3, 3] /= scale
        T_init[:, :3, 3] /= scale
        out.update(points3d=X / scale, observed=obs, point_valid=valid, rms=rms, T=T, T_init=T_init, reg=reg,
                   order=order, scale=float(out["scale"]) * scale, placed_by_hypothesis=placed_by_hypothesis)
        return out

    def _place_by_two_view(self, feats: Sequence[FrameFeatures], K: np.ndarray,
                           two_view: Mapping[tuple[int, int], TwoViewGeometry], T: np.ndarray, T_init: np.ndarray,
                           reg: np.ndarray, order: list[int]) -> list[int]:
        """Place unplaced frames from their best two-view hypothesis to a placed frame (in place)."""
        placed: list[int] = []
        while not reg.all():
            best: tuple[int, int, int] | None = None  # (cheiral inliers, s, r)
            for s in np.flatnonzero(~reg).tolist():
                for r in np.flatnonzero(reg).tolist():
                    tv = two_view[(min(r, s), max(r, s))]
                    n = int(tv.inliers.sum())
                    if tv.ok and n >= MIN_TWO_VIEW_INLIERS and (best is None or n > best[0]):
                        best = (n, s, r)
            if best is None:
                break
            _, s, r = best
            tv = two_view[(min(r, s), max(r, s))]
            C = np.stack([-T[k, :3, :3].T @ T[k, :3, 3] for k in np.flatnonzero(reg)])
            dist = np.linalg.norm(C - C[0], axis=1)[1:]
            step = float(np.median(dist)) if dist.size and np.median(dist) > 0 else 1.0
            T[s] = _pair_pose(two_view, r, s, tv.rotation, step * tv.translation) @ T[r]
            a, b = min(r, s), max(r, s)
            mini = self.minimal_two_view(feats[a], feats[b], K[a], K[b], tv.matches)
            T_init[s] = T[s] if mini is None else _pair_pose(two_view, r, s, mini[0], step * mini[1]) @ T_init[r]
            if not (np.isfinite(T[s]).all() and np.isfinite(T_init[s]).all()):
                T[s] = T_init[s] = T[r]
            reg[s] = True
            order.append(s)
            placed.append(s)
        return placed

    @staticmethod
    def _place_fallback(feats: Sequence[FrameFeatures], T: np.ndarray, T_init: np.ndarray, reg: np.ndarray,
                        order: list[int]) -> None:
        """Fallback pose of the first unplaced frame (in place): an earlier duplicate's pose, else the
        nearest placed frame's in tuple order (the earlier one on ties)."""
        s = int(np.flatnonzero(~reg)[0])
        placed = np.flatnonzero(reg)
        dup = [b for b in placed.tolist() if b < s and feats[s].n > 0 and feats[b].n == feats[s].n
               and np.array_equal(feats[b].keypoints, feats[s].keypoints)
               and np.array_equal(feats[b].descriptors, feats[s].descriptors)]
        src = dup[0] if dup else int(placed[np.argmin(np.abs(placed - s) * 2 + (placed > s))])
        T[s], T_init[s] = T[src], T_init[src]
        reg[s] = True
        order.append(s)
