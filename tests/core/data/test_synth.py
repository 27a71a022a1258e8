"""Tests of geocond_core.data.synth: primitives against brute force, textures, camera conventions
end to end (depth reprojection), trajectory regimes, family statistics, determinism."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from geocond_core.data.synth import (
    FAMILIES,
    TRAJECTORIES,
    CameraSpace,
    Cylinder,
    Light,
    Quad,
    Scene,
    TextureAtlas,
    box_quads,
    camera_rays,
    default_intrinsics,
    look_pose,
    make_scene,
    make_texture,
    make_trajectory,
    render_frame,
    render_scene,
    render_sequence,
    rotation_angle_deg,
)

W, H = 320, 240
DEFAULT_TRAJ = {"indoor": "forward", "object": "orbit", "outdoor": "forward"}


@pytest.fixture(scope="module")
def scenes() -> dict[str, Scene]:
    return {f: make_scene(f, 11) for f in FAMILIES}


@pytest.fixture(scope="module")
def sequences(scenes):
    out = {}
    for f, sc in scenes.items():
        tr = make_trajectory(sc, DEFAULT_TRAJ[f], 6, 11)
        out[f] = render_sequence(sc, tr.cam_from_world, seed=11)
    return out


def _centres(T: np.ndarray) -> np.ndarray:
    return -np.einsum("nji,nj->ni", T[:, :3, :3], T[:, :3, 3])


def _rel(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Consecutive relative rotation angles (deg) and baselines (m)."""
    ang = np.array([rotation_angle_deg(T[i], T[i + 1]) for i in range(len(T) - 1)])
    c = _centres(T)
    return ang, np.linalg.norm(np.diff(c, axis=0), axis=1)


# ----------------------------------------------------------------------------- primitives

def test_quad_intersection_matches_linear_solve():
    rng = np.random.default_rng(0)
    q = Quad(np.array([0.3, -0.2, 2.0]), np.array([1.0, 0.2, 0.1]), np.array([0.0, 1.0, 0.3]),
             0.8, 0.5)
    o = np.array([0.1, 0.05, -0.5])
    assert q.faces(o) == (float((o - q.center) @ q.normal) > 0)
    if not q.faces(o):
        q = Quad(q.center, q.axis_v, q.axis_u, 0.5, 0.8)
    d = rng.normal([0, 0, 1], 0.4, (1, 500, 3)).astype(np.float32)
    hit = q.intersect(o, d)
    n_hit = 0
    for k in range(500):
        A = np.stack([d[0, k].astype(np.float64), -q.axis_u, -q.axis_v], 1)
        t, a, b = np.linalg.solve(A, q.center - o)
        inside = t > 0 and abs(a) <= q.half_u and abs(b) <= q.half_v and d[0, k] @ q.normal < 0
        if inside and min(q.half_u - abs(a), q.half_v - abs(b)) > 1e-4:
            n_hit += 1
            assert hit.t[0, k] == pytest.approx(t, rel=1e-4)
            assert hit.u[0, k] == pytest.approx(a + q.half_u, abs=1e-4)
            assert hit.v[0, k] == pytest.approx(b + q.half_v, abs=1e-4)
        elif not inside and (abs(a) > q.half_u + 1e-4 or abs(b) > q.half_v + 1e-4 or t < 0):
            assert np.isinf(hit.t[0, k])
    assert n_hit > 50


def test_cylinder_intersection_matches_sphere_tracing():
    rng = np.random.default_rng(1)
    cyl = Cylinder(np.array([0.2, 3.0]), 0.0, 1.5, 0.6, texture=1, cap_texture=2)
    o = np.array([0.0, 0.0, 2.2])  # above the top: both side and cap are visible
    target = np.array([0.2, 3.0, 0.75]) + rng.uniform(-0.9, 0.9, (400, 3))
    d = (target - o).astype(np.float32)[None]
    hit = cyl.intersect(o, d)
    # brute force: march along each ray in fine steps, first point inside the solid
    ts = np.linspace(0, 1.6, 160001)
    n_side = n_cap = 0
    for k in range(400):
        p = o + ts[:, None] * d[0, k].astype(np.float64)
        r = np.hypot(p[:, 0] - 0.2, p[:, 1] - 3.0)
        inside = (r <= 0.6) & (p[:, 2] >= 0) & (p[:, 2] <= 1.5)
        if inside.any():
            t_ref = ts[np.argmax(inside)]
            assert hit.t[0, k] == pytest.approx(t_ref, abs=2e-5 + 1e-5 * t_ref)
            assert cyl.contains(p[np.argmax(inside)], 1e-6)
            is_cap = hit.texture[0, k] == 2
            n_cap += int(is_cap)
            n_side += int(not is_cap)
            nrm = hit.normal[0, k]
            assert np.linalg.norm(nrm) == pytest.approx(1.0, abs=1e-5)
            assert nrm @ d[0, k] < 0  # faces the ray
        else:
            assert np.isinf(hit.t[0, k])
    assert n_side > 20 and n_cap > 20


def test_box_quads_are_outward_and_closed():
    quads = box_quads([1.0, 2.0, 0.5], [0.4, 0.3, 0.5], yaw_deg=30.0, bottom=True)
    assert len(quads) == 6
    c = np.array([1.0, 2.0, 0.5])
    for q in quads:
        assert (q.center - c) @ q.normal > 0  # outward
        assert not q.faces(c)  # invisible from inside
    assert len(box_quads([0, 0, 1], [1, 1, 1], skip=(4,))) == 4


def test_screen_box_contains_all_hits(scenes):
    """The renderer only casts rays inside a primitive's projected box: casting every ray
    must give the same depth map."""
    from geocond_core.data.synth.primitives import Quad as _Q

    sc = scenes["indoor"]
    tr = make_trajectory(sc, "rotation", 3, 4)
    K = default_intrinsics(96, 72, sc.hfov_deg)
    for T in tr.cam_from_world:
        fr = render_frame(sc, K, T, 96, 72, noise_seed=None)
        centre, dirs = camera_rays(K, T, 96, 72)
        z = np.full((72, 96), np.inf, np.float32)
        for prim in sc.primitives:
            if isinstance(prim, _Q) and not prim.faces(centre):
                continue
            z = np.minimum(z, prim.intersect(centre, dirs).t)
        np.testing.assert_array_equal(fr.depth, np.where(np.isfinite(z), z, 0))


# ------------------------------------------------------------------------------ textures

def test_textures_shapes_range_and_richness():
    rng = np.random.default_rng(2)
    sift = cv2.SIFT_create()
    for style in ("wall", "facade", "label", "ground"):
        tex = make_texture(rng, 128, 256, style)
        assert tex.shape == (128, 256, 3) and tex.dtype == np.float32
        assert tex.min() >= 0 and tex.max() <= 1
        grey = cv2.cvtColor((tex * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)
        assert len(sift.detect(grey)) > 40, style
    with pytest.raises(ValueError, match="style"):
        make_texture(rng, 64, 64, "velvet")
    with pytest.raises(ValueError, match="power of two"):
        make_texture(rng, 60, 64, "wall")


def test_atlas_sampling_exact_at_texel_centres_and_wraps():
    rng = np.random.default_rng(3)
    a = rng.uniform(0, 1, (8, 16, 3)).astype(np.float32)
    b = rng.uniform(0, 1, (4, 4, 3)).astype(np.float32)
    atlas = TextureAtlas.build([a, b])
    a8 = np.rint(a * 255) / 255
    ys, xs = np.mgrid[0:8, 0:16]
    s = (xs.ravel() + 0.5).astype(np.float32)
    t = (ys.ravel() + 0.5).astype(np.float32)
    tex = np.zeros(s.size, np.int32)
    out = atlas.sample(tex, s, t, np.zeros(s.size, np.float32))
    np.testing.assert_allclose(out, a8.reshape(-1, 3), atol=1e-6)
    # wrap addressing: one tile period away (also negative) gives the same texel
    out2 = atlas.sample(tex, s + 16 * 3, t - 8 * 5, np.zeros(s.size, np.float32))
    np.testing.assert_allclose(out2, out, atol=1e-5)
    # level 1 is the 2x2 box average
    lvl1 = atlas.sample(np.zeros(1, np.int32), np.array([1.0], np.float32),
                        np.array([1.0], np.float32), np.array([1.0], np.float32))
    np.testing.assert_allclose(lvl1[0], a[:2, :2].reshape(-1, 3).mean(0), atol=1.5 / 255)
    # bilinear midway between two texel centres is their mean
    mid = atlas.sample(np.zeros(1, np.int32), np.array([1.0], np.float32),
                       np.array([0.5], np.float32), np.zeros(1, np.float32))
    np.testing.assert_allclose(mid[0], 0.5 * (a8[0, 0] + a8[0, 1]), atol=1e-6)
    # second texture
    out_b = atlas.sample(np.ones(1, np.int32), np.array([2.5], np.float32),
                         np.array([1.5], np.float32), np.zeros(1, np.float32))
    np.testing.assert_allclose(out_b[0], np.rint(b[1, 2] * 255) / 255, atol=1e-6)


# ------------------------------------------------------------------- camera conventions

def test_analytic_plane_depth_and_projection():
    """A fronto-parallel wall at z = 3 in front of the camera has depth exactly 3 at every
    pixel; a tilted wall has depth d / (n . ray) in closed form; a world point projects with
    K [R | t] to where the renderer sees it."""
    rng = np.random.default_rng(4)
    tex = [make_texture(rng, 64, 64, "wall")]
    wall = Quad(np.array([0.0, 0.0, 3.0]), np.array([1.0, 0.0, 0.0]),
                np.array([0.0, -1.0, 0.0]), 50.0, 50.0)  # normal -z: faces a camera at z < 3
    space = CameraSpace(np.zeros(3) - 1, np.zeros(3) + 1, np.zeros((0, 3)), np.zeros(3),
                        (0.5, 1.0), (0.0, 1.0), 0.1, (-10.0, 10.0))
    sc = Scene("test", 0, (wall,), TextureAtlas.build(tex), np.array([50.0], np.float32),
               Light(0.5, direction=np.array([0.0, 0.0, -1.0])), space)
    K = default_intrinsics(64, 48, 60.0)
    T = np.eye(4)  # camera at the origin looking along world +z
    fr = render_frame(sc, K, T, 64, 48)
    assert fr.valid.all()
    np.testing.assert_allclose(fr.depth, 3.0, rtol=1e-6)
    # rotated and translated camera: depth of the plane z_w = 3 in closed form
    R = cv2.Rodrigues(np.array([0.1, -0.2, 0.05]))[0]
    T2 = np.eye(4)
    T2[:3, :3] = R
    T2[:3, 3] = -R @ np.array([0.2, -0.1, 0.5])
    fr2 = render_frame(sc, K, T2, 64, 48)
    ys, xs = np.mgrid[0:48, 0:64]
    rays_c = np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1],
                       np.ones_like(xs, float)], -1)
    rays_w = rays_c @ R  # R^T r
    z_ref = (3.0 - 0.5) / rays_w[..., 2]
    np.testing.assert_allclose(fr2.depth, z_ref, rtol=2e-5)
    # pixel (x, y) unprojected with its depth lies on the wall and projects back to (x, y)
    for x, y in ((0, 0), (63, 47), (17, 30)):
        X = np.linalg.inv(T2) @ np.append(np.linalg.inv(K) @ [x, y, 1.0] * fr2.depth[y, x], 1)
        assert X[2] == pytest.approx(3.0, abs=1e-4)
        pc = T2[:3, :3] @ X[:3] + T2[:3, 3]
        np.testing.assert_allclose((K @ pc)[:2] / pc[2], [x, y], atol=1e-3)


@pytest.mark.parametrize("family", FAMILIES)
def test_depth_reprojection_agrees_across_frames(family, sequences):
    """Unproject frame a's depth, move it with the GT poses into frame b, project with K:
    where visible, frame b sees the same depth and colour."""
    seq = sequences[family]
    for a, b in ((0, 2), (3, 5)):
        K = seq.K[a]
        v, u = np.nonzero(seq.valid[a])
        z = seq.depth[a][v, u].astype(np.float64)
        pc = (np.linalg.inv(K) @ np.stack([u, v, np.ones_like(u)]).astype(float)) * z
        T_ab = seq.cam_from_world[b] @ np.linalg.inv(seq.cam_from_world[a])
        pb = T_ab[:3, :3] @ pc + T_ab[:3, 3:]
        proj = K @ pb
        ub = np.rint(proj[0] / proj[2]).astype(int)
        vb = np.rint(proj[1] / proj[2]).astype(int)
        inview = (pb[2] > 0) & (ub >= 0) & (ub < W) & (vb >= 0) & (vb < H)
        ub, vb, zb = ub[inview], vb[inview], pb[2][inview]
        assert inview.mean() > 0.4
        seen = seq.valid[b][vb, ub]
        rel = np.abs(seq.depth[b][vb, ub] - zb) / zb
        consistent = seen & (rel < 0.02)
        assert consistent.mean() > 0.9, (family, consistent.mean())
        assert np.median(rel[seen]) < 2e-3
        ca = seq.images[a][v[inview], u[inview]].astype(float)
        cb = seq.images[b][vb, ub].astype(float)
        diff = np.abs(ca - cb).mean(1)[consistent]
        shuffled = np.abs(ca - np.random.default_rng(0).permutation(cb)).mean(1)
        assert np.median(diff) < 8.0
        assert np.median(shuffled) > 2.5 * np.median(diff)


def test_outputs_types_and_sizes(sequences, scenes):
    for f, seq in sequences.items():
        assert seq.images.dtype == np.uint8 and seq.images.shape == (6, H, W, 3)
        assert seq.depth.dtype == np.float32 and seq.depth.shape == (6, H, W)
        assert seq.valid.dtype == bool
        assert np.all(seq.depth[~seq.valid] == 0) and np.all(seq.depth[seq.valid] > 0)
        assert seq.K.shape == (6, 3, 3) and seq.cam_from_world.shape == (6, 4, 4)
        R = seq.cam_from_world[:, :3, :3]
        np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape),
                                   atol=1e-12)
    fr = render_frame(scenes["object"], default_intrinsics(100, 60, 50.0),
                      sequences["object"].cam_from_world[0], 100, 60)
    assert fr.image.shape == (60, 100, 3) and fr.depth.shape == (60, 100)


def test_bad_camera_inputs_raise(scenes):
    sc = scenes["indoor"]
    K = default_intrinsics(32, 24)
    T = look_pose(sc.space.sample(np.random.default_rng(0)), 0.0, 0.0)
    with pytest.raises(ValueError, match="K"):
        render_frame(sc, K[:2], T, 32, 24)
    with pytest.raises(ValueError, match="K"):
        render_frame(sc, K * np.array([[-1, 1, 1], [1, 1, 1], [1, 1, 1]]), T, 32, 24)
    bad = T.copy()
    bad[:3, :3] *= 1.1
    with pytest.raises(ValueError, match="cam_from_world"):
        render_frame(sc, K, bad, 32, 24)
    nan = T.copy()
    nan[0, 3] = np.nan
    with pytest.raises(ValueError, match="cam_from_world"):
        render_frame(sc, K, nan, 32, 24)
    with pytest.raises(ValueError, match="family"):
        make_scene("moon", 0)
    with pytest.raises(ValueError, match="kind"):
        make_trajectory(sc, "zigzag", 3)
    with pytest.raises(ValueError, match="n_frames"):
        make_trajectory(sc, "orbit", 0)


# --------------------------------------------------------------------------- determinism

def _digest(seq) -> str:
    h = hashlib.sha256()
    for a in (seq.images, seq.depth, seq.valid, seq.K, seq.cam_from_world):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def test_rendering_is_bit_deterministic_across_processes():
    a = render_scene("outdoor", 2, "mixed", 5, 96, 72)
    b = render_scene("outdoor", 2, "mixed", 5, 96, 72)
    assert _digest(a) == _digest(b)
    code = ("import hashlib, numpy as np; from geocond_core.data.synth import render_scene;"
            "s = render_scene('outdoor', 2, 'mixed', 5, 96, 72); h = hashlib.sha256();"
            "[h.update(np.ascontiguousarray(x).tobytes()) for x in "
            "(s.images, s.depth, s.valid, s.K, s.cam_from_world)]; print(h.hexdigest())")
    # a fresh interpreter with another BLAS kernel and thread count: same bits
    root = str(Path(__file__).resolve().parents[3])
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=root,
                         env={"PATH": "", "PYTHONPATH": root, "OMP_NUM_THREADS": "1",
                              "OPENBLAS_NUM_THREADS": "1", "OPENBLAS_CORETYPE": "Prescott"})
    assert out.stdout.strip() == _digest(a)


def test_different_seeds_differ():
    a = render_scene("indoor", 2, "orbit", 1, 96, 72)
    b = render_scene("indoor", 2, "orbit", 2, 96, 72)
    assert np.abs(a.images.astype(int) - b.images.astype(int)).mean() > 10
    assert not np.allclose(a.cam_from_world, b.cam_from_world)
    # same scene and poses, different noise seed: only the sensor noise differs
    sc = make_scene("indoor", 1)
    K = default_intrinsics(96, 72, sc.hfov_deg)
    f1 = render_frame(sc, K, a.cam_from_world[0], 96, 72, noise_seed=1)
    f2 = render_frame(sc, K, a.cam_from_world[0], 96, 72, noise_seed=2)
    d = f1.image.astype(int) - f2.image.astype(int)
    assert 0 < np.abs(d).mean() < 4 and np.array_equal(f1.depth, f2.depth)


# ---------------------------------------------------------------------------- trajectories

def _check_inside(sc: Scene, T: np.ndarray) -> None:
    c = _centres(T)
    assert sc.space.contains(c).all()
    assert not sc.inside_solid(c, margin=0.1).any()


@pytest.mark.parametrize("family", FAMILIES)
def test_trajectory_regimes_keep_their_promises(family, scenes):
    sc = scenes[family]
    n = 12
    # forward: moving along the optical axis, small rotations
    T = make_trajectory(sc, "forward", n, 1).cam_from_world
    ang, base = _rel(T)
    assert ang.max() < 8.0 and base.min() > 0
    for i in range(n - 1):
        d = T[i, :3, :3] @ (_centres(T)[i + 1] - _centres(T)[i])
        assert np.degrees(np.arccos(d[2] / np.linalg.norm(d))) < 10.0
    _check_inside(sc, T)
    # orbit: constant radius about the focus, 3-10 deg steps, looking at the focus
    T = make_trajectory(sc, "orbit", n, 2).cam_from_world
    c = _centres(T)
    r = np.hypot(*(c[:, :2] - sc.space.focus[:2]).T)
    assert r.std() < 1e-9 * r.mean() + 1e-12
    th = np.unwrap(np.arctan2(*(c[:, :2] - sc.space.focus[:2]).T[::-1]))
    assert np.all((np.abs(np.degrees(np.diff(th))) >= 3 - 1e-9)
                  & (np.abs(np.degrees(np.diff(th))) <= 10 + 1e-9))
    for i in range(n):
        fc = T[i, :3, :3] @ sc.space.focus + T[i, :3, 3]
        assert np.degrees(np.arctan2(np.linalg.norm(fc[:2]), fc[2])) < 6.0
    _check_inside(sc, T)
    # pure rotation: one centre, non-zero rotations
    T = make_trajectory(sc, "rotation", n, 3).cam_from_world
    ang, base = _rel(T)
    assert base.max() < 1e-9 and np.all((ang > 1.0) & (ang < 10.0))
    _check_inside(sc, T)
    # tiny baseline: 1-3 cm steps, small rotations
    T = make_trajectory(sc, "tiny_baseline", n, 4).cam_from_world
    ang, base = _rel(T)
    assert np.all((base >= 0.01) & (base <= 0.03)) and ang.max() < 1.5
    _check_inside(sc, T)
    # low overlap: 50-80 deg jumps
    T = make_trajectory(sc, "low_overlap", n, 5).cam_from_world
    ang, _ = _rel(T)
    assert np.all((ang >= 50.0) & (ang <= 80.0))
    _check_inside(sc, T)
    # extreme: 90-180 deg, reaching near 180
    T = make_trajectory(sc, "extreme", 20, 6).cam_from_world
    ang, _ = _rel(T)
    assert np.all((ang >= 90.0) & (ang <= 180.0)) and ang.max() > 150.0
    _check_inside(sc, T)


def test_mixed_trajectory_mixes_regimes(scenes):
    sc = scenes["indoor"]
    tr = make_trajectory(sc, "mixed", 60, 7)
    T, lab = tr.cam_from_world, tr.regime
    assert len(tr) == 60 and len(set(lab)) >= 4
    _check_inside(sc, T)
    ang, base = _rel(T)
    for i in range(59):
        if lab[i + 1] != lab[i]:
            continue  # first step of a segment joins two regimes
        if lab[i] == "tiny_baseline":
            assert 0.01 <= base[i] <= 0.03
        elif lab[i] == "rotation":
            assert base[i] < 1e-9
        elif lab[i] == "low_overlap":
            assert 50 <= ang[i] <= 80
        elif lab[i] == "extreme":
            assert 90 <= ang[i] <= 180
    assert set(TRAJECTORIES) - {"mixed"} >= set(lab)


def test_trajectories_deterministic(scenes):
    for kind in TRAJECTORIES:
        a = make_trajectory(scenes["object"], kind, 8, 3)
        b = make_trajectory(scenes["object"], kind, 8, 3)
        np.testing.assert_array_equal(a.cam_from_world, b.cam_from_world)


# ----------------------------------------------------------------------- family statistics

def test_families_have_distinct_depth_ranges(sequences):
    med = {f: float(np.median(s.depth[s.valid])) for f, s in sequences.items()}
    p95 = {f: float(np.percentile(s.depth[s.valid], 95)) for f, s in sequences.items()}
    assert 0.5 < med["object"] < 1.6, med
    assert 1.5 < med["indoor"] < 6.0, med
    assert med["outdoor"] > 6.0 and p95["outdoor"] > 30.0, (med, p95)
    assert med["object"] < med["indoor"] < med["outdoor"]
    assert sequences["indoor"].valid.all() and sequences["object"].valid.all()


def test_outdoor_sky_is_invalid_and_blue(scenes):
    sc = scenes["outdoor"]
    c = np.array([5.0, 0.0, 1.6])
    K = default_intrinsics(W, H, sc.hfov_deg)
    fr = render_frame(sc, K, look_pose(c, 0.0, 35.0), noise_seed=None)
    sky = ~fr.valid
    assert 0.1 < sky.mean() < 0.95
    assert np.all(fr.depth[sky] == 0)
    rgb = fr.image[sky].astype(int)
    assert np.all(rgb[:, 2] > rgb[:, 0])  # blue above red
    assert sky[0].mean() > sky[-1].mean()  # sky at the top of the image


@pytest.mark.parametrize("family", FAMILIES)
def test_sift_finds_enough_keypoints(family, sequences):
    sift = cv2.SIFT_create()
    counts = [len(sift.detect(cv2.cvtColor(im, cv2.COLOR_RGB2GRAY)))
              for im in sequences[family].images]
    assert np.median(counts) >= 300 and min(counts) >= 200, counts
