"""Camera trajectories spanning the conditioning regimes of the paper.

A trajectory is a sequence of camera-from-world poses (OpenCV axes: x right, y down,
z forward) whose centres stay inside a scene's :class:`~geocond_core.data.synth.scenes.CameraSpace`
(so cameras never enter geometry). Regimes, per consecutive pair of frames:

========================  ==============================================================
``forward``               smooth motion along the viewing direction (0.8-1.2 x the
                          family's step; optical axis within ~6 deg of the motion)
``orbit``                 circle about the scene's focus, 3-10 deg per frame, looking at it
``rotation``              pure rotation about a fixed centre, 2-8 deg per frame (zero baseline)
``tiny_baseline``         1-3 cm steps with < 1.5 deg rotation (low parallax)
``low_overlap``           yaw jumps of 50-80 deg (relative rotation in [50, 80] deg)
``extreme``               relative rotations in [90, 180] deg
``mixed``                 segments of 4-10 frames of the six regimes above, each segment
                          continuing from the last pose of the previous one
========================  ==============================================================

Orientation is parametrised by yaw (about world +z, from +x), pitch (up positive) and roll
(about the optical axis), all in degrees. Everything is deterministic for a seed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from geocond_core.data.synth.primitives import unit3
from geocond_core.data.synth.scenes import CameraSpace, Scene

#: Trajectory regimes understood by :func:`make_trajectory`.
TRAJECTORIES: tuple[str, ...] = (
    "forward", "orbit", "rotation", "tiny_baseline", "low_overlap", "extreme", "mixed",
)
_UP = np.array([0.0, 0.0, 1.0])


def look_pose(center: np.ndarray, yaw: float, pitch: float, roll: float = 0.0) -> np.ndarray:
    """Camera-from-world (4, 4) of a camera at ``center`` (3,) looking along yaw/pitch
    (degrees; yaw about +z from +x, pitch up positive, |pitch| < 90) with ``roll`` about
    the optical axis (degrees, clockwise in the image)."""
    c = np.asarray(center, np.float64)
    ya, pa, ra = np.deg2rad([yaw, pitch, roll])
    z = np.array([np.cos(pa) * np.cos(ya), np.cos(pa) * np.sin(ya), np.sin(pa)])
    x = np.cross(z, _UP)
    x = unit3(x)
    y = np.cross(z, x)
    cr, sr = np.cos(ra), np.sin(ra)
    x, y = cr * x + sr * y, -sr * x + cr * y
    R_wc = np.stack([x, y, z], axis=1)  # world-from-camera rotation, columns = camera axes
    T = np.eye(4)
    T[:3, :3] = R_wc.T
    T[:3, 3] = -(R_wc * c[:, None]).sum(0)  # -R_wc^T c without BLAS (bit-stable)
    return T


def yaw_pitch_towards(center: np.ndarray, target: np.ndarray) -> tuple[float, float]:
    """Yaw and pitch (degrees) of the direction from ``center`` to ``target``."""
    d = np.asarray(target, np.float64) - np.asarray(center, np.float64)
    return (float(np.degrees(np.arctan2(d[1], d[0]))),
            float(np.degrees(np.arctan2(d[2], np.hypot(d[0], d[1])))))


def rotation_angle_deg(T_a: np.ndarray, T_b: np.ndarray) -> float:
    """Relative rotation angle (degrees) between two camera-from-world poses."""
    tr = float((T_b[:3, :3] * T_a[:3, :3]).sum())  # trace(R_b R_a^T), without BLAS
    return float(np.degrees(np.arccos(np.clip((tr - 1) / 2, -1.0, 1.0))))


@dataclass(frozen=True)
class _State:
    c: np.ndarray
    yaw: float
    pitch: float
    roll: float = 0.0

    def pose(self) -> np.ndarray:
        return look_pose(self.c, self.yaw, self.pitch, self.roll)


@dataclass(frozen=True, eq=False)
class Trajectory:
    """``cam_from_world`` (N, 4, 4) float64; ``regime`` (N,) the regime of each frame's
    segment (for ``mixed``; otherwise all ``kind``); ``kind`` the requested regime."""

    cam_from_world: np.ndarray
    regime: np.ndarray
    kind: str

    @property
    def centers(self) -> np.ndarray:
        """Camera centres in world coordinates (N, 3)."""
        R = self.cam_from_world[:, :3, :3]
        return -np.einsum("nji,nj->ni", R, self.cam_from_world[:, :3, 3])

    def __len__(self) -> int:
        return int(self.cam_from_world.shape[0])


def _free_run(space: CameraSpace, c: np.ndarray, direction: np.ndarray, max_len: float,
              res: float) -> float:
    """How far (m) one can move from ``c`` along ``direction`` staying in the space."""
    lam = np.arange(1, int(np.ceil(max_len / res)) + 1) * res
    ok = space.contains(c[None, :] + lam[:, None] * direction[None, :])
    if ok.all():
        return float(max_len)
    return float(lam[np.argmin(ok)] - res) if ok[0] else 0.0


def _heading_dir(yaw: float) -> np.ndarray:
    return np.array([np.cos(np.deg2rad(yaw)), np.sin(np.deg2rad(yaw)), 0.0])


def _fresh_yaw(space: CameraSpace, rng: np.random.Generator) -> float:
    if space.headings:
        return float(space.headings[int(rng.integers(len(space.headings)))]
                     + rng.uniform(-4, 4))
    return float(rng.uniform(-180, 180))


def _fresh(space: CameraSpace, rng: np.random.Generator) -> _State:
    c = space.sample(rng)
    return _State(c, _fresh_yaw(space, rng), float(rng.uniform(*space.pitch)),
                  float(rng.uniform(-2, 2)))


def _motion_pitch(space: CameraSpace, pitch: float) -> float:
    """Pitch of forward motion: the viewing pitch, kept within +-10 deg where level views are
    allowed (a room or a street is walked, not dived into)."""
    p = float(np.clip(pitch, *space.pitch))
    return p if space.pitch[1] < 0 or space.pitch[0] > 0 else float(np.clip(p, -10.0, 10.0))


def _forward(space: CameraSpace, rng: np.random.Generator, n: int,
             prev: _State | None) -> list[_State]:
    nsteps = max(n - (prev is None), 1)
    need = space.step * nsteps
    best = (-1.0, None, None, None)
    for k in range(64):
        if prev is None:
            c0 = space.sample(rng)
            yaw = _fresh_yaw(space, rng)
            pitch = _motion_pitch(space, rng.uniform(*space.pitch))
        else:  # turn as little as possible from the current heading
            c0 = prev.c
            yaw = prev.yaw + (0 if k == 0 else rng.uniform(-1, 1) * min(180, 6 * k))
            pitch = _motion_pitch(space, prev.pitch if k == 0 else rng.uniform(*space.pitch))
        d = look_pose(np.zeros(3), yaw, pitch)[2, :3]  # optical axis in world coordinates
        run = _free_run(space, c0, d, 1.25 * need, space.step / 8)
        if run > best[0]:
            best = (run, c0, yaw, pitch)
        if run >= 1.2 * need:
            break
    run, c0, yaw, pitch = best
    d = look_pose(np.zeros(3), yaw, pitch)[2, :3]
    step = min(space.step, 0.95 * run / nsteps)
    amp, phase, per = rng.uniform(2, 5), rng.uniform(0, 2 * np.pi), rng.uniform(8, 20)
    steps = step * rng.uniform(0.8, 1.2, n)
    steps *= min(1.0, 0.95 * run / max(steps.sum(), 1e-12))
    out = []
    lam = 0.0
    for i in range(n):
        if prev is not None or i > 0:
            lam += steps[i]
        c = c0 + lam * d
        out.append(_State(c, yaw + amp * np.sin(2 * np.pi * i / per + phase),
                          pitch + 0.5 * amp * np.sin(2 * np.pi * i / (1.7 * per)),
                          float(np.sin(2 * np.pi * i / (2.3 * per) + phase))))
    return out


def _orbit(space: CameraSpace, rng: np.random.Generator, n: int,
           prev: _State | None) -> list[_State]:
    f = space.focus
    for k in range(400):
        if prev is not None and k < 200:
            off = prev.c[:2] - f[:2]
            r = float(np.clip(np.hypot(*off), *space.orbit_radius))
            th0 = float(np.degrees(np.arctan2(off[1], off[0])))
            z = float(np.clip(prev.c[2], *space.orbit_height))
        else:
            r = float(rng.uniform(*space.orbit_radius))
            th0 = float(rng.uniform(-180, 180))
            z = float(rng.uniform(*space.orbit_height))
        dth = float(rng.choice([-1, 1]) * rng.uniform(3, 10) * (1.0 if k < 300 else 0.4))
        i0 = 0 if prev is None else 1
        th = np.deg2rad(th0 + dth * np.arange(i0, i0 + n))
        zs = z + 0.03 * np.sin(np.arange(n) * 0.5)
        cs = np.stack([f[0] + r * np.cos(th), f[1] + r * np.sin(th), zs], 1)
        if space.contains(cs).all():
            break
    else:
        raise RuntimeError("orbit: no orbit of the requested length fits the camera space")
    out = []
    for c in cs:
        target = f + rng.normal(0, 0.02 * r, 3)
        yaw, pitch = yaw_pitch_towards(c, target)
        out.append(_State(c, yaw, pitch, float(rng.uniform(-1, 1))))
    return out


def _rotation(space: CameraSpace, rng: np.random.Generator, n: int,
              prev: _State | None) -> list[_State]:
    s = prev if prev is not None else _fresh(space, rng)
    sign = rng.choice([-1.0, 1.0])
    out = [] if prev is not None else [s]
    while len(out) < n:
        pitch = float(np.clip(s.pitch + rng.uniform(-2, 2), *space.pitch))
        s = _State(s.c, s.yaw + sign * rng.uniform(2, 8), pitch,
                   float(np.clip(s.roll + rng.uniform(-1, 1), -3, 3)))
        out.append(s)
    return out


def _small_step(space: CameraSpace, rng: np.random.Generator, c: np.ndarray, lo: float,
                hi: float) -> np.ndarray:
    for _ in range(200):
        d = rng.normal(size=3) * np.array([1.0, 1.0, 0.4])
        d = unit3(d)
        c2 = c + rng.uniform(lo, hi) * d
        if space.contains(c2):
            return c2
    raise RuntimeError("camera space: no allowed step from the current centre")


def _tiny(space: CameraSpace, rng: np.random.Generator, n: int,
          prev: _State | None) -> list[_State]:
    s = prev if prev is not None else _fresh(space, rng)
    out = [] if prev is not None else [s]
    while len(out) < n:
        c = _small_step(space, rng, s.c, 0.0105, 0.0295)
        s = _State(c, s.yaw + rng.uniform(-0.8, 0.8),
                   float(np.clip(s.pitch + rng.uniform(-0.5, 0.5), *space.pitch)),
                   float(np.clip(s.roll + rng.uniform(-0.3, 0.3), -3, 3)))
        out.append(s)
    return out


def _jumps(lo: float, hi: float) -> Callable[..., list[_State]]:
    def gen(space: CameraSpace, rng: np.random.Generator, n: int,
            prev: _State | None) -> list[_State]:
        s = prev if prev is not None else _fresh(space, rng)
        out = [] if prev is not None else [s]
        T_prev = s.pose()
        while len(out) < n:
            for _ in range(500):
                c = _small_step(space, rng, s.c, 0.5 * space.step, 2.0 * space.step)
                yaw = s.yaw + rng.choice([-1, 1]) * rng.uniform(lo, hi)
                pitch = float(rng.uniform(*space.pitch))
                cand = _State(c, yaw, pitch, float(rng.uniform(-3, 3)))
                T = cand.pose()
                if lo <= rotation_angle_deg(T_prev, T) <= hi:
                    break
            else:  # pragma: no cover - the yaw range alone always satisfies the bounds
                raise RuntimeError("jump: could not meet the relative-rotation range")
            s, T_prev = cand, T
            out.append(s)
        return out
    return gen


_REGIMES: dict[str, Callable[..., list[_State]]] = {
    "forward": _forward, "orbit": _orbit, "rotation": _rotation, "tiny_baseline": _tiny,
    "low_overlap": _jumps(50.0, 80.0), "extreme": _jumps(90.0, 180.0),
}


def make_trajectory(scene: Scene | CameraSpace, kind: str, n_frames: int,
                    seed: int | np.random.Generator = 0) -> Trajectory:
    """A trajectory of ``n_frames`` >= 1 poses of regime ``kind`` (see :data:`TRAJECTORIES`)
    inside ``scene``'s camera space; deterministic for an integer ``seed``."""
    if kind not in TRAJECTORIES:
        raise ValueError(f"kind: unknown trajectory {kind!r}; expected one of {TRAJECTORIES}")
    if int(n_frames) < 1:
        raise ValueError(f"n_frames: must be >= 1, got {n_frames}")
    n = int(n_frames)
    space = scene.space if isinstance(scene, Scene) else scene
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(
        np.random.SeedSequence([int(seed), TRAJECTORIES.index(kind), 202]))
    if kind != "mixed":
        states = _REGIMES[kind](space, rng, n, None)
        labels = [kind] * n
    else:
        names = list(_REGIMES)
        states, labels = [], []
        prev, last = None, None
        while len(states) < n:
            name = names[int(rng.integers(len(names)))]
            if name == last:
                continue
            m = min(int(rng.integers(4, 11)), n - len(states))
            seg = _REGIMES[name](space, rng, m, prev)
            states += seg
            labels += [name] * m
            prev, last = seg[-1], name
    poses = np.stack([s.pose() for s in states])
    return Trajectory(poses, np.array(labels), kind)
