"""Tests of geocond_core.geometry against closed forms, scipy and brute force."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from geocond_core import geometry as g


def _random_se3(rng: np.random.Generator, n: int) -> np.ndarray:
    return g.make_se3(g.so3_exp(rng.normal(size=(n, 3))), rng.normal(size=(n, 3)))


def test_invert_and_relative_pose_map_camera_i_to_camera_j():
    rng = np.random.default_rng(0)
    Ti, Tj = _random_se3(rng, 10), _random_se3(rng, 10)
    np.testing.assert_allclose(g.invert_se3(Ti), np.linalg.inv(Ti), atol=1e-12)
    Tij = g.relative_pose(Ti, Tj)
    X = rng.normal(size=(10, 5, 3))  # world points
    Xi, Xj = g.transform_points(Ti, X), g.transform_points(Tj, X)
    np.testing.assert_allclose(g.transform_points(Tij, Xi), Xj, atol=1e-12)
    pairs = np.array([[0, 1], [3, 2]])
    rel = g.relative_poses(Ti, pairs)
    np.testing.assert_allclose(rel[1], Ti[2] @ np.linalg.inv(Ti[3]), atol=1e-12)
    # leading batch dims (iterations) are kept
    assert g.relative_poses(np.stack([Ti, Tj]), pairs).shape == (2, 2, 4, 4)


@pytest.mark.parametrize("angle", [0.0, 1e-6, 0.01, 3.0, 45.0, 90.0, 179.0, 179.9999, 180.0])
def test_rotation_error_of_axis_angle_equals_the_angle(angle):
    rng = np.random.default_rng(1)
    axis = rng.normal(size=3)
    R1 = g.so3_exp(rng.normal(size=3))
    R2 = R1 @ g.axis_angle_to_matrix(axis, angle)
    assert g.rotation_error_deg(R1, R2) == pytest.approx(angle, abs=1e-7)
    assert g.rotation_error_deg(R2, R1) == pytest.approx(angle, abs=1e-7)
    assert g.rotation_angle_deg(g.axis_angle_to_matrix(axis, angle)) == pytest.approx(angle, abs=1e-7)


def test_rotation_error_matches_arccos_formula_and_accepts_poses():
    rng = np.random.default_rng(2)
    R1, R2 = g.so3_exp(rng.normal(size=(50, 3))), g.so3_exp(rng.normal(size=(50, 3)))
    ref = np.degrees(np.arccos(np.clip((np.trace(R1.transpose(0, 2, 1) @ R2, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    np.testing.assert_allclose(g.rotation_error_deg(R1, R2), ref, atol=1e-6)
    T1 = g.make_se3(R1, rng.normal(size=(50, 3)))
    np.testing.assert_allclose(g.rotation_error_deg(T1, R2), ref, atol=1e-6)


def test_translation_angle_sign_sensitive_scale_free_and_undefined():
    t = np.array([1.0, 2.0, -0.5])
    assert g.translation_angle_deg(t, 3.0 * t) == pytest.approx(0.0, abs=1e-12)
    assert g.translation_angle_deg(t, -t) == pytest.approx(180.0)
    assert g.translation_angle_deg([1, 0, 0], [0, 5, 0]) == pytest.approx(90.0)
    assert g.translation_angle_deg([1, 0, 0], [1, 1, 0]) == pytest.approx(45.0)
    assert np.isnan(g.translation_angle_deg([0, 0, 0], [1, 0, 0]))
    assert g.translation_angle_deg([0, 0, 0], [1, 0, 0], undefined=0.0) == 0.0
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(100, 3)), rng.normal(size=(100, 3))
    ref = np.degrees(
        np.arccos(np.clip(np.sum(a * b, 1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1), -1, 1))
    )
    np.testing.assert_allclose(g.translation_angle_deg(a, b), ref, atol=1e-6)


def test_pose_error_is_max_of_components():
    T1 = g.make_se3(np.eye(3), [1.0, 0, 0])
    T2 = g.make_se3(g.axis_angle_to_matrix([0, 0, 1], 10.0), [1.0, 1.0, 0])  # d_t = 45
    e, dR, dt = g.pose_error_deg(T1, T2, return_components=True)
    assert (dR, dt, e) == (pytest.approx(10.0), pytest.approx(45.0), pytest.approx(45.0))
    T3 = g.make_se3(g.axis_angle_to_matrix([0, 0, 1], 50.0), [2.0, 0, 0])
    assert g.pose_error_deg(T1, T3) == pytest.approx(50.0)
    T0 = g.make_se3(g.axis_angle_to_matrix([0, 0, 1], 7.0), [0.0, 0, 0])  # undefined direction
    assert g.pose_error_deg(T1, T0) == pytest.approx(7.0)


def test_quaternions_match_scipy_xyzw_and_canonical_sign():
    rng = np.random.default_rng(4)
    q = rng.normal(size=(200, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    R = g.quat_to_matrix(q)
    np.testing.assert_allclose(R, Rotation.from_quat(q).as_matrix(), atol=1e-12)  # scipy is xyzw
    q2 = g.matrix_to_quat(R)
    assert np.all(q2[:, 3] >= 0)
    np.testing.assert_allclose(np.abs(np.sum(q2 * q, 1)), 1.0, atol=1e-12)
    np.testing.assert_allclose(g.quat_to_matrix(q2), R, atol=1e-12)
    # known value: 90 degrees about z
    Rz = g.axis_angle_to_matrix([0, 0, 1], 90.0)
    np.testing.assert_allclose(g.matrix_to_quat(Rz), [0, 0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-12)
    # 180-degree rotations (trace = -1) stay accurate
    for ax in np.eye(3):
        R180 = g.axis_angle_to_matrix(ax, 180.0)
        np.testing.assert_allclose(g.quat_to_matrix(g.matrix_to_quat(R180)), R180, atol=1e-12)
    with pytest.raises(ValueError, match="q"):
        g.quat_to_matrix([0.0, 0.0, 0.0, 0.0])


def test_axis_angle_roundtrip_and_rodrigues_vs_scipy():
    rng = np.random.default_rng(5)
    w = rng.normal(size=(100, 3))
    np.testing.assert_allclose(g.so3_exp(w), Rotation.from_rotvec(w).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(g.so3_exp(np.zeros(3)), np.eye(3))
    axis, ang = g.matrix_to_axis_angle(g.so3_exp(w))
    th = np.linalg.norm(w, axis=1)
    wrapped = np.mod(th + np.pi, 2 * np.pi) - np.pi
    np.testing.assert_allclose(ang, np.degrees(np.abs(wrapped)), atol=1e-9)
    np.testing.assert_allclose(g.axis_angle_to_matrix(axis, ang), g.so3_exp(w), atol=1e-12)
    small = w[np.linalg.norm(w, axis=1) < np.pi - 1e-3]  # so3_log inverts so3_exp inside the ball of radius pi
    np.testing.assert_allclose(g.so3_log(g.so3_exp(small)), small, atol=1e-9)
    np.testing.assert_allclose(g.so3_log(g.so3_exp(w)), Rotation.from_matrix(g.so3_exp(w)).as_rotvec(), atol=1e-9)
    assert g.so3_log(np.eye(3)).shape == (3,) and not g.so3_log(np.eye(3)).any()


def test_camera_centers_and_look_at():
    rng = np.random.default_rng(6)
    eye = rng.normal(size=(20, 3)) * 3
    target = rng.normal(size=(20, 3))
    T = g.look_at(eye, target)
    np.testing.assert_allclose(g.camera_centers(T), eye, atol=1e-12)
    R = T[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    Xc = g.transform_points(T, target[:, None, :])[:, 0]
    np.testing.assert_allclose(Xc[:, :2], 0.0, atol=1e-12)  # target on the optical axis
    assert np.all(Xc[:, 2] > 0)
    # default up (0, -1, 0): a point with larger world y appears lower in the image (+v)
    T0 = g.look_at([0, 0, -5.0], [0, 0, 0])
    K = np.array([[100.0, 0, 50], [0, 100, 50], [0, 0, 1]])
    uv, _ = g.project_points(np.array([[0, 1.0, 0], [1.0, 0, 0]]), K, T0)
    assert uv[0, 1] > 50 and uv[1, 0] > 50


def test_unproject_project_roundtrip_and_stride_grid():
    rng = np.random.default_rng(7)
    H, W = 12, 17
    K = np.array([[30.0, 0.5, 8.2], [0, 28.0, 5.7], [0, 0, 1]])
    T = _random_se3(rng, 1)[0]
    D = 1 + rng.random((H, W))
    Xw = g.unproject_depth(D, K, T)
    assert Xw.shape == (H, W, 3)
    uv, z = g.project_points(Xw.reshape(-1, 3), K, T)
    rows, cols = np.mgrid[0:H, 0:W]
    np.testing.assert_allclose(uv[:, 0], cols.ravel(), atol=1e-9)
    np.testing.assert_allclose(uv[:, 1], rows.ravel(), atol=1e-9)
    np.testing.assert_allclose(z, D.ravel(), atol=1e-12)
    r, c = g.pixel_grid(H, W, 4)
    np.testing.assert_array_equal(r, [1, 5, 9])  # (11 % 4) // 2 = 1, centred
    np.testing.assert_array_equal(c, [0, 4, 8, 12, 16])
    np.testing.assert_allclose(g.unproject_depth(D, K, T, stride=4), Xw[r][:, c], atol=1e-12)
    # camera-frame unprojection: z equals the depth
    np.testing.assert_allclose(g.unproject_depth(D, K)[..., 2], D)
    # batched over frames
    Db = np.stack([D, 2 * D])
    Xb = g.unproject_depth(Db, np.stack([K, K]), np.stack([T, T]))
    np.testing.assert_allclose(Xb[0], Xw, atol=1e-12)


def test_project_behind_camera_is_nan():
    uv, z = g.project_points(np.array([[0.0, 0, -1.0], [0, 0, 2.0]]), np.eye(3))
    assert np.isnan(uv[0]).all() and z[0] == -1.0 and np.isfinite(uv[1]).all()


def test_project_to_so3():
    rng = np.random.default_rng(8)
    R = g.so3_exp(rng.normal(size=(10, 3)))
    Rn = g.project_to_so3(R + 1e-3 * rng.normal(size=R.shape))
    np.testing.assert_allclose(Rn @ Rn.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(Rn), 1.0)
    assert np.all(g.rotation_error_deg(R, Rn) < 0.5)
    np.testing.assert_allclose(g.project_to_so3(-np.eye(3)) @ g.project_to_so3(-np.eye(3)).T, np.eye(3), atol=1e-12)


def test_shape_errors():
    with pytest.raises(ValueError, match="T"):
        g.invert_se3(np.eye(3))
    with pytest.raises(ValueError, match="R1"):
        g.rotation_error_deg(np.eye(2), np.eye(3))
    with pytest.raises(ValueError, match="t1"):
        g.translation_angle_deg(np.zeros(2), np.zeros(3))
    with pytest.raises(ValueError, match="pairs"):
        g.relative_poses(np.tile(np.eye(4), (3, 1, 1)), np.array([[0, 3]]))
    with pytest.raises(ValueError, match="stride"):
        g.pixel_grid(4, 4, 0)
    with pytest.raises(ValueError, match="axis"):
        g.axis_angle_to_matrix([0, 0, 0], 3.0)
    with pytest.raises(ValueError, match="look_at"):
        g.look_at([0, 0, 0], [0, 1, 0])  # up parallel to the viewing direction
