"""Ray-cast rendering of a :class:`~geocond_core.data.synth.scenes.Scene`.

Camera model: pinhole ``K`` (3, 3) in pixels with pixel centres at integer coordinates (the
OpenCV convention: pixel (x, y) covers [x - 0.5, x + 0.5]); camera-from-world ``T`` (4, 4) in
OpenCV axes (x right, y down, z forward). One ray per pixel centre, with camera-frame
direction ``K^-1 (x, y, 1)``, so the ray parameter of the first hit is the z-depth.

Per frame: every primitive that faces the camera is intersected with the rays inside its
projected bounding box (z-buffered, all rays of the box at once); hits are textured by
trilinear mip-mapped lookup at their surface coordinates (plus a shared detail texture at
a finer scale, so magnified close-ups keep texture), shaded by a Lambertian light,
blurred (Gaussian, ``blur_sigma`` px) and given Gaussian sensor noise (``noise_sigma``
grey levels) from a seeded generator. Rays that hit nothing see the sky (outdoor) and are
invalid in depth (depth 0). Output is bit-deterministic for the same inputs and seed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from geocond_core.data.synth.primitives import Quad, screen_box
from geocond_core.data.synth.scenes import FAMILIES, Scene, make_scene
from geocond_core.data.synth.trajectories import TRAJECTORIES, make_trajectory


@dataclass(frozen=True, eq=False)
class RenderedFrame:
    """One rendered view: ``image`` (H, W, 3) uint8 RGB, ``depth`` (H, W) float32 z-depth in
    metres (0 where not ``valid``), ``valid`` (H, W) bool, ``K`` (3, 3), ``cam_from_world``
    (4, 4) float64."""

    image: np.ndarray
    depth: np.ndarray
    valid: np.ndarray
    K: np.ndarray
    cam_from_world: np.ndarray


@dataclass(frozen=True, eq=False)
class RenderedSequence:
    """A rendered trajectory: ``images`` (N, H, W, 3) uint8, ``depth`` (N, H, W) float32,
    ``valid`` (N, H, W) bool, ``K`` (N, 3, 3), ``cam_from_world`` (N, 4, 4), ``regime`` (N,)
    per-frame trajectory regime, and ``meta`` (family, trajectory, seed, size)."""

    images: np.ndarray
    depth: np.ndarray
    valid: np.ndarray
    K: np.ndarray
    cam_from_world: np.ndarray
    regime: np.ndarray
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.images.shape[0])


def default_intrinsics(width: int, height: int, hfov_deg: float = 60.0) -> np.ndarray:
    """Square-pixel pinhole ``K`` (3, 3) with horizontal field of view ``hfov_deg`` and the
    principal point at the image centre ``((W - 1) / 2, (H - 1) / 2)``."""
    if width < 1 or height < 1:
        raise ValueError(f"width/height: must be >= 1, got {width}x{height}")
    if not 0 < hfov_deg < 180:
        raise ValueError(f"hfov_deg: must be in (0, 180), got {hfov_deg}")
    f = (width / 2.0) / np.tan(np.deg2rad(hfov_deg) / 2.0)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0],
                     [0.0, 0.0, 1.0]])


def _check_camera(K: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    K = np.asarray(K, np.float64)
    T = np.asarray(T, np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise ValueError(f"K: expected a finite (3, 3) matrix, got shape {K.shape}")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 \
            or K[2, 2] != 1:
        raise ValueError("K: expected upper-triangular pinhole with fx, fy > 0 and K[2,2] = 1")
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"cam_from_world: expected a finite (4, 4) matrix, got {T.shape}")
    R = T[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
        raise ValueError("cam_from_world: rotation block is not a proper rotation (1e-6)")
    return K, T


def camera_rays(K: np.ndarray, cam_from_world: np.ndarray, width: int,
                height: int) -> tuple[np.ndarray, np.ndarray]:
    """Camera centre (3,) float64 and world ray directions (H, W, 3) float32 whose
    camera-frame z component is 1 (``t`` along them is z-depth)."""
    K, T = _check_camera(K, cam_from_world)
    R = T[:3, :3]
    centre = -(R * T[:3, 3][:, None]).sum(0)  # -R^T t, without BLAS (bit-stable)
    xs = np.arange(width, dtype=np.float64)
    ys = np.arange(height, dtype=np.float64)
    yc = (ys - K[1, 2]) / K[1, 1]
    xc = (xs[None, :] - K[0, 2] - K[0, 1] * yc[:, None]) / K[0, 0]
    # world direction = R^T (xc, yc, 1), accumulated explicitly (no BLAS: bit-stable)
    d = (xc[..., None] * R[0][None, None, :] + yc[:, None, None] * R[1][None, None, :]
         + R[2][None, None, :])
    return centre, d.astype(np.float32)


def render_frame(scene: Scene, K: np.ndarray, cam_from_world: np.ndarray, width: int = 320,
                 height: int = 240, *, noise_seed: int | None = 0, noise_sigma: float = 2.0,
                 blur_sigma: float = 0.6) -> RenderedFrame:
    """Render ``scene`` from one camera.

    ``K`` (3, 3) pixels, ``cam_from_world`` (4, 4) OpenCV axes; ``noise_seed`` seeds the
    sensor noise (``None``: no noise); ``noise_sigma`` in grey levels (0-255);
    ``blur_sigma`` in pixels (0: no blur). Returns a :class:`RenderedFrame`.
    """
    width, height = int(width), int(height)
    centre, dirs = camera_rays(K, cam_from_world, width, height)
    K = np.asarray(K, np.float64)
    T = np.asarray(cam_from_world, np.float64)
    zbuf = np.full((height, width), np.inf, np.float32)
    ubuf = np.zeros((height, width), np.float32)
    vbuf = np.zeros((height, width), np.float32)
    tbuf = np.zeros((height, width), np.int32)
    nbuf = np.zeros((height, width, 3), np.float32)
    for prim in scene.primitives:
        if isinstance(prim, Quad) and not prim.faces(centre):
            continue
        verts, edges = prim.vertices()
        box = screen_box(verts, edges, T, K, width, height)
        if box is None:
            continue
        x0, x1, y0, y1 = box
        hit = prim.intersect(centre, dirs[y0:y1, x0:x1])
        zs = zbuf[y0:y1, x0:x1]
        m = hit.t < zs
        if not m.any():
            continue
        np.copyto(zs, hit.t, where=m)
        np.copyto(ubuf[y0:y1, x0:x1], hit.u, where=m)
        np.copyto(vbuf[y0:y1, x0:x1], hit.v, where=m)
        np.copyto(tbuf[y0:y1, x0:x1], hit.texture, where=m, casting="unsafe")
        np.copyto(nbuf[y0:y1, x0:x1], hit.normal, where=m[..., None])
    valid = np.isfinite(zbuf)
    rgb = np.empty((height, width, 3), np.float32)
    # sky (or black for closed scenes) where nothing was hit
    if scene.sky:
        dn = dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)
        e = np.sqrt(np.clip(dn[..., 2], 0.0, 1.0))[..., None]
        lo, hi = scene.sky_colours[0], scene.sky_colours[1]
        rgb[:] = lo * (1 - e) + hi * e
    else:
        rgb[:] = 0.0
    idx = np.flatnonzero(valid)
    if idx.size:
        z = zbuf.reshape(-1)[idx]
        tex = tbuf.reshape(-1)[idx]
        dens = scene.density[tex]
        d = dirs.reshape(-1, 3)[idx]
        n = nbuf.reshape(-1, 3)[idx]
        dnorm = np.sqrt(np.einsum("ij,ij->i", d, d))
        cos = np.abs(np.einsum("ij,ij->i", d, n)) / dnorm
        f = np.float32(0.5 * (K[0, 0] + K[1, 1]))
        lod = (np.log2(np.maximum(dens * z / f, 1e-6))
               + 0.5 * np.log2(1.0 / np.maximum(cos, 0.02)))
        s_tex = ubuf.reshape(-1)[idx] * dens
        t_tex = vbuf.reshape(-1)[idx] * dens
        col = scene.atlas.sample(tex, s_tex, t_tex, lod)
        if scene.detail >= 0 and scene.detail_gain > 0:
            k = np.float32(scene.detail_scale)
            off = scene.detail_offset[tex]
            det = scene.atlas.sample(np.full_like(tex, scene.detail), s_tex * k + off[:, 0],
                                     t_tex * k + off[:, 1], lod + np.log2(k))[:, :1]
            col *= 1.0 + np.float32(scene.detail_gain) * (2.0 * det - 1.0)
        light = scene.light
        if light.position is not None:
            p = centre.astype(np.float32) + z[:, None] * d
            lv = light.position.astype(np.float32) - p
            lv /= np.sqrt(np.einsum("ij,ij->i", lv, lv))[:, None]
        else:
            lv = np.broadcast_to(light.direction.astype(np.float32), n.shape)
        lam = np.maximum(np.einsum("ij,ij->i", n, lv), 0.0)
        shade = np.float32(light.gain) * (np.float32(light.ambient)
                                          + np.float32(1 - light.ambient) * lam)
        rgb.reshape(-1, 3)[idx] = col * shade[:, None]
    img = rgb * np.float32(255.0)
    if blur_sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_sigma, borderType=cv2.BORDER_REFLECT)
    if noise_seed is not None and noise_sigma > 0:
        rng = np.random.default_rng(np.random.SeedSequence([int(noise_seed), 303]))
        img = img + rng.standard_normal(img.shape, dtype=np.float32) * np.float32(noise_sigma)
    image = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    depth = np.where(valid, zbuf, np.float32(0.0)).astype(np.float32)
    return RenderedFrame(image, depth, valid, K.copy(), T.copy())


def render_sequence(scene: Scene, cam_from_world: np.ndarray, K: np.ndarray | None = None,
                    width: int = 320, height: int = 240, *, seed: int = 0,
                    regime: np.ndarray | None = None, **kw: object) -> RenderedSequence:
    """Render every pose of ``cam_from_world`` (N, 4, 4) with ``K`` (3, 3) (default: the
    family's field of view, :func:`default_intrinsics`); frame ``i``'s sensor noise is seeded
    by ``(seed, i)``. Extra keyword arguments go to :func:`render_frame`."""
    T = np.asarray(cam_from_world, np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"cam_from_world: expected (N, 4, 4), got {T.shape}")
    if K is None:
        K = default_intrinsics(width, height, scene.hfov_deg)
    noise = [int(np.random.SeedSequence([int(seed), i]).generate_state(1)[0])
             for i in range(T.shape[0])]
    frames = [render_frame(scene, K, T[i], width, height, noise_seed=noise[i], **kw)
              for i in range(T.shape[0])]
    n = len(frames)
    return RenderedSequence(
        images=np.stack([f.image for f in frames]), depth=np.stack([f.depth for f in frames]),
        valid=np.stack([f.valid for f in frames]),
        K=np.repeat(np.asarray(K, np.float64)[None], n, 0), cam_from_world=T.copy(),
        regime=np.array(["unknown"] * n) if regime is None else np.asarray(regime),
        meta={"family": scene.family, "scene_seed": scene.seed, "width": width,
              "height": height})


def render_scene(family: str, n_frames: int, trajectory: str, seed: int, width: int = 320,
                 height: int = 240) -> RenderedSequence:
    """Build scene ``(family, seed)``, a ``trajectory`` of ``n_frames`` in it and render it.

    ``family`` in :data:`~geocond_core.data.synth.scenes.FAMILIES`; ``trajectory`` in
    :data:`~geocond_core.data.synth.trajectories.TRAJECTORIES`; deterministic for the arguments.
    """
    if family not in FAMILIES:
        raise ValueError(f"family: unknown scene family {family!r}; expected one of {FAMILIES}")
    if trajectory not in TRAJECTORIES:
        raise ValueError(f"trajectory: unknown {trajectory!r}; expected one of {TRAJECTORIES}")
    scene = make_scene(family, seed)
    traj = make_trajectory(scene, trajectory, n_frames, seed)
    seq = render_sequence(scene, traj.cam_from_world, None, width, height, seed=seed,
                          regime=traj.regime)
    seq.meta.update({"trajectory": trajectory, "seed": int(seed), "n_frames": int(n_frames)})
    return seq


def render_scene_to_folder(path, family: str, n_frames: int, trajectory: str, seed: int, width: int = 320,
                           height: int = 240, *, meta: dict | None = None, overwrite: bool = False,
                           progress: bool = False, limits=None):
    """:func:`render_scene` streamed into a scene folder: each frame is written as soon as it is
    rendered (memory holds one frame, whatever ``n_frames``), ``scene.json`` last.

    Output is identical to ``write_scene_folder(path, *render_scene(...))`` with ``meta`` =
    the sequence's meta (family, scene_seed, width, height, trajectory, seed, n_frames) updated
    with ``meta`` and the per-frame ``regime``. Sizes are checked first against ``limits``
    (:class:`geocond_core.errors.Limits`; default: the limits in force): ``width * height`` and
    ``n_frames``, raising :class:`~geocond_core.errors.SizeLimitError`; the folder is checked
    (no symbolic link inside, writable) before anything is rendered. ``progress``: a tqdm bar on
    stderr (silent without a terminal). Returns the loaded :class:`SceneFolder`.
    """
    import sys

    from geocond_core.errors import SizeLimitError, limits as current_limits
    from geocond_core.data.scene_folder import SceneFolderWriter

    lim = limits or current_limits()
    if family not in FAMILIES:
        raise ValueError(f"family: unknown scene family {family!r}; expected one of {FAMILIES}")
    if trajectory not in TRAJECTORIES:
        raise ValueError(f"trajectory: unknown {trajectory!r}; expected one of {TRAJECTORIES}")
    if int(width) * int(height) > lim.max_image_pixels:
        raise SizeLimitError(f"--width x --height: {width}x{height} = {int(width) * int(height)} pixels is above the "
                             f"limit of {lim.max_image_pixels} (GEOCOND_MAX_IMAGE_PIXELS)")
    if int(n_frames) > lim.max_frames:
        raise SizeLimitError(f"--frames: {n_frames} is above the limit of {lim.max_frames} (GEOCOND_MAX_FRAMES)")
    writer = SceneFolderWriter(path, overwrite=overwrite)
    scene = make_scene(family, seed)
    traj = make_trajectory(scene, trajectory, n_frames, seed)
    T = np.asarray(traj.cam_from_world, np.float64)
    K = default_intrinsics(width, height, scene.hfov_deg)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=T.shape[0], desc="render", unit="frame", file=sys.stderr, disable=None)
    for i in range(T.shape[0]):
        noise = int(np.random.SeedSequence([int(seed), i]).generate_state(1)[0])
        f = render_frame(scene, K, T[i], width, height, noise_seed=noise)
        writer.add(f.image, K, T[i], f.depth)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    doc_meta = {"family": scene.family, "scene_seed": scene.seed, "width": int(width), "height": int(height),
                "trajectory": trajectory, "seed": int(seed), "n_frames": int(n_frames)}
    doc_meta.update(meta or {})
    doc_meta["regime"] = [str(r) for r in np.asarray(traj.regime)]
    return writer.close(meta=doc_meta)
