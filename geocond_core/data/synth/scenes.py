"""The three synthetic scene families: ``indoor``, ``object`` and ``outdoor``.

World frame: metres, z up, floor / ground at z = 0. A :class:`Scene` holds its primitives,
a texture atlas with the texel density of every texture, a light, and a
:class:`CameraSpace` that tells trajectory generators where a camera may be (a box of
allowed centres minus vertical keep-out discs around objects, so cameras never enter
geometry) and what to look at.

Family statistics (depth of the visible surfaces):

- ``indoor``: a 4-7 m x 3.6-6 m room (floor, four walls, ceiling) with cabinets, shelves,
  cylinders along the walls and a low central table; depths ~1-6 m; point light.
- ``object``: a group of boxes and cylinders on a table in a large room, cameras on a
  0.6-1.0 m orbit looking down at it; depths ~0.5-2 m over the table, 3-5 m at the walls.
- ``outdoor``: a street (asphalt, sidewalks) lined with building boxes of varied heights and
  setbacks, parked-car boxes, poles and a central monument; depths ~3-60+ m; the sky is
  not geometry (invalid depth); sun light.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from geocond_core.data.synth.primitives import Cylinder, Primitive, Quad, box_quads
from geocond_core.data.synth.textures import (
    TextureAtlas,
    make_detail_texture,
    make_texture,
    texture_side,
)

#: Scene families understood by :func:`make_scene`.
FAMILIES: tuple[str, ...] = ("indoor", "object", "outdoor")

@dataclass(frozen=True, eq=False)
class CameraSpace:
    """Where cameras may be and what they look at (world frame, metres, degrees).

    ``lo``/``hi`` (3,) box of allowed centres; ``keep_out`` rows ``(cx, cy, r)`` are vertical
    discs no centre may enter; ``focus`` (3,) the point of interest (orbit centre);
    ``orbit_radius`` / ``orbit_height`` ranges of the horizontal orbit radius and of the
    camera height; ``step`` a typical forward step; ``pitch`` range of free-looking pitch
    (positive up); ``headings`` preferred forward headings (yaw about +z from +x), or empty.
    """

    lo: np.ndarray
    hi: np.ndarray
    keep_out: np.ndarray
    focus: np.ndarray
    orbit_radius: tuple[float, float]
    orbit_height: tuple[float, float]
    step: float
    pitch: tuple[float, float]
    headings: tuple[float, ...] = ()

    def contains(self, c: np.ndarray) -> np.ndarray:
        """Whether centres ``c`` (*, 3) are allowed; (*,) bool."""
        c = np.asarray(c, np.float64)
        ok = np.all((c >= self.lo) & (c <= self.hi), axis=-1)
        for cx, cy, r in self.keep_out:
            ok &= np.hypot(c[..., 0] - cx, c[..., 1] - cy) > r
        return ok

    def sample(self, rng: np.random.Generator, tries: int = 1000) -> np.ndarray:
        """A uniformly random allowed centre (3,)."""
        for _ in range(tries):
            c = rng.uniform(self.lo, self.hi)
            if self.contains(c):
                return c
        raise RuntimeError("camera space: could not sample an allowed centre")


@dataclass(frozen=True, eq=False)
class Light:
    """Lambertian light: ``shade = gain * (ambient + (1 - ambient) * max(0, n . l))`` where
    ``l`` is the unit vector to ``position`` (point light) or ``direction`` (sun, towards the
    light)."""

    ambient: float
    position: np.ndarray | None = None
    direction: np.ndarray | None = None
    gain: float = 1.0


@dataclass(frozen=True, eq=False)
class Scene:
    """A renderable scene. ``density`` (T,) texels per metre of each atlas texture.

    ``detail`` is the atlas id of a shared grey detail texture (or -1 for none), sampled at
    ``detail_scale`` x each surface's texel density with a per-texture offset
    ``detail_offset`` (T, 2) texels and applied as ``colour * (1 + detail_gain (2 d - 1))``;
    ``boxes`` (B, 7) rows ``(cx, cy, cz, hx, hy, hz, yaw_deg)`` of the scene's solid boxes.
    """

    family: str
    seed: int
    primitives: tuple[Primitive, ...]
    atlas: TextureAtlas
    density: np.ndarray
    light: Light
    space: CameraSpace
    sky: bool = False
    hfov_deg: float = 60.0
    boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))
    detail: int = -1
    detail_scale: float = 4.0
    detail_gain: float = 0.35
    detail_offset: np.ndarray | None = None
    sky_colours: np.ndarray = field(default_factory=lambda: np.array(
        [[0.80, 0.86, 0.93], [0.35, 0.55, 0.85]], np.float32))

    def inside_solid(self, p: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Whether points ``p`` (*, 3) lie inside (or within ``margin`` of) a box or a
        cylinder of the scene; (*,) bool. Boxes are the rows ``(cx, cy, cz, hx, hy, hz, yaw)``
        of ``boxes``."""
        p = np.asarray(p, np.float64)
        out = np.zeros(p.shape[:-1], bool)
        for cx, cy, cz, hx, hy, hz, yaw in self.boxes:
            ca, sa = np.cos(np.deg2rad(yaw)), np.sin(np.deg2rad(yaw))
            dx, dy = p[..., 0] - cx, p[..., 1] - cy
            lx, ly = ca * dx + sa * dy, -sa * dx + ca * dy
            out |= ((np.abs(lx) <= hx + margin) & (np.abs(ly) <= hy + margin)
                    & (np.abs(p[..., 2] - cz) <= hz + margin))
        for prim in self.primitives:
            if isinstance(prim, Cylinder):
                d = np.hypot(p[..., 0] - prim.center_xy[0], p[..., 1] - prim.center_xy[1])
                out |= ((d <= prim.radius + margin) & (p[..., 2] >= prim.z0 - margin)
                        & (p[..., 2] <= prim.z1 + margin))
        return out


class _Builder:
    """Collects primitives and generates one texture per surface at a texel density."""

    def __init__(self, rng: np.random.Generator, density: float, max_side: int = 1024):
        self.rng = rng
        self.density = density
        self.max_side = max_side
        self.textures: list[np.ndarray] = []
        self.dens: list[float] = []
        self.prims: list[Primitive] = []
        self.boxes: list[list[float]] = []

    def texture(self, style: str, ext_u: float, ext_v: float, density: float | None = None,
                max_side: int | None = None) -> int:
        d = self.density if density is None else density
        hi = self.max_side if max_side is None else max_side
        w = texture_side(ext_u, d, hi=hi)
        h = texture_side(ext_v, d, hi=hi)
        self.textures.append(make_texture(self.rng, h, w, style))
        self.dens.append(d)
        return len(self.textures) - 1

    def quad(self, center, axis_u, axis_v, half_u, half_v, style: str, **kw) -> None:
        t = self.texture(style, 2 * half_u, 2 * half_v, **kw)
        self.prims.append(Quad(np.asarray(center, float), np.asarray(axis_u, float),
                               np.asarray(axis_v, float), half_u, half_v, t))

    def box(self, center, half, yaw: float, style: str, *, top_style: str | None = None,
            skip: tuple[int, ...] = (), face_density: tuple[float, ...] | None = None,
            **kw) -> None:
        """A box standing on a surface (no bottom face); faces in ``skip`` (0..4 for +x, -x,
        +y, -y, +z) are omitted; ``face_density`` per face overrides the texel density."""
        h = np.asarray(half, float)
        ext = [(h[1], h[2]), (h[1], h[2]), (h[0], h[2]), (h[0], h[2]), (h[0], h[1])]
        styles = [style] * 4 + [top_style or style]
        tex = []
        for k, (s, (a, b)) in enumerate(zip(styles, ext)):
            if k in skip:
                tex.append(0)
                continue
            kk = dict(kw)
            if face_density is not None:
                kk["density"] = face_density[k]
            tex.append(self.texture(s, 2 * a, 2 * b, **kk))
        self.prims.extend(box_quads(center, h, yaw, tuple(tex) + (tex[-1],), skip=skip))
        self.boxes.append([*np.asarray(center, float), *h, float(yaw)])

    def cylinder(self, cxy, z0, z1, r, style: str, *, cap_style: str | None = None,
                 **kw) -> None:
        side = self.texture(style, 2 * np.pi * r, z1 - z0, **kw)
        cap = self.texture(cap_style or style, 2 * r, 2 * r, **kw)
        self.prims.append(Cylinder(np.asarray(cxy, float), z0, z1, r, side, cap))

    def scene(self, family: str, seed: int, light: Light, space: CameraSpace, *,
              sky: bool = False, hfov: float = 60.0) -> Scene:
        self.textures.append(make_detail_texture(self.rng, 256))
        self.dens.append(1.0)
        n = len(self.textures)
        offset = self.rng.uniform(0, 256, (n, 2)).astype(np.float32)
        return Scene(family, seed, tuple(self.prims), TextureAtlas.build(self.textures),
                     np.asarray(self.dens, np.float32), light, space, sky, hfov,
                     np.asarray(self.boxes, np.float64).reshape(-1, 7), detail=n - 1,
                     detail_offset=offset)


def _room(b: _Builder, lx: float, ly: float, lz: float, *, wall: str = "wall") -> None:
    """Floor, ceiling and four walls of an axis-aligned room centred on the origin, normals
    pointing inward; wall textures have v running down (rows from the ceiling)."""
    hx, hy, hz = lx / 2, ly / 2, lz / 2
    b.quad([0, 0, 0], [1, 0, 0], [0, 1, 0], hx, hy, "floor")  # normal +z
    b.quad([0, 0, lz], [1, 0, 0], [0, -1, 0], hx, hy, "ceiling")  # normal -z
    b.quad([-hx, 0, hz], [0, -1, 0], [0, 0, -1], hy, hz, wall)  # normal +x
    b.quad([hx, 0, hz], [0, 1, 0], [0, 0, -1], hy, hz, wall)  # normal -x
    b.quad([0, -hy, hz], [1, 0, 0], [0, 0, -1], hx, hz, wall)  # normal +y
    b.quad([0, hy, hz], [-1, 0, 0], [0, 0, -1], hx, hz, wall)  # normal -y


def _indoor(seed: int, rng: np.random.Generator) -> Scene:
    lx, ly, lz = rng.uniform(4.0, 7.0), rng.uniform(3.6, 6.0), rng.uniform(2.5, 3.0)
    b = _Builder(rng, density=80.0, max_side=512)
    _room(b, lx, ly, lz)
    hx, hy = lx / 2, ly / 2
    band = 0.75  # furniture stays within this distance of the walls
    placed: list[tuple[float, float, float, float]] = []  # footprints x0, x1, y0, y1

    def free(x0, x1, y0, y1):
        return all(x1 < a0 or x0 > a1 or y1 < b0 or y0 > b1 for a0, a1, b0, b1 in placed)

    n_items = int(rng.integers(5, 10))
    for _ in range(60):
        if len(placed) >= n_items:
            break
        wall = int(rng.integers(4))
        along = hx if wall < 2 else hy
        w = rng.uniform(0.4, 1.4)
        d = rng.uniform(0.25, min(0.6, band - 0.05))
        s = rng.uniform(-along + w / 2 + 0.05, along - w / 2 - 0.05)
        gap = 0.02
        if wall == 0:
            cx, cy, hw = s, -hy + gap + d / 2, (w / 2, d / 2)
        elif wall == 1:
            cx, cy, hw = s, hy - gap - d / 2, (w / 2, d / 2)
        elif wall == 2:
            cx, cy, hw = -hx + gap + d / 2, s, (d / 2, w / 2)
        else:
            cx, cy, hw = hx - gap - d / 2, s, (d / 2, w / 2)
        fp = (cx - hw[0], cx + hw[0], cy - hw[1], cy + hw[1])
        if not free(*fp):
            continue
        placed.append(fp)
        if rng.random() < 0.3:
            r = min(hw) * 0.95
            b.cylinder([cx, cy], 0.0, rng.uniform(0.3, 1.2), r,
                       ("furniture", "label", "wood")[int(rng.integers(3))])
        else:
            h = rng.uniform(0.4, min(2.2, lz - 0.3))
            b.box([cx, cy, h / 2], [hw[0], hw[1], h / 2], 0.0,
                  ("furniture", "wood", "label")[int(rng.integers(3))])
            if rng.random() < 0.5 and h < 1.5:  # something standing on it
                s2 = rng.uniform(0.08, min(hw) * 0.9)
                h2 = rng.uniform(0.1, 0.4)
                b.box([cx, cy, h + h2 / 2], [s2, s2, h2 / 2], rng.uniform(0, 90), "label")
    # central low table with a few items on it
    tw, td, th = rng.uniform(0.5, 0.8), rng.uniform(0.3, 0.5), rng.uniform(0.4, 0.7)
    tcx, tcy = rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3)
    b.box([tcx, tcy, th / 2], [tw, td, th / 2], rng.uniform(-20, 20), "wood")
    for _ in range(int(rng.integers(1, 4))):
        s2 = rng.uniform(0.05, 0.15)
        h2 = rng.uniform(0.05, 0.25)
        p = [tcx + rng.uniform(-0.5, 0.5) * tw, tcy + rng.uniform(-0.5, 0.5) * td]
        if rng.random() < 0.5:
            b.cylinder(p, th, th + h2, s2, "label")
        else:
            b.box([p[0], p[1], th + h2 / 2], [s2, s2, h2 / 2], rng.uniform(0, 90), "label")
    m = band + 0.3
    space = CameraSpace(
        lo=np.array([-hx + m, -hy + m, 1.2]), hi=np.array([hx - m, hy - m, min(1.8, lz - 0.5)]),
        keep_out=np.zeros((0, 3)), focus=np.array([tcx, tcy, th]),
        orbit_radius=(0.8, max(0.9, min(hx, hy) - m)), orbit_height=(1.2, min(1.8, lz - 0.5)),
        step=0.12, pitch=(-20.0, 5.0))
    light = Light(0.45, position=np.array([rng.uniform(-hx, hx) * 0.5,
                                           rng.uniform(-hy, hy) * 0.5, lz - 0.05]))
    return b.scene("indoor", seed, light, space, hfov=65.0)


def _object(seed: int, rng: np.random.Generator) -> Scene:
    b = _Builder(rng, density=300.0, max_side=1024)
    lx, ly, lz = rng.uniform(5.0, 7.0), rng.uniform(5.0, 7.0), 3.0
    b.density = 60.0
    _room(b, lx, ly, lz)
    b.density = 300.0
    tx, ty, th = rng.uniform(0.9, 1.1), rng.uniform(0.7, 0.9), rng.uniform(0.72, 0.78)
    top = 0.04
    b.box([0, 0, th - top / 2], [tx, ty, top / 2], 0.0, "table", density=300.0)
    for sx in (-1, 1):
        for sy in (-1, 1):
            b.box([sx * (tx - 0.06), sy * (ty - 0.06), (th - top) / 2],
                  [0.03, 0.03, (th - top) / 2], 0.0, "wood", density=100.0)
    # the object group: boxes and cylinders within 0.35 m of the table centre
    placed: list[tuple[float, float, float]] = []
    for _ in range(80):
        if len(placed) >= int(rng.integers(5, 9)):
            break
        r = rng.uniform(0.05, 0.13)
        p = rng.uniform(-0.3, 0.3, 2)
        if np.hypot(*p) + r > 0.38 or any(np.hypot(*(p - q[:2])) < r + q[2] + 0.01
                                         for q in placed):
            continue
        placed.append((p[0], p[1], r))
        h = rng.uniform(0.08, 0.3)
        if rng.random() < 0.45:
            b.cylinder(p, th, th + h, r, "label")
        else:
            s = r / np.sqrt(2)
            b.box([p[0], p[1], th + h / 2], [s, s * rng.uniform(0.6, 1.0), h / 2],
                  rng.uniform(0, 90), "label")
    focus = np.array([0.0, 0.0, th + 0.06])
    space = CameraSpace(
        lo=np.array([-1.3, -1.3, th + 0.3]), hi=np.array([1.3, 1.3, th + 0.8]),
        keep_out=np.array([[0.0, 0.0, 0.55]]), focus=focus, orbit_radius=(0.6, 1.0),
        orbit_height=(th + 0.35, th + 0.75), step=0.04, pitch=(-45.0, -20.0))
    light = Light(0.45, position=np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), 2.8]))
    return b.scene("object", seed, light, space, hfov=55.0)


def _outdoor(seed: int, rng: np.random.Generator) -> Scene:
    b = _Builder(rng, density=24.0, max_side=512)
    half_len = 50.0
    w = rng.uniform(14.0, 22.0)  # facade to facade
    side = 2.5  # sidewalk width
    hw = w / 2
    # road and sidewalks in 25 m segments (each its own texture, so no repetition)
    for x in np.arange(-half_len, half_len, 25.0):
        cx = x + 12.5
        b.quad([cx, 0, 0], [1, 0, 0], [0, 1, 0], 12.5, hw - side, "ground", density=20.0)
        for sy in (-1, 1):
            b.quad([cx, sy * (hw - side / 2), 0.0], [1, 0, 0], [0, 1, 0], 12.5, side / 2,
                   "sidewalk", density=32.0)
    # building rows on both sides; their fronts face the street
    for sy in (-1, 1):
        x = -half_len
        while x < half_len:
            bw = min(rng.uniform(8.0, 20.0), half_len - x)
            if bw < 3.0:
                break
            set_back = rng.uniform(0.0, 1.5)
            depth = 10.0
            height = rng.uniform(7.0, 24.0)
            cy = sy * (hw + set_back + depth / 2)
            b.box([x + bw / 2, cy, height / 2], [bw / 2, depth / 2, height / 2], 0.0, "facade",
                  skip=(4, 3 if sy < 0 else 2), face_density=(8.0, 8.0, 24.0, 24.0, 8.0))
            x += bw + (rng.uniform(2.0, 6.0) if rng.random() < 0.25 else 0.0)
    # buildings closing the street at both ends
    for sx in (-1, 1):
        height = rng.uniform(10.0, 25.0)
        b.box([sx * (half_len + 5.0), 0.0, height / 2], [5.0, hw + 12.0, height / 2], 0.0,
              "facade", skip=(4, 0 if sx > 0 else 1, 2, 3),
              face_density=(16.0, 16.0, 8.0, 8.0, 8.0))
    # parked cars (boxes) along the kerbs, poles (cylinders)
    for sy in (-1, 1):
        for x in np.arange(-half_len + 5, half_len - 5, 9.0):
            if rng.random() < 0.45:
                cx = x + rng.uniform(-2, 2)
                b.box([cx, sy * (hw - side - 1.1), 0.75], [2.1, 0.9, 0.75], rng.uniform(-3, 3),
                      "furniture", density=40.0)
            if rng.random() < 0.35:
                b.cylinder([x + 4.5, sy * (hw - side + 0.4)], 0.0, rng.uniform(3, 6), 0.12,
                           "stone", density=40.0)
    # central monument: a plinth and a column
    b.box([0, 0, 0.6], [1.0, 1.0, 0.6], rng.uniform(0, 90), "stone", density=48.0)
    b.cylinder([0, 0], 1.2, rng.uniform(4.0, 7.0), 0.45, "stone", density=48.0)
    lo_y = hw - side - 2.5  # camera stays in the street, clear of the parked cars
    space = CameraSpace(
        lo=np.array([-25.0, -lo_y, 1.4]), hi=np.array([25.0, lo_y, 2.0]),
        keep_out=np.array([[0.0, 0.0, 2.5]]), focus=np.array([0.0, 0.0, 2.5]),
        orbit_radius=(3.5, max(3.6, lo_y)), orbit_height=(1.4, 2.0), step=1.0,
        pitch=(-5.0, 15.0), headings=(0.0, 180.0))
    az = np.deg2rad(rng.uniform(-180, 180))
    el = np.deg2rad(rng.uniform(30, 55))
    sun = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    light = Light(0.55, direction=sun, gain=1.2)
    return b.scene("outdoor", seed, light, space, sky=True, hfov=70.0)


def make_scene(family: str, seed: int) -> Scene:
    """Build a scene of ``family`` (one of :data:`FAMILIES`); deterministic for ``seed``."""
    if family not in FAMILIES:
        raise ValueError(f"family: unknown scene family {family!r}; expected one of {FAMILIES}")
    seed = int(seed)
    if seed < 0:
        raise ValueError(f"seed: must be >= 0, got {seed}")
    rng = np.random.default_rng(np.random.SeedSequence([seed, FAMILIES.index(family), 101]))
    return {"indoor": _indoor, "object": _object, "outdoor": _outdoor}[family](seed, rng)
