"""Scene primitives and vectorised ray-primitive intersection.

World frame: metres, z up (gravity along -z). Rays are ``o + t d`` with one origin ``o`` (3,)
(the camera centre) and directions ``d`` (h, w, 3) float32 whose camera-frame z component is
1, so the ray parameter ``t`` *is* the z-depth of the hit.

Two primitive types cover planes, boxes and cylinders:

- :class:`Quad` — a one-sided rectangle (planes, walls, box faces; :func:`box_quads`). Rays
  that reach its back side do not hit it.
- :class:`Cylinder` — a vertical cylinder seen from outside: side surface plus top and bottom
  discs.

Each primitive intersects a block of rays at once (:meth:`Quad.intersect`,
:meth:`Cylinder.intersect`) and reports the hit parameter (``inf`` where missed), surface
coordinates in metres and the unit normal facing the ray; :meth:`screen_box` bounds the
pixels a primitive can cover, so the renderer only casts the rays that can hit it. Ray-plane
and ray-cylinder intersection follow Pharr, Jakob & Humphreys, "Physically Based Rendering"
(3rd ed.), Sec. 3.1-3.2.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

_EPS = 1e-6


def dot3(a: np.ndarray, b: np.ndarray) -> float:
    """``a . b`` for (3,) vectors in plain floating point (BLAS kernels differ in the last
    bits between CPU types; geometry must not, for bit-deterministic rendering)."""
    return float(a[0]) * float(b[0]) + float(a[1]) * float(b[1]) + float(a[2]) * float(b[2])


def unit3(a: np.ndarray) -> np.ndarray:
    """``a / |a|`` for a (3,) vector, without BLAS."""
    return np.asarray(a, np.float64) / np.sqrt(dot3(a, a))
_BOX_EDGES = np.array([[0, 1], [1, 3], [3, 2], [2, 0], [4, 5], [5, 7], [7, 6], [6, 4],
                       [0, 4], [1, 5], [2, 6], [3, 7]])
_QUAD_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0]])


@dataclass(frozen=True, eq=False)
class Hit:
    """Intersection of a block of rays with one primitive; all arrays ``(h, w)`` float32
    except ``normal`` ``(h, w, 3)`` and ``texture`` (an atlas id, or ``(h, w)`` int32 ids).
    ``t`` is ``inf`` where the ray misses."""

    t: np.ndarray
    u: np.ndarray
    v: np.ndarray
    normal: np.ndarray
    texture: np.ndarray | int


def _as3(x: object, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected a finite (3,) vector, got shape {a.shape}")
    return a


def screen_box(vertices: np.ndarray, edges: np.ndarray, cam_from_world: np.ndarray,
               K: np.ndarray, width: int, height: int,
               near: float = 1e-3) -> tuple[int, int, int, int] | None:
    """Pixel bounds ``(x0, x1, y0, y1)`` (half-open) of a convex polytope's projection.

    The polytope (``vertices`` (V, 3) world, ``edges`` (E, 2)) is clipped to ``z > near`` in
    the camera frame (in-front vertices plus edge/near-plane crossings) before projecting;
    ``None`` when nothing lies in front of the camera or inside the image.
    """
    R = cam_from_world[:3, :3]
    pc = (vertices[:, None, :] * R[None, :, :]).sum(-1) + cam_from_world[:3, 3]
    z = pc[:, 2]
    pts = [pc[z > near]]
    a, b = pc[edges[:, 0]], pc[edges[:, 1]]
    za, zb = a[:, 2], b[:, 2]
    cross = (za - near) * (zb - near) < 0
    if np.any(cross):
        s = (near - za[cross]) / (zb[cross] - za[cross])
        pts.append(a[cross] + s[:, None] * (b[cross] - a[cross]))
    p = np.concatenate(pts, 0)
    if p.shape[0] == 0:
        return None
    zz = np.maximum(p[:, 2], near)
    x = K[0, 0] * p[:, 0] / zz + K[0, 1] * p[:, 1] / zz + K[0, 2]
    y = K[1, 1] * p[:, 1] / zz + K[1, 2]
    x0 = int(max(0, np.floor(x.min()) - 1))
    x1 = int(min(width, np.ceil(x.max()) + 2))
    y0 = int(max(0, np.floor(y.min()) - 1))
    y1 = int(min(height, np.ceil(y.max()) + 2))
    if x0 >= x1 or y0 >= y1:
        return None
    return x0, x1, y0, y1


@dataclass(frozen=True, eq=False)
class Quad:
    """A one-sided rectangle ``center + a * axis_u + b * axis_v``, ``|a| <= half_u``,
    ``|b| <= half_v``; its front normal is ``axis_u x axis_v``. Surface coordinates
    ``(u, v) = (a + half_u, b + half_v)`` in metres. ``texture`` indexes the scene atlas."""

    center: np.ndarray
    axis_u: np.ndarray
    axis_v: np.ndarray
    half_u: float
    half_v: float
    texture: int = 0
    normal: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        c = _as3(self.center, "center")
        au = _as3(self.axis_u, "axis_u")
        av = _as3(self.axis_v, "axis_v")
        au = unit3(au)
        av = av - au * dot3(av, au)
        nv = np.sqrt(dot3(av, av))
        if nv < 1e-9:
            raise ValueError("axis_v: parallel to axis_u")
        av = av / nv
        if not (self.half_u > 0 and self.half_v > 0):
            raise ValueError(f"half_u/half_v: must be > 0, got {self.half_u}, {self.half_v}")
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "axis_u", au)
        object.__setattr__(self, "axis_v", av)
        object.__setattr__(self, "normal", np.cross(au, av))

    @property
    def extent(self) -> tuple[float, float]:
        """Side lengths (u, v) in metres."""
        return 2.0 * self.half_u, 2.0 * self.half_v

    def vertices(self) -> tuple[np.ndarray, np.ndarray]:
        """Corners (4, 3) and edges (4, 2) for :func:`screen_box`."""
        du = self.axis_u * self.half_u
        dv = self.axis_v * self.half_v
        c = self.center
        return np.stack([c - du - dv, c + du - dv, c + du + dv, c - du + dv]), _QUAD_EDGES

    def faces(self, origin: np.ndarray) -> bool:
        """Whether ``origin`` is on the front side (otherwise no ray from it can hit)."""
        return dot3(origin - self.center, self.normal) > _EPS

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> Hit:
        """Intersect rays ``origin + t dirs`` (dirs (h, w, 3)) with the front side."""
        n = self.normal.astype(np.float32)
        oc = (origin - self.center)
        num = -dot3(oc, self.normal)  # < 0 when in front
        den = dirs[..., 0] * n[0] + dirs[..., 1] * n[1] + dirs[..., 2] * n[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.float32(num) / den
        au = self.axis_u.astype(np.float32)
        av = self.axis_v.astype(np.float32)
        a = np.float32(dot3(oc, self.axis_u)) + t * (dirs[..., 0] * au[0] + dirs[..., 1] * au[1]
                                                 + dirs[..., 2] * au[2])
        b = np.float32(dot3(oc, self.axis_v)) + t * (dirs[..., 0] * av[0] + dirs[..., 1] * av[1]
                                                 + dirs[..., 2] * av[2])
        ok = (den < 0) & (t > _EPS) & (np.abs(a) <= self.half_u) & (np.abs(b) <= self.half_v)
        t = np.where(ok, t, np.float32(np.inf))
        normal = np.broadcast_to(n, dirs.shape)
        return Hit(t, a + np.float32(self.half_u), b + np.float32(self.half_v), normal,
                   self.texture)


def box_quads(center: object, half: object, yaw_deg: float = 0.0,
              textures: tuple[int, ...] | int = 0, *, bottom: bool = False,
              skip: tuple[int, ...] = ()) -> list[Quad]:
    """The outward faces of a box rotated by ``yaw_deg`` about world z.

    ``half`` (3,) half extents along the box's own x, y, z; ``textures`` one id or one per
    face in the order +x, -x, +y, -y, +z, -z. The bottom face (-z) is omitted unless
    ``bottom`` (boxes stand on something); faces whose index is in ``skip`` are omitted
    (faces no camera can see).
    """
    c = _as3(center, "center")
    h = _as3(half, "half")
    if np.any(h <= 0):
        raise ValueError(f"half: extents must be > 0, got {h}")
    ya = np.deg2rad(yaw_deg)
    ex = np.array([np.cos(ya), np.sin(ya), 0.0])
    ey = np.array([-np.sin(ya), np.cos(ya), 0.0])
    ez = np.array([0.0, 0.0, 1.0])
    tex = (textures,) * 6 if isinstance(textures, (int, np.integer)) else tuple(textures)
    if len(tex) != 6:
        raise ValueError(f"textures: need 1 or 6 texture ids, got {len(tex)}")
    # (normal axis, half along it, u axis, half_u, v axis, half_v) with u x v = outward normal
    spec = [
        (ex, h[0], ey, h[1], ez, h[2]), (-ex, h[0], -ey, h[1], ez, h[2]),
        (ey, h[1], -ex, h[0], ez, h[2]), (-ey, h[1], ex, h[0], ez, h[2]),
        (ez, h[2], ex, h[0], ey, h[1]), (-ez, h[2], ex, h[0], -ey, h[1]),
    ]
    out = []
    for k, (n, hn, u, hu, v, hv) in enumerate(spec):
        if (k == 5 and not bottom) or k in skip:
            continue
        # v axis of the side faces is -z (image rows run down the texture) -> flip u to keep
        # the normal outward: (-u) x (-z) = u x z
        if k < 4:
            u, v = -u, -v
        out.append(Quad(c + n * hn, u, v, float(hu), float(hv), int(tex[k])))
    return out


@dataclass(frozen=True, eq=False)
class Cylinder:
    """A vertical cylinder of ``radius`` around ``(cx, cy)`` for ``z0 <= z <= z1``, seen from
    outside. Side coordinates: ``u`` arc length (m) from the +x direction counter-clockwise,
    ``v = z1 - z``; disc coordinates: ``(x - cx + radius, y - cy + radius)``."""

    center_xy: np.ndarray
    z0: float
    z1: float
    radius: float
    texture: int = 0
    cap_texture: int = 0

    def __post_init__(self) -> None:
        c = np.asarray(self.center_xy, np.float64)
        if c.shape != (2,) or not np.all(np.isfinite(c)):
            raise ValueError(f"center_xy: expected a finite (2,) vector, got shape {c.shape}")
        if not (self.radius > 0 and self.z1 > self.z0):
            raise ValueError(f"radius/z0/z1: need radius > 0 and z1 > z0, got "
                             f"{self.radius}, {self.z0}, {self.z1}")
        object.__setattr__(self, "center_xy", c)

    def vertices(self) -> tuple[np.ndarray, np.ndarray]:
        """Corners (8, 3) of the bounding box and its edges (12, 2)."""
        r = self.radius
        xs = self.center_xy[0] + np.array([-r, r])
        ys = self.center_xy[1] + np.array([-r, r])
        zs = np.array([self.z0, self.z1])
        v = np.array([[x, y, z] for z in zs for y in ys for x in xs])
        return v, _BOX_EDGES

    def contains(self, p: np.ndarray, margin: float = 0.0) -> bool:
        """Whether point ``p`` (3,) lies inside the cylinder grown by ``margin``."""
        d = np.hypot(p[0] - self.center_xy[0], p[1] - self.center_xy[1])
        return bool(d <= self.radius + margin and self.z0 - margin <= p[2] <= self.z1 + margin)

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> Hit:
        """Nearest entry point of rays ``origin + t dirs`` (dirs (h, w, 3)); side or caps."""
        ox = np.float32(origin[0] - self.center_xy[0])
        oy = np.float32(origin[1] - self.center_xy[1])
        oz = float(origin[2])
        r = np.float32(self.radius)
        dx, dy, dz = dirs[..., 0], dirs[..., 1], dirs[..., 2]
        inf = np.float32(np.inf)
        # side: |o_xy + t d_xy|^2 = r^2, entry root (camera outside)
        a = dx * dx + dy * dy
        b = ox * dx + oy * dy
        c = ox * ox + oy * oy - r * r
        disc = b * b - a * c
        with np.errstate(divide="ignore", invalid="ignore"):
            ts = (-b - np.sqrt(np.maximum(disc, 0))) / a
        zs = np.float32(oz) + ts * dz
        side = (disc > 0) & (c > 0) & (ts > _EPS) & (zs >= self.z0) & (zs <= self.z1)
        t = np.where(side, ts, inf)
        # cap on the camera's side (top when above, bottom when below)
        zc = self.z1 if oz > self.z1 else (self.z0 if oz < self.z0 else None)
        cap = np.zeros(dirs.shape[:2], bool)
        if zc is not None:
            with np.errstate(divide="ignore", invalid="ignore"):
                tc = np.float32(zc - oz) / dz
            px = ox + tc * dx
            py = oy + tc * dy
            cap = (tc > _EPS) & (px * px + py * py <= r * r) & (tc < t)
            t = np.where(cap, tc, t)
        tf = np.where(np.isfinite(t), t, 0)
        hx = ox + tf * dx
        hy = oy + tf * dy
        hz = np.float32(oz) + tf * dz
        ang = np.arctan2(hy, hx)
        u = np.where(cap, hx + r, (ang + np.float32(np.pi)) * r)
        v = np.where(cap, hy + r, np.float32(self.z1) - hz)
        nx = np.where(cap, 0, hx / r)
        ny = np.where(cap, 0, hy / r)
        nz = np.where(cap, np.float32(1.0 if zc == self.z1 else -1.0), 0)
        normal = np.stack([nx, ny, nz], -1).astype(np.float32)
        tex = np.where(cap, np.int32(self.cap_texture), np.int32(self.texture))
        return Hit(t.astype(np.float32), u.astype(np.float32), v.astype(np.float32), normal,
                   tex)


Primitive = Quad | Cylinder
