"""Tests of geocond_core.learn.features: closed forms, a brute-force reference, invariances, edge cases.

Depth maps are built analytically (ray casting onto a plane or the inside of a box), so every
scene is exactly consistent across views.
"""

from __future__ import annotations

import numpy as np
import pytest

from geocond_core import geometry as g
from geocond_core.learn.features import (
    DEFAULT_STRIDE,
    FEATURE_NAMES,
    LOST_PAIR_FEATURES,
    PSI_NAMES,
    all_pairs,
    conditioning_features,
    pose_encoding,
)
from geocond_core.prediction import Prediction

COL = {n: k for k, n in enumerate(FEATURE_NAMES)}


# --------------------------------------------------------------------------- scene helpers
def _rays_world(T: np.ndarray, K: np.ndarray, H: int, W: int) -> tuple[np.ndarray, np.ndarray]:
    """World directions (H, W, 3) of pixel rays scaled so their camera z-component is 1, and centre."""
    rows, cols = np.mgrid[0:H, 0:W].astype(np.float64)
    pix = np.stack([cols, rows, np.ones_like(cols)], -1)
    r = pix @ np.linalg.inv(K).T
    return r @ T[:3, :3], g.camera_centers(T)  # R^T r


def plane_depth(T, K, H, W, normal, offset):
    """z-depth of the plane ``normal . X = offset``; non-positive / non-finite where it misses."""
    d, c = _rays_world(T, K, H, W)
    n = np.asarray(normal, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = (offset - n @ c) / (d @ n)
    return np.where(np.isfinite(lam) & (lam > 0), lam, -1.0)


def box_depth(T, K, H, W, lo, hi):
    """z-depth of the inside of the axis-aligned box [lo, hi] seen from a camera inside it."""
    d, c = _rays_world(T, K, H, W)
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d > 0, (hi - c) / d, np.where(d < 0, (lo - c) / d, np.inf))
    return t.min(axis=-1)


def intr(f, H, W):
    return np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])


LO, HI = np.array([-3.0, -2.0, -4.0]), np.array([3.0, 2.0, 4.0])


def room_prediction(seed=0, S=4, H=24, W=32, L=3, invalid_frac=0.1, f=None) -> Prediction:
    rng = np.random.default_rng(seed)
    f = 0.9 * W if f is None else f
    K = intr(f, H, W)
    eyes = rng.uniform(-0.6, 0.6, size=(S, 3))
    targets = np.stack([rng.uniform(-1.5, 1.5, S), rng.uniform(-1, 1, S), np.full(S, 4.0)], 1)
    E = g.look_at(eyes, targets)
    D = np.stack([box_depth(E[s], K, H, W, LO, HI) for s in range(S)])
    valid = rng.random(D.shape) > invalid_frac
    conf = rng.random(D.shape)
    its = [E]
    for _ in range(L - 1):
        dT = g.make_se3(g.so3_exp(rng.normal(size=(S, 3)) * 0.05), rng.normal(size=(S, 3)) * 0.1)
        its.insert(0, dT @ E)
    return Prediction.from_arrays(E, K, D, conf, valid, iterations=np.stack(its), frame_ids=np.arange(S) + 100)


def two_view_plane(b, Z, H=33, W=33, f=2000.0, toe_in=True):
    """Cameras at (-b/2, 0, 0) and (b/2, 0, 0) looking at (0, 0, Z) (or along +z), plane z = Z."""
    K = intr(f, H, W)
    eyes = np.array([[-b / 2, 0, 0], [b / 2, 0, 0]])
    targets = np.array([[0, 0, Z], [0, 0, Z]]) if toe_in else eyes + np.array([0, 0, 1.0])
    E = g.look_at(eyes, targets)
    D = np.stack([plane_depth(E[s], K, H, W, [0, 0, 1], Z) for s in range(2)])
    return Prediction.from_arrays(E, K, D)


# --------------------------------------------------------------------------- brute force
def reference_features(pred: Prediction, pairs, stride, rtol=0.05) -> np.ndarray:
    """Point-by-point implementation of the documented definitions (world coordinates)."""
    H, W = pred.H, pred.W
    rows = range(((H - 1) % stride) // 2, H, stride)
    cols = range(((W - 1) % stride) // 2, W, stride)
    E, K = pred.extrinsics, pred.intrinsics
    cen = [-E[s, :3, :3].T @ E[s, :3, 3] for s in range(pred.S)]
    depths, confs = {}, {}
    for s in range(pred.S):
        depths[s] = [float(pred.depth[s, r, c]) for r in rows for c in cols if pred.valid[s, r, c]]
        confs[s] = [float(pred.confidence[s, r, c]) for r in rows for c in cols if pred.valid[s, r, c]]
    all_d = [d for s in range(pred.S) if not pred.lost[s] for d in depths[s]]
    scale = float(np.median(all_d))

    def ang(a, b):
        return np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))

    def rot_angle(R):
        return np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))

    out = []
    for i, j in pairs:
        angles, fr = [], []
        for a, b in ((i, j), (j, i)):
            n_valid = n_agree = 0
            for r in rows:
                for c in cols:
                    if not pred.valid[a, r, c]:
                        continue
                    n_valid += 1
                    d = float(pred.depth[a, r, c])
                    Xa = d * np.linalg.solve(K[a], np.array([c, r, 1.0]))
                    X = E[a, :3, :3].T @ (Xa - E[a, :3, 3])
                    Xb = E[b, :3, :3] @ X + E[b, :3, 3]
                    if Xb[2] <= 0:
                        continue
                    u = K[b] @ Xb / Xb[2]
                    cc, rr = int(np.rint(u[0])), int(np.rint(u[1]))
                    if not (0 <= cc < W and 0 <= rr < H) or not pred.valid[b, rr, cc]:
                        continue
                    angles.append(ang(X - cen[a], X - cen[b]))
                    Db = float(pred.depth[b, rr, cc])
                    n_agree += abs(Xb[2] - Db) <= rtol * Db
            fr.append(n_agree / n_valid if n_valid else 0.0)
        par = float(np.median(angles)) if angles else 0.0
        Tij = E[j] @ np.linalg.inv(E[i])
        I0, I1 = pred.iterations[0], pred.iterations[-1]
        T0, T1 = I0[j] @ np.linalg.inv(I0[i]), I1[j] @ np.linalg.inv(I1[i])
        T0r, T1r = I0[i] @ np.linalg.inv(I0[j]), I1[i] @ np.linalg.inv(I1[j])
        sR = rot_angle(T0[:3, :3].T @ T1[:3, :3])
        st = 0.5 * (ang(T0[:3, 3], T1[:3, 3]) + ang(T0r[:3, 3], T1r[:3, 3])) if pred.L > 1 else 0.0
        a_i = np.mean(confs[i]) if confs[i] else 0.0
        a_j = np.mean(confs[j]) if confs[j] else 0.0
        out.append(
            [
                par,
                0.5 * sum(fr),
                np.linalg.norm(cen[i] - cen[j]) / scale,
                rot_angle(Tij[:3, :3]),
                sR,
                st,
                -(a_i + a_j) / 2,
            ]
        )
    return np.array(out)


# --------------------------------------------------------------------------- tests
def test_names_and_shapes():
    assert FEATURE_NAMES == (
        "parallax", "covisibility", "baseline", "rel_rotation", "head_corr_rot", "head_corr_trans", "native_conf",
    )
    assert PSI_NAMES == ("qx", "qy", "qz", "qw", "tx", "ty", "tz")
    np.testing.assert_array_equal(all_pairs(4), [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])
    assert all_pairs(5).shape == (10, 2) and all_pairs(5).dtype == np.int64
    pred = room_prediction()
    pairs, phi = conditioning_features(pred)
    np.testing.assert_array_equal(pairs, all_pairs(4))
    assert phi.shape == (6, 7) and phi.dtype == np.float64 and np.isfinite(phi).all()


@pytest.mark.parametrize("seed, stride", [(0, 1), (1, 2), (2, 3)])
def test_matches_brute_force_reference(seed, stride):
    pred = room_prediction(seed=seed, S=3, H=18, W=24)
    pairs, phi = conditioning_features(pred, stride=stride)
    ref = reference_features(pred, pairs, stride)
    np.testing.assert_allclose(phi, ref, rtol=1e-9, atol=1e-9)
    assert phi[:, COL["covisibility"]].min() > 0.05  # the scene really overlaps


@pytest.mark.parametrize("b, Z", [(1.0, 10.0), (0.05, 10.0), (4.0, 5.0), (2.0, 1.0)])
def test_parallax_closed_form_two_cameras_fronto_parallel_plane(b, Z):
    expected = np.degrees(2 * np.arctan(b / (2 * Z)))
    pred = two_view_plane(b, Z)
    # stride = H samples exactly the centre pixel, which sees (0, 0, Z) in both views
    # (up to the float32 rounding of the stored depth)
    _, phi = conditioning_features(pred, stride=33)
    assert phi[0, COL["parallax"]] == pytest.approx(expected, rel=1e-6)
    # the whole (narrow, 0.9 deg) field of view stays within 0.1 % of the centre value
    _, phi = conditioning_features(pred, stride=1)
    assert phi[0, COL["parallax"]] == pytest.approx(expected, rel=1e-3)
    assert phi[0, COL["covisibility"]] > 0.9
    assert phi[0, COL["baseline"]] == pytest.approx(b / np.median(pred.depth.astype(np.float64)), rel=1e-9)


def test_pure_rotation_gives_zero_parallax_and_baseline():
    H, W = 24, 32
    K = intr(28.0, H, W)
    R1 = g.axis_angle_to_matrix([0, 1, 0], 10.0)
    R2 = g.axis_angle_to_matrix([1, 0.3, 0], -8.0)
    c = np.array([0.3, -0.2, 0.5])
    E = g.make_se3(np.stack([np.eye(3), R1, R2]), -np.einsum("sij,j->si", np.stack([np.eye(3), R1, R2]), c))
    D = np.stack([box_depth(E[s], K, H, W, LO, HI) for s in range(3)])
    pred = Prediction.from_arrays(E, K, D)
    _, phi = conditioning_features(pred, stride=1)
    np.testing.assert_allclose(phi[:, COL["parallax"]], 0.0, atol=1e-9)
    np.testing.assert_allclose(phi[:, COL["baseline"]], 0.0, atol=1e-12)
    assert np.all(phi[:, COL["covisibility"]] > 0.5)
    np.testing.assert_allclose(phi[:, COL["rel_rotation"]], [10.0, 8.0, g.rotation_error_deg(R1, R2)], atol=1e-9)


@pytest.mark.parametrize("b, stride, tol", [(2.0, 1, 1 / 200), (5.0, 1, 1 / 200), (5.0, 4, 0.02), (8.0, 8, 0.02)])
def test_covisibility_of_known_image_overlap(b, stride, tol):
    # parallel cameras translated by b along x in front of the plane z = Z: the image shifts by
    # s = f b / Z pixels, so a fraction (W - s) / W of each image is seen by the other.
    H, W, f, Z = 50, 200, 100.0, 10.0
    pred = two_view_plane(b, Z, H=H, W=W, f=f, toe_in=False)
    _, phi = conditioning_features(pred, stride=stride)
    assert phi[0, COL["covisibility"]] == pytest.approx((W - f * b / Z) / W, abs=tol)


def test_covisibility_depth_tolerance():
    # a common centre: scaling frame 1's depth moves its points along their rays only, so
    # projections (and hence the overlap) stay put and only the depth agreement changes
    H, W = 30, 40
    K = intr(35.0, H, W)
    E = g.make_se3(np.stack([np.eye(3), g.axis_angle_to_matrix([0, 1, 0], 12.0)]), np.zeros((2, 3)))
    pred = Prediction.from_arrays(E, K, np.stack([box_depth(E[s], K, H, W, LO, HI) for s in range(2)]))
    base = conditioning_features(pred, stride=2)[1][0]
    assert base[COL["covisibility"]] > 0.6
    for factor, expect_same in [(1.03, True), (0.97, True), (1.2, False)]:
        D = np.array(pred.depth)
        D[1] *= factor
        phi = conditioning_features(pred.replace(depth=D), stride=2)[1][0]
        if expect_same:
            assert phi[COL["covisibility"]] == pytest.approx(base[COL["covisibility"]])
        else:
            assert phi[COL["covisibility"]] == 0.0
    # a tighter tolerance rejects a 3 % disagreement
    D = np.array(pred.depth)
    D[1] *= 1.03
    assert conditioning_features(pred.replace(depth=D), stride=2, depth_rtol=0.01)[1][0, 1] == 0.0


def test_invariant_to_world_frame_and_global_scale():
    rng = np.random.default_rng(11)
    pred = room_prediction(seed=3, S=4, H=30, W=40)
    pairs, phi = conditioning_features(pred, stride=2)
    G = g.make_se3(g.so3_exp(rng.normal(size=3)), rng.normal(size=3) * 5)
    Ginv = g.invert_se3(G)
    moved = pred.replace(extrinsics=pred.extrinsics @ Ginv, iterations=pred.iterations @ Ginv)
    np.testing.assert_allclose(conditioning_features(moved, stride=2)[1], phi, rtol=1e-7, atol=1e-7)

    def scaled(s):
        E = np.array(pred.extrinsics)
        It = np.array(pred.iterations)
        E[:, :3, 3] *= s
        It[..., :3, 3] *= s
        return pred.replace(extrinsics=E, iterations=It, depth=np.asarray(pred.depth) * s)

    np.testing.assert_allclose(conditioning_features(scaled(4.0), stride=2)[1], phi, rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(conditioning_features(scaled(2.0**-10), stride=2)[1], phi, rtol=1e-7, atol=1e-7)
    # a scale that is not exact in float32 depth: equal up to depth rounding
    np.testing.assert_allclose(conditioning_features(scaled(0.37), stride=2)[1], phi, rtol=1e-4, atol=0.01)


def test_symmetric_under_swapping_i_and_j():
    pred = room_prediction(seed=4, S=4, H=30, W=40)
    pairs, phi = conditioning_features(pred, stride=2)
    sw, phi_sw = conditioning_features(pred, pairs=pairs[:, ::-1], stride=2)
    np.testing.assert_array_equal(sw, pairs[:, ::-1])
    np.testing.assert_allclose(phi_sw, phi, rtol=1e-10, atol=1e-10)


def test_invariant_to_frame_order_in_the_tuple():
    pred = room_prediction(seed=5, S=4, H=30, W=40)
    perm = np.array([2, 0, 3, 1])
    pp = Prediction(
        frame_ids=pred.frame_ids[perm], extrinsics=pred.extrinsics[perm], intrinsics=pred.intrinsics[perm],
        depth=pred.depth[perm], confidence=pred.confidence[perm], valid=pred.valid[perm],
        iterations=pred.iterations[:, perm], lost=pred.lost[perm],
    )
    pairs, phi = conditioning_features(pred, stride=3)
    inv = np.argsort(perm)  # position of old frame k in the permuted tuple
    _, phi_p = conditioning_features(pp, pairs=inv[pairs], stride=3)
    np.testing.assert_allclose(phi_p, phi, rtol=1e-10, atol=1e-10)


def test_deterministic():
    pred = room_prediction(seed=6)
    a = conditioning_features(pred)[1]
    b = conditioning_features(pred)[1]
    np.testing.assert_array_equal(a, b)


def test_default_stride_is_accurate():
    pred = room_prediction(seed=7, S=4, H=196, W=259, invalid_frac=0.0)
    _, full = conditioning_features(pred, stride=1)
    _, sub = conditioning_features(pred, stride=DEFAULT_STRIDE)
    np.testing.assert_allclose(sub[:, COL["parallax"]], full[:, COL["parallax"]], rtol=0.03)
    np.testing.assert_allclose(sub[:, COL["covisibility"]], full[:, COL["covisibility"]], atol=0.02)
    np.testing.assert_allclose(sub[:, COL["baseline"]], full[:, COL["baseline"]], rtol=0.02)
    np.testing.assert_allclose(sub[:, 3:6], full[:, 3:6])  # pose-only features do not sample


def test_head_corrections_closed_form_and_single_iteration():
    H, W = 8, 10
    K = intr(10.0, H, W)
    E = g.make_se3(np.stack([np.eye(3)] * 3), np.array([[0, 0, 0], [1.0, 0, 0], [0, 1.0, 0]]))
    D = np.full((3, H, W), 5.0)
    p1 = Prediction.from_arrays(E, K, D)
    _, phi = conditioning_features(p1)
    np.testing.assert_array_equal(phi[:, COL["head_corr_rot"]], 0.0)
    np.testing.assert_array_equal(phi[:, COL["head_corr_trans"]], 0.0)
    # first iteration: frame 1 translated to (1, 1, 0): t_01 turns by 45 deg (both directions)
    E0 = np.array(E)
    E0[1, :3, 3] = [1.0, 1.0, 0.0]
    _, phi = conditioning_features(Prediction.from_arrays(E, K, D, iterations=np.stack([E0, E])))
    assert phi[0, COL["head_corr_trans"]] == pytest.approx(45.0)
    assert phi[0, COL["head_corr_rot"]] == pytest.approx(0.0, abs=1e-12)
    assert phi[1, COL["head_corr_trans"]] == pytest.approx(0.0, abs=1e-12)  # pair (0, 2): untouched
    assert phi[2, COL["head_corr_trans"]] == pytest.approx(45.0)  # (1, 2): (-1, 0, 0) -> (-1, 1, 0)
    # first iteration: frame 2 rotated by 7 deg: pairs with frame 2 change by exactly 7 deg
    E0 = np.array(E)
    E0[2] = g.make_se3(g.axis_angle_to_matrix([0.2, 1, 0.3], 7.0), [0, 0, 0]) @ E[2]
    _, phi = conditioning_features(Prediction.from_arrays(E, K, D, iterations=np.stack([E0, E0, E])))
    np.testing.assert_allclose(phi[:, COL["head_corr_rot"]], [0.0, 7.0, 7.0], atol=1e-9)


def test_native_confidence():
    H, W = 8, 10
    K = intr(10.0, H, W)
    E = g.make_se3(np.stack([np.eye(3)] * 2), np.array([[0, 0, 0], [0.5, 0, 0]]))
    conf = np.stack([np.full((H, W), 0.2), np.full((H, W), 0.6)])
    valid = np.ones((2, H, W), bool)
    conf[1, :, :5] = 1.0
    valid[1, :, :5] = False  # invalid pixels do not count
    p = Prediction.from_arrays(E, K, np.full((2, H, W), 5.0), conf, valid)
    assert conditioning_features(p, stride=1)[1][0, COL["native_conf"]] == pytest.approx(-0.4)


def test_lost_frame_and_no_overlap_give_documented_finite_values():
    pred = room_prediction(seed=8, S=4)
    lost = np.array([False, False, True, False])
    pl = Prediction.from_arrays(
        pred.extrinsics, pred.intrinsics, pred.depth, pred.confidence, pred.valid,
        iterations=pred.iterations, lost=lost,
    )
    pairs, phi = conditioning_features(pl)
    assert np.isfinite(phi).all()
    with_lost = (pairs == 2).any(axis=1)
    for name, value in LOST_PAIR_FEATURES.items():
        np.testing.assert_array_equal(phi[with_lost, COL[name]], value)
    _, phi0 = conditioning_features(pred)
    np.testing.assert_allclose(phi[~with_lost, :2], phi0[~with_lost, :2])  # other pairs untouched
    rows, cols = g.pixel_grid(pl.H, pl.W, DEFAULT_STRIDE)
    for k in np.flatnonzero(with_lost):
        other = int(pairs[k][pairs[k] != 2][0])
        v = pred.valid[other][rows][:, cols]
        a_other = pred.confidence[other][rows][:, cols][v].astype(np.float64).mean()
        assert phi[k, COL["native_conf"]] == pytest.approx(-a_other / 2)  # the lost frame has a = 0

    # two cameras looking away from each other: nothing mutually visible
    H, W = 20, 24
    K = intr(15.0, H, W)
    E = g.look_at(np.array([[0, 0, -0.5], [0, 0, 0.5]]), np.array([[0, 0, -4.0], [0, 0, 4.0]]))
    D = np.stack([box_depth(E[s], K, H, W, LO, HI) for s in range(2)])
    _, phi = conditioning_features(Prediction.from_arrays(E, K, D), stride=2)
    assert phi[0, COL["parallax"]] == 0.0 and phi[0, COL["covisibility"]] == 0.0
    assert phi[0, COL["rel_rotation"]] == pytest.approx(180.0)
    assert np.isfinite(phi).all()

    # nothing valid at all (frames not flagged lost): baseline falls back to the centre distance
    p0 = Prediction.from_arrays(E, K, D, valid=np.zeros(D.shape, bool))
    _, phi = conditioning_features(p0)
    assert np.isfinite(phi).all() and phi[0, COL["baseline"]] == pytest.approx(1.0)
    assert phi[0, COL["native_conf"]] == 0.0


def test_pose_encoding():
    rng = np.random.default_rng(9)
    T = g.make_se3(g.so3_exp(rng.normal(size=(20, 3)) * 2), rng.normal(size=(20, 3)))
    T[0, :3, 3] = 0.0
    psi = pose_encoding(T)
    assert psi.shape == (20, 7)
    assert np.all(psi[:, 3] >= 0)
    np.testing.assert_allclose(np.linalg.norm(psi[:, :4], axis=1), 1.0)
    np.testing.assert_allclose(np.linalg.norm(psi[1:, 4:], axis=1), 1.0)
    np.testing.assert_array_equal(psi[0, 4:], 0.0)
    np.testing.assert_allclose(g.quat_to_matrix(psi[:, :4]), T[:, :3, :3], atol=1e-12)
    np.testing.assert_allclose(psi[1:, 4:] * np.linalg.norm(T[1:, :3, 3], axis=1, keepdims=True), T[1:, :3, 3])
    with pytest.raises(ValueError, match="T_ij"):
        pose_encoding(np.zeros((3, 3)))


def test_validation_errors():
    pred = room_prediction(seed=10, S=3)
    with pytest.raises(TypeError, match="pred"):
        conditioning_features({"extrinsics": 1})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="pairs: expected shape"):
        conditioning_features(pred, pairs=np.array([0, 1]))
    with pytest.raises(ValueError, match="pairs: indices"):
        conditioning_features(pred, pairs=np.array([[0, 3]]))
    with pytest.raises(ValueError, match="itself"):
        conditioning_features(pred, pairs=np.array([[1, 1]]))
    with pytest.raises(ValueError, match="pairs: expected integer"):
        conditioning_features(pred, pairs=np.array([[0.0, 1.0]]))
    with pytest.raises(ValueError, match="stride"):
        conditioning_features(pred, stride=0)
    with pytest.raises(ValueError, match="depth_rtol"):
        conditioning_features(pred, depth_rtol=0.0)
    pairs, phi = conditioning_features(pred, pairs=np.zeros((0, 2), np.int64))
    assert pairs.shape == (0, 2) and phi.shape == (0, 7)


def test_pairs_one_at_a_time_and_nan_depth_outside_valid():
    pred = room_prediction(seed=12, S=4, H=20, W=26)
    pairs, ref = conditioning_features(pred, stride=2)
    for k, pair in enumerate(pairs):  # each pair's features depend on that pair only, bit for bit
        np.testing.assert_array_equal(conditioning_features(pred, pairs=pair[None], stride=2)[1], ref[k:k + 1])
    D = np.array(pred.depth)
    D[~pred.valid] = np.nan  # "arbitrary where not valid"
    _, phi = conditioning_features(pred.replace(depth=D), stride=2)
    np.testing.assert_array_equal(phi, ref)


@pytest.mark.parametrize("case", ["invalid_pixels", "dense", "huge_scale"])
def test_compiled_kernel_matches_plain_per_pair_reference(case):
    """The compiled features (one pass per directed pair, median from the cot order statistics)
    equal the plain per-pair, per-point reference to 1e-9 on a 5-frame tuple: with invalid pixels,
    with dense depth (no validity lookup), and at a scale of 1e29 (past the float32 range); pairs
    in any order and orientation, and one at a time."""
    pred = room_prediction(seed=21, S=5, H=18, W=24, L=3, invalid_frac=0.0 if case == "dense" else 0.15)
    if case == "huge_scale":  # features are scale-invariant; 1e29 pushes |M| * pixel * depth past 1e30
        s = 1e29
        pred = pred.replace(extrinsics=g.make_se3(pred.extrinsics[:, :3, :3], pred.extrinsics[:, :3, 3] * s),
                            iterations=g.make_se3(pred.iterations[..., :3, :3], pred.iterations[..., :3, 3] * s),
                            depth=np.asarray(pred.depth, np.float64) * s)
    assert bool(pred.valid.all()) == (case == "dense")
    pairs = np.array([[3, 1], [0, 4], [2, 0], [1, 2], [4, 3], [0, 1], [3, 2]])  # unordered, reversed
    for stride in (1, 2):
        ref = reference_features(pred, pairs, stride)
        out_pairs, phi = conditioning_features(pred, pairs=pairs, stride=stride)
        np.testing.assert_array_equal(out_pairs, pairs)
        np.testing.assert_allclose(phi, ref, rtol=1e-9, atol=1e-9)
        assert phi[:, COL["covisibility"]].max() > 0.2  # the scene really overlaps
    for k, pair in enumerate(pairs):  # one pair at a time: the same values, bit for bit
        np.testing.assert_array_equal(conditioning_features(pred, pairs=pair[None], stride=2)[1], phi[k:k + 1])
