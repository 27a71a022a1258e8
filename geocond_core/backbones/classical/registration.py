"""Steps 4-6 of the classical backbone: tracks, initial pair, PnP registration and triangulation of the structure."""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import cv2
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from geocond_core.geometry import make_se3, reprojection_errors
from geocond_core.backbones.classical.records import FrameFeatures, TwoViewGeometry, _track_observations
from geocond_core.geometry.triangulation import triangulate_dlt

__all__ = ["RegistrationStage"]


class RegistrationStage:
    """Steps 4-6 of the classical backbone: tracks, initial pair, PnP registration and triangulation of the structure.

    A mixin of :class:`~geocond_core.backbones.classical.backbone.ClassicalBackbone`: it reads the
    backbone's settings (``self.min_inliers``, ``self.ransac_threshold_px``, ...) and holds no state.
    """

    def _build_tracks(self, feats: Sequence[FrameFeatures], two_view: Mapping[tuple[int, int], TwoViewGeometry]) -> np.ndarray:
        S = len(feats)
        offs = np.concatenate([[0], np.cumsum([f.n for f in feats])])
        rows, cols = [], []
        for (i, j), tv in two_view.items():
            if not tv.ok:
                continue
            m = tv.matches[tv.inliers]
            rows.append(offs[i] + m[:, 0])
            cols.append(offs[j] + m[:, 1])
        N = int(offs[-1])
        if not rows or N == 0:
            return np.zeros((0, S), np.int64)
        r = np.concatenate(rows)
        c = np.concatenate(cols)
        A = coo_matrix((np.ones(r.size), (r, c)), shape=(N, N))
        ncomp, lab = connected_components(A, directed=False)
        frame_of = np.repeat(np.arange(S), np.diff(offs))
        kp_of = np.arange(N) - offs[frame_of]
        sizes = np.bincount(lab, minlength=ncomp)
        # components with >= 2 nodes and at most one keypoint per frame
        per_frame = np.zeros((ncomp, S), np.int64)
        np.add.at(per_frame, (lab, frame_of), 1)
        good = (sizes >= 2) & (per_frame.max(axis=1) <= 1)
        gid = -np.ones(ncomp, np.int64)
        gid[good] = np.arange(int(good.sum()))
        tracks = -np.ones((int(good.sum()), S), np.int64)
        sel = gid[lab] >= 0
        tracks[gid[lab[sel]], frame_of[sel]] = kp_of[sel]
        return tracks

    def _triangulate(self, tracks: np.ndarray, xn: np.ndarray, uv: np.ndarray, T: np.ndarray, K: np.ndarray,
                     reg: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Triangulate tracks ``rows`` from the registered views; drop bad observations once.

        Returns points ``(n, 3)`` (NaN if invalid), used-observation mask ``(n, S)``, RMS ``(n,)``.
        """
        obs = (tracks[rows] >= 0) & reg[None, :]
        P = T[:, :3, :]
        x = xn[rows]
        X = triangulate_dlt(P, x, obs)
        for _ in range(2):
            err, z = reprojection_errors(X, uv[rows], T, K)
            bad = obs & ~((err <= self.max_reproj_px) & (z > 0))
            if not bad.any():
                break
            obs = obs & ~bad
            X = triangulate_dlt(P, x, obs)
        err, z = reprojection_errors(X, uv[rows], T, K)
        obs = obs & (err <= self.max_reproj_px) & (z > 0)
        valid = (obs.sum(1) >= 2) & np.isfinite(X).all(1)
        X[~valid] = np.nan
        obs[~valid] = False
        with np.errstate(invalid="ignore"):
            rms = np.sqrt(np.where(obs, err**2, 0.0).sum(1) / np.maximum(obs.sum(1), 1))
        rms[~valid] = np.nan
        return X, obs, rms

    def _pnp(self, X: np.ndarray, uv: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """RANSAC-EPnP then LM; returns ``(T_initial, T_refined, inlier_mask)`` or None."""
        if X.shape[0] < self.min_pnp_inliers:
            return None
        cv2.setRNGSeed(self.seed)
        try:
            ok, rvec, tvec, inl = cv2.solvePnPRansac(
                np.ascontiguousarray(X, np.float64), np.ascontiguousarray(uv, np.float64), K, None,
                iterationsCount=1000, reprojectionError=3.0 * self.ransac_threshold_px,
                confidence=0.9999, flags=cv2.SOLVEPNP_EPNP,
            )
        except cv2.error:
            return None
        if not ok or inl is None or len(inl) < self.min_pnp_inliers:
            return None
        mask = np.zeros(X.shape[0], bool)
        mask[inl.reshape(-1)] = True
        T0 = _rodrigues_to_T(rvec, tvec)
        r1, t1 = cv2.solvePnPRefineLM(X[mask], uv[mask], K, None, rvec.copy(), tvec.copy())
        T1 = _rodrigues_to_T(r1, t1)
        if not (np.isfinite(T0).all() and np.isfinite(T1).all()):
            return None
        return T0, T1, mask

    def _reconstruct(self, feats: Sequence[FrameFeatures], K: np.ndarray,
                     two_view: Mapping[tuple[int, int], TwoViewGeometry], unusable: np.ndarray) -> dict[str, Any]:
        S = len(feats)
        T_init = np.tile(np.eye(4), (S, 1, 1))
        T = np.tile(np.eye(4), (S, 1, 1))
        reg = np.zeros(S, bool)
        tracks = self._build_tracks(feats, two_view)
        n_tr = tracks.shape[0]
        empty = dict(tracks=tracks, observed=np.zeros((n_tr, S), bool), points3d=np.full((n_tr, 3), np.nan),
                     point_valid=np.zeros(n_tr, bool), rms=np.full(n_tr, np.nan), reference=-1, order=[],
                     scale=1.0, T=T, T_init=T_init, reg=reg)
        # reference frame: the best-conditioned partner of frame 0
        ref = -1
        if not unusable[0]:
            cand = [r for r in range(1, S) if two_view[(0, r)].ok and two_view[(0, r)].median_flow_px >= self.min_flow_px]
            if cand:
                n_used = {r: int(two_view[(0, r)].inliers.sum()) for r in cand}
                floor = max(self.min_inliers, 0.25 * max(n_used.values()))
                cand = [r for r in cand if n_used[r] >= floor]
                ref = max(cand, key=lambda r: (two_view[(0, r)].median_parallax_deg, -r))
        if ref < 0 or n_tr == 0:
            return empty
        # per-track pixel / normalised observations (T, S, 2)
        uv, xn = _track_observations(tracks, feats, K)
        tv = two_view[(0, ref)]
        T[ref] = make_se3(tv.rotation, tv.translation)
        mini = self.minimal_two_view(feats[0], feats[ref], K[0], K[ref], tv.matches)
        T_init[ref] = make_se3(mini[0], mini[1]) if mini is not None else T[ref]
        reg[0] = reg[ref] = True
        order = [0, ref]
        X = np.full((n_tr, 3), np.nan)
        has = np.zeros(n_tr, bool)
        rows = np.flatnonzero((tracks[:, 0] >= 0) & (tracks[:, ref] >= 0))
        Xr, _, _ = self._triangulate(tracks, xn, uv, T, K, reg, rows)
        X[rows] = Xr
        has[rows] = np.isfinite(Xr).all(1)
        failed = unusable.copy()
        while True:
            cand = np.flatnonzero(~reg & ~failed)
            if cand.size == 0:
                break
            counts = np.array([int(np.sum(has & (tracks[:, s] >= 0))) for s in cand])
            k = int(np.argmax(counts))
            s = int(cand[k])
            if counts[k] < self.min_pnp_inliers:
                break
            sel = np.flatnonzero(has & (tracks[:, s] >= 0))
            res = self._pnp(X[sel], uv[sel, s], K[s])
            if res is None:
                failed[s] = True
                continue
            T_init[s], T[s], _ = res
            reg[s] = True
            order.append(s)
            new = np.flatnonzero(~has & (((tracks >= 0) & reg[None, :]).sum(1) >= 2))
            if new.size:
                Xn, _, _ = self._triangulate(tracks, xn, uv, T, K, reg, new)
                X[new] = Xn
                has[new] = np.isfinite(Xn).all(1)
        # final structure from all registered views
        rows = np.arange(n_tr)
        X, obs, rms = self._triangulate(tracks, xn, uv, T, K, reg, rows)
        valid = np.isfinite(X).all(1)
        # scale: median depth of the points seen by frame 0 -> 1
        z0 = X[obs[:, 0] & valid, 2]
        scale = float(np.median(z0)) if z0.size and np.median(z0) > 0 else 1.0
        T[:, :3, 3] /= scale
        T_init[:, :3, 3] /= scale
        # reference frame minimal estimate: translation norm of the final estimate
        n_ref = np.linalg.norm(T_init[ref, :3, 3])
        if n_ref > 0:
            T_init[ref, :3, 3] *= np.linalg.norm(T[ref, :3, 3]) / n_ref
        X = X / scale
        return dict(tracks=tracks, observed=obs, points3d=X, point_valid=valid, rms=rms, reference=ref,
                    order=order, scale=scale, T=T, T_init=T_init, reg=reg)


def _rodrigues_to_T(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
    return make_se3(R, np.asarray(tvec, dtype=np.float64).reshape(3))
