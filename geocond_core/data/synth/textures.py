"""Procedural textures for the synthetic renderer, and their mip-mapped atlas.

A texture is an ``(h, w, 3)`` float32 RGB image in [0, 1] whose sides are powers of two, so it
tiles (its noise is periodic by construction: FFT-filtered white noise) and halves cleanly into
mip levels. Feature detectors need edges and corners, not only smooth noise, so every style
composes multi-scale noise with printed content drawn by OpenCV: filled and outlined shapes,
stripe and checker patches, strokes and letters. Printed content is kept off the tile border,
so tiles repeat without seams.

Sampling (:meth:`TextureAtlas.sample`) is trilinear mip mapping (Williams, "Pyramidal
parametrics", SIGGRAPH 1983): bilinear taps on the two mip levels around the pixel footprint.
Everything is deterministic for a given ``numpy.random.Generator`` state.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

#: Texture styles understood by :func:`make_texture`.
STYLES: tuple[str, ...] = (
    "wall", "floor", "ceiling", "furniture", "wood", "label", "table", "facade", "ground",
    "sidewalk", "stone",
)

_FONTS = (
    cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_COMPLEX,
    cv2.FONT_HERSHEY_TRIPLEX, cv2.FONT_HERSHEY_PLAIN,
)
_GLYPHS = np.array(list("ABCDEFGHKLMNPRSTUVWXYZ0123456789#&%@"))


def texture_side(extent_m: float, density: float, *, lo: int = 32, hi: int = 1024) -> int:
    """Power-of-two texel count covering ``extent_m`` metres at ``density`` texels/m,
    clipped to [lo, hi]."""
    n = max(float(extent_m) * float(density), 1.0)
    return int(min(hi, max(lo, 2 ** int(np.ceil(np.log2(n))))))


def fft_noise(rng: np.random.Generator, h: int, w: int, beta: float = 1.6,
              lo_cut: float = 1.0, hi_cut: float | None = None) -> np.ndarray:
    """Periodic multi-scale noise ``(h, w)`` float32, zero mean, unit std.

    White noise filtered by the power law ``|f|^-beta`` between ``lo_cut`` and ``hi_cut``
    cycles per tile (``hi_cut`` defaults to Nyquist); periodic because it lives on the DFT grid.
    """
    white = rng.standard_normal((h, w), dtype=np.float32)
    fy = np.fft.fftfreq(h)[:, None] * h
    fx = np.fft.rfftfreq(w)[None, :] * w
    f = np.sqrt(fx * fx + fy * fy)
    amp = np.where(f >= lo_cut, np.maximum(f, 1e-9) ** -beta, 0.0).astype(np.float32)
    if hi_cut is not None:
        amp = np.where(f <= hi_cut, amp, 0.0)
    out = np.fft.irfft2(np.fft.rfft2(white) * amp, s=(h, w))
    out -= out.mean()
    return (out / max(out.std(), 1e-12)).astype(np.float32)


def _palette(rng: np.random.Generator, n: int, sat: tuple[float, float] = (0.2, 0.9),
             val: tuple[float, float] = (0.15, 0.95)) -> np.ndarray:
    """``n`` random RGB colours (n, 3) float64 in [0, 255] from HSV ranges."""
    hsv = np.stack([rng.uniform(0, 180, n), rng.uniform(*sat, n) * 255,
                    rng.uniform(*val, n) * 255], -1)
    rgb = cv2.cvtColor(hsv.astype(np.uint8)[None], cv2.COLOR_HSV2RGB)[0]
    return rgb.astype(np.float64)


def _colour(rng: np.random.Generator, sat: tuple[float, float] = (0.2, 0.9),
            val: tuple[float, float] = (0.15, 0.95)) -> np.ndarray:
    """A random RGB colour (3,) in [0, 255] from HSV ranges."""
    return _palette(rng, 1, sat, val)[0]


def _tup(c: np.ndarray) -> tuple[int, int, int]:
    return int(c[0]), int(c[1]), int(c[2])


def _pattern_patch(rng: np.random.Generator, s: int, kind: str) -> np.ndarray:
    """An ``(s, s)`` bool pattern: rotated stripes, a checker board or concentric rings."""
    yy, xx = np.mgrid[0:s, 0:s].astype(np.float32) - (s - 1) / 2.0
    ang = rng.uniform(0, np.pi)
    period = rng.uniform(4.0, max(5.0, s / 3.0))
    if kind == "stripes":
        return (np.mod(xx * np.cos(ang) + yy * np.sin(ang), period) < period / 2)
    if kind == "checker":
        a = xx * np.cos(ang) + yy * np.sin(ang)
        b = -xx * np.sin(ang) + yy * np.cos(ang)
        return (np.floor(a / period) + np.floor(b / period)) % 2 == 0
    return np.mod(np.hypot(xx, yy), period) < period / 2  # rings


def draw_print(canvas: np.ndarray, rng: np.random.Generator, n: int, size: tuple[int, int],
               *, margin: int | None = None, text: bool = True, patches: bool = True) -> None:
    """Draw ``n`` random printed items onto a uint8 RGB canvas in place.

    Items: filled / outlined circles, rotated rectangles, triangles and polygons, thick
    strokes, letters (Hershey fonts) and stripe / checker / ring patches; sizes in texels in
    ``size``. Items stay ``margin`` texels off the border (default: the largest size).
    """
    h, w = canvas.shape[:2]
    smin, smax = min(size[0], 48), min(size[1], 48)
    m = smax if margin is None else margin
    if h <= 2 * m + 2 or w <= 2 * m + 2:
        m = max(1, min(h, w) // 4)
        smax = min(smax, m)
        smin = min(smin, smax)
    kinds = ["circle", "rect", "poly", "stroke", "ring"]
    if text:
        kinds += ["text", "text"]
    if patches:
        kinds += ["patch"]
    pal = [_tup(c) for c in _palette(rng, 2 * n)]
    for i in range(n):
        kind = kinds[int(rng.integers(len(kinds)))]
        cx = int(rng.integers(m, w - m))
        cy = int(rng.integers(m, h - m))
        r = int(rng.integers(max(1, smin), max(2, smax) + 1))
        col = pal[2 * i]
        filled = rng.random() < 0.65
        th = -1 if filled else int(rng.integers(1, max(2, r // 4) + 1))
        if kind == "circle":
            cv2.circle(canvas, (cx, cy), r, col, th, cv2.LINE_AA)
        elif kind == "ring":
            cv2.circle(canvas, (cx, cy), r, col, max(1, r // 3), cv2.LINE_AA)
            cv2.circle(canvas, (cx, cy), max(1, r // 3), pal[2 * i + 1], -1, cv2.LINE_AA)
        elif kind == "rect":
            box = cv2.boxPoints(((cx, cy), (r * rng.uniform(0.6, 2.0), r * rng.uniform(0.6, 2.0)),
                                 rng.uniform(0, 90)))
            pts = np.round(box).astype(np.int32)
            if filled:
                cv2.fillPoly(canvas, [pts], col, cv2.LINE_AA)
            else:
                cv2.polylines(canvas, [pts], True, col, th, cv2.LINE_AA)
        elif kind == "poly":
            k = int(rng.integers(3, 7))
            ang = np.sort(rng.uniform(0, 2 * np.pi, k))
            rad = r * rng.uniform(0.5, 1.0, k)
            pts = np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], 1).astype(np.int32)
            if filled:
                cv2.fillPoly(canvas, [pts], col, cv2.LINE_AA)
            else:
                cv2.polylines(canvas, [pts], True, col, th, cv2.LINE_AA)
        elif kind == "stroke":
            k = int(rng.integers(2, 5))
            pts = np.stack([cx + np.cumsum(rng.uniform(-r, r, k)),
                            cy + np.cumsum(rng.uniform(-r, r, k))], 1)
            pts = np.clip(pts, [m, m], [w - m, h - m]).astype(np.int32)
            cv2.polylines(canvas, [pts], False, col, int(rng.integers(1, max(2, r // 3) + 1)),
                          cv2.LINE_AA)
        elif kind == "text":
            font = _FONTS[int(rng.integers(len(_FONTS)))]
            s = "".join(rng.choice(_GLYPHS, int(rng.integers(1, 5))))
            scale = max(r / 14.0, 0.35)
            thick = max(1, int(round(scale * rng.uniform(1.0, 2.5))))
            (tw, tht), _ = cv2.getTextSize(s, font, scale, thick)
            x0 = int(np.clip(cx - tw // 2, 1, max(1, w - tw - 1)))
            y0 = int(np.clip(cy + tht // 2, tht + 1, h - 2))
            cv2.putText(canvas, s, (x0, y0), font, scale, col, thick, cv2.LINE_AA)
        else:  # patch
            s = 2 * r
            x0, y0 = cx - r, cy - r
            if x0 < 0 or y0 < 0 or x0 + s > w or y0 + s > h:
                continue
            mask = _pattern_patch(rng, s, ("stripes", "checker", "rings")[int(rng.integers(3))])
            c2 = pal[2 * i + 1]
            sub = canvas[y0:y0 + s, x0:x0 + s]
            sub[mask] = col
            sub[~mask] = c2


def _base(rng: np.random.Generator, h: int, w: int, colour: np.ndarray, amp: float,
          beta: float = 1.5) -> np.ndarray:
    """Colour modulated by multi-scale periodic noise, float64 [0, 255] ``(h, w, 3)``."""
    lum = fft_noise(rng, h, w, beta=beta)
    tint = fft_noise(rng, h, w, beta=2.2)
    img = colour.astype(np.float32)[None, None, :] * (1.0 + np.float32(amp) * lum[..., None])
    img += tint[..., None] * np.array([12.0, -6.0, -6.0], np.float32)
    return img


def _finish(rng: np.random.Generator, canvas: np.ndarray, grain: float = 0.06) -> np.ndarray:
    """Fine multiplicative grain over everything (printed items included), to float32 [0, 1]."""
    h, w = canvas.shape[:2]
    g = fft_noise(rng, h, w, beta=0.8, lo_cut=h / 8.0)
    img = canvas.astype(np.float32) * (1.0 + grain * g[..., None])
    return np.clip(img / 255.0, 0.0, 1.0).astype(np.float32)


def _count(h: int, w: int, per: float) -> int:
    return max(3, int(h * w / per))


def make_texture(rng: np.random.Generator, h: int, w: int, style: str) -> np.ndarray:
    """A procedural texture ``(h, w, 3)`` float32 in [0, 1]; ``h``, ``w`` powers of two.

    ``style`` (one of :data:`STYLES`) sets the statistics: ``wall`` (plaster + posters and
    prints), ``floor`` (planks or tiles + rugs and marks), ``ceiling`` (panel grid + fixtures),
    ``furniture`` / ``wood`` / ``label`` / ``table`` (objects; calmer for tables),
    ``facade`` (brick or render with a window grid and signs), ``ground`` (asphalt with lane
    markings, patches, cracks), ``sidewalk`` (paving slabs), ``stone`` (monuments).
    """
    if style not in STYLES:
        raise ValueError(f"style: unknown texture style {style!r}; expected one of {STYLES}")
    for name, v in (("h", h), ("w", w)):
        if v < 8 or v & (v - 1):
            raise ValueError(f"{name}: texture side must be a power of two >= 8, got {v}")
    c0 = _colour(rng, sat=(0.05, 0.6), val=(0.35, 0.85))
    if style == "wall":
        img = _base(rng, h, w, c0, 0.18)
        canvas = np.clip(img, 0, 255).astype(np.uint8)
        # posters: framed rectangles full of print
        for _ in range(max(1, int(h * w / 60000))):
            ph = int(rng.integers(h // 8, max(h // 8 + 1, h // 3)))
            pw = int(rng.integers(w // 10, max(w // 10 + 1, w // 4)))
            y0 = int(rng.integers(4, max(5, h - ph - 4)))
            x0 = int(rng.integers(4, max(5, w - pw - 4)))
            sub = np.ascontiguousarray(canvas[y0:y0 + ph, x0:x0 + pw])
            sub[:] = np.clip(_colour(rng, val=(0.5, 1.0)), 0, 255).astype(np.uint8)
            draw_print(sub, rng, _count(ph, pw, 250), (3, max(4, min(ph, pw) // 5)), margin=3)
            canvas[y0:y0 + ph, x0:x0 + pw] = sub
            cv2.rectangle(canvas, (x0, y0), (x0 + pw - 1, y0 + ph - 1), _tup(_colour(rng)), 3)
        draw_print(canvas, rng, _count(h, w, 500), (3, 22))
    elif style == "floor":
        img = _base(rng, h, w, c0, 0.15)
        if rng.random() < 0.5:  # planks, period divides the tile
            n = int(2 ** rng.integers(3, 6))
            pw = h // n
            for i in range(n):
                img[i * pw:(i + 1) * pw] *= rng.uniform(0.8, 1.2)
            canvas = np.clip(img, 0, 255).astype(np.uint8)
            for i in range(n):
                cv2.line(canvas, (0, i * pw), (w, i * pw), (30, 25, 20), 2)
                for x in rng.integers(0, w, int(rng.integers(1, 4))):
                    cv2.line(canvas, (int(x), i * pw), (int(x), (i + 1) * pw), (40, 30, 25), 2)
        else:  # tiles
            n = int(2 ** rng.integers(2, 5))
            step = max(4, w // n)
            c1 = _colour(rng, sat=(0, 0.5))
            yy, xx = np.mgrid[0:h, 0:w]
            chk = ((yy // step + xx // step) % 2 == 0)[..., None]
            img = np.where(chk, img, img * (c1 / np.maximum(c0, 1.0))[None, None, :])
            canvas = np.clip(img, 0, 255).astype(np.uint8)
            for k in range(0, max(h, w), step):
                cv2.line(canvas, (k, 0), (k, h), (50, 50, 50), 1)
                cv2.line(canvas, (0, k), (w, k), (50, 50, 50), 1)
        draw_print(canvas, rng, _count(h, w, 900), (3, 18), text=False)
    elif style == "ceiling":
        img = _base(rng, h, w, np.full(3, rng.uniform(170, 230)), 0.08)
        canvas = np.clip(img, 0, 255).astype(np.uint8)
        step = max(8, w // int(2 ** rng.integers(2, 4)))
        for k in range(0, max(h, w), step):
            cv2.line(canvas, (k, 0), (k, h), (90, 90, 95), 2)
            cv2.line(canvas, (0, k), (w, k), (90, 90, 95), 2)
        draw_print(canvas, rng, _count(h, w, 1500), (3, 12), text=False)
    elif style == "facade":
        brick = rng.random() < 0.5
        img = _base(rng, h, w, c0, 0.12 if brick else 0.2)
        canvas = np.clip(img, 0, 255).astype(np.uint8)
        if brick:
            bh = int(2 ** rng.integers(2, 4))
            bw = 2 * bh + bh // 2
            mortar = _tup(np.clip(c0 * 0.55, 0, 255))
            for i, y in enumerate(range(0, h, bh)):
                cv2.line(canvas, (0, y), (w, y), mortar, 1)
                off = (bw // 2) * (i % 2)
                for x in range(off, w, bw):
                    cv2.line(canvas, (x, y), (x, y + bh), mortar, 1)
        # window grid (rows of floors), kept off the border
        nf = max(2, h // 64)
        fh = (h - 8) // nf
        nw = max(2, w // 48)
        ww = (w - 8) // nw
        glass = _colour(rng, sat=(0.1, 0.5), val=(0.1, 0.4))
        frame = _tup(_colour(rng, val=(0.6, 1.0)))
        for i in range(nf):
            for j in range(nw):
                if rng.random() < 0.12:
                    continue
                x0 = 4 + j * ww + ww // 5
                y0 = 4 + i * fh + fh // 5
                x1 = 4 + (j + 1) * ww - ww // 5
                y1 = 4 + (i + 1) * fh - fh // 4
                g = np.clip(glass * rng.uniform(0.6, 1.6), 0, 255)
                cv2.rectangle(canvas, (x0, y0), (x1, y1), _tup(g), -1)
                cv2.rectangle(canvas, (x0, y0), (x1, y1), frame, 2)
                if rng.random() < 0.6:
                    cv2.line(canvas, ((x0 + x1) // 2, y0), ((x0 + x1) // 2, y1), frame, 1)
                if rng.random() < 0.3:  # something behind the glass
                    draw_print(canvas[y0 + 2:y1 - 1, x0 + 2:x1 - 1], rng, 2, (2, 6),
                               margin=2, text=False)
        draw_print(canvas, rng, _count(h, w, 2500), (3, 14))  # signs, graffiti
    elif style == "ground":
        img = _base(rng, h, w, np.full(3, rng.uniform(85, 135)), 0.25, beta=1.1)
        canvas = np.clip(img, 0, 255).astype(np.uint8)
        for _ in range(_count(h, w, 1200)):  # patches and manholes
            cx, cy = int(rng.integers(8, w - 8)), int(rng.integers(8, h - 8))
            r = int(rng.integers(3, 14))
            v = int(rng.uniform(30, 200))
            if rng.random() < 0.5:
                cv2.circle(canvas, (cx, cy), r, (v, v, v), -1, cv2.LINE_AA)
                cv2.circle(canvas, (cx, cy), r, (v // 2,) * 3, 1, cv2.LINE_AA)
            else:
                cv2.rectangle(canvas, (cx - r, cy - r // 2), (cx + r, cy + r // 2), (v, v, v), -1)
        for _ in range(_count(h, w, 1500)):  # cracks
            k = int(rng.integers(3, 7))
            pts = np.stack([rng.integers(8, w - 8) + np.cumsum(rng.uniform(-8, 8, k)),
                            rng.integers(8, h - 8) + np.cumsum(rng.uniform(-8, 8, k))], 1)
            cv2.polylines(canvas, [pts.astype(np.int32)], False, (25, 25, 25), 1, cv2.LINE_AA)
        # dashed lane marking along u (the street axis), period divides the tile
        y = h // 2
        dash = max(4, w // 16)
        for x in range(0, w, 2 * dash):
            cv2.rectangle(canvas, (x, y - 2), (x + dash, y + 2), (225, 225, 215), -1)
        draw_print(canvas, rng, _count(h, w, 2500), (3, 12), text=True, patches=False)
    elif style == "sidewalk":
        img = _base(rng, h, w, c0 * 0.5 + 80, 0.12)
        canvas = np.clip(img, 0, 255).astype(np.uint8)
        step = max(8, int(2 ** rng.integers(3, 6)))
        for k in range(0, max(h, w), step):
            cv2.line(canvas, (k, 0), (k, h), (60, 60, 60), 1)
            cv2.line(canvas, (0, k), (w, k), (60, 60, 60), 1)
        draw_print(canvas, rng, _count(h, w, 1500), (2, 10), text=False)
    elif style == "stone":
        img = _base(rng, h, w, np.full(3, rng.uniform(110, 190)), 0.3, beta=1.2)
        canvas = np.clip(img, 0, 255).astype(np.uint8)
        draw_print(canvas, rng, _count(h, w, 400), (2, 12))
    else:  # furniture, wood, label, table
        amp = 0.15 if style in ("furniture", "label") else 0.25
        img = _base(rng, h, w, c0, amp)
        if style in ("wood", "table"):  # grain: stretched noise along u
            grain = fft_noise(rng, h, w, beta=1.0, lo_cut=2.0)
            grain = 0.5 * (grain + np.roll(grain, 1, 1) + np.roll(grain, 2, 1))
            img *= (1.0 + 0.1 * grain[..., None])
        canvas = np.clip(img, 0, 255).astype(np.uint8)
        per = {"label": 150, "table": 1200}.get(style, 350)
        draw_print(canvas, rng, _count(h, w, per), (2, max(3, min(40, min(h, w) // 6))),
                   text=style != "table")
    return _finish(rng, canvas)


def make_detail_texture(rng: np.random.Generator, side: int = 256) -> np.ndarray:
    """A grey, periodic high-frequency detail texture ``(side, side, 3)`` float32, mean 0.5.

    Sampled at a multiple of a surface's texel density and applied multiplicatively
    (detail mapping), it keeps magnified close-ups textured; being zero-mean around 0.5, its
    coarse mip levels are flat, so it fades out by itself where the surface is minified.
    """
    if side < 8 or side & (side - 1):
        raise ValueError(f"side: must be a power of two >= 8, got {side}")
    g = 0.5 + 0.12 * fft_noise(rng, side, side, beta=0.9, lo_cut=side / 16.0)
    canvas = np.clip(g * 255.0, 0, 255).astype(np.uint8)
    canvas = np.repeat(canvas[..., None], 3, axis=2)
    m = 8
    for _ in range(side * side // 90):
        cx, cy = int(rng.integers(m, side - m)), int(rng.integers(m, side - m))
        v = int(rng.choice([rng.integers(20, 90), rng.integers(170, 240)]))
        k = rng.random()
        if k < 0.4:
            cv2.circle(canvas, (cx, cy), int(rng.integers(1, 4)), (v, v, v), -1, cv2.LINE_AA)
        elif k < 0.7:
            a = int(rng.integers(1, 5))
            cv2.rectangle(canvas, (cx - a, cy - a), (cx + a, cy + int(rng.integers(0, 5))),
                          (v, v, v), -1)
        elif k < 0.85:
            cv2.line(canvas, (cx, cy), (cx + int(rng.integers(-6, 7)),
                                        cy + int(rng.integers(-6, 7))), (v, v, v), 1,
                     cv2.LINE_AA)
        else:
            cv2.putText(canvas, str(_GLYPHS[int(rng.integers(len(_GLYPHS)))]), (cx - 3, cy + 3),
                        cv2.FONT_HERSHEY_PLAIN, 0.6, (v, v, v), 1, cv2.LINE_AA)
    img = canvas.astype(np.float32) / 255.0
    return np.clip(img - img.mean() + 0.5, 0.0, 1.0).astype(np.float32)


def mip_levels(tex: np.ndarray, min_side: int = 4) -> list[np.ndarray]:
    """Mip pyramid of a power-of-two texture by 2x2 box averaging (periodic-safe)."""
    levels = [np.ascontiguousarray(tex, np.float32)]
    while min(levels[-1].shape[:2]) >= 2 * min_side:
        t = levels[-1]
        t = 0.25 * (t[0::2, 0::2] + t[1::2, 0::2] + t[0::2, 1::2] + t[1::2, 1::2])
        levels.append(t.astype(np.float32))
    return levels


@dataclass(frozen=True, eq=False)
class TextureAtlas:
    """All mip levels of all textures of a scene, flattened into one texel array.

    ``texels`` (P, 4) uint8 RGBA (grey levels 0-255, alpha unused; 4 bytes per texel so a
    bilinear tap is one 32-bit gather); ``offset``, ``width``, ``height`` (T, L) int32 per
    texture and level (textures with fewer levels repeat their coarsest one). Texture
    coordinates are in texels of level 0; tiles repeat (wrap addressing).
    """

    texels: np.ndarray
    offset: np.ndarray
    width: np.ndarray
    height: np.ndarray

    @property
    def n_textures(self) -> int:
        return int(self.offset.shape[0])

    @property
    def n_levels(self) -> int:
        return int(self.offset.shape[1])

    @staticmethod
    def build(textures: list[np.ndarray]) -> "TextureAtlas":
        """Atlas from a list of ``(h, w, 3)`` power-of-two textures in [0, 1]."""
        if not textures:
            raise ValueError("textures: need at least one texture")
        pyr = [mip_levels(t) for t in textures]
        nl = max(len(p) for p in pyr)
        off = np.zeros((len(pyr), nl), np.int64)
        wid = np.zeros((len(pyr), nl), np.int64)
        hei = np.zeros((len(pyr), nl), np.int64)
        chunks, pos = [], 0
        for i, p in enumerate(pyr):
            for lvl in range(nl):
                t = p[min(lvl, len(p) - 1)]
                if lvl < len(p):
                    chunks.append(t.reshape(-1, 3))
                    off[i, lvl] = pos
                    pos += t.shape[0] * t.shape[1]
                else:
                    off[i, lvl] = off[i, len(p) - 1]
                hei[i, lvl], wid[i, lvl] = t.shape[:2]
        if pos >= 2 ** 31:
            raise ValueError("textures: more than 2^31 texels in one atlas")
        rgb = np.clip(np.rint(np.concatenate(chunks, 0) * 255.0), 0, 255).astype(np.uint8)
        texels = np.full((pos, 4), 255, np.uint8)
        texels[:, :3] = rgb
        return TextureAtlas(texels, off.astype(np.int32), wid.astype(np.int32),
                            hei.astype(np.int32))

    def _bilinear(self, tex: np.ndarray, s: np.ndarray, t: np.ndarray,
                  lvl: np.ndarray) -> np.ndarray:
        key = tex * np.int32(self.n_levels) + lvl
        w = self.width.reshape(-1)[key]
        h = self.height.reshape(-1)[key]
        o = self.offset.reshape(-1)[key]
        scale = np.ldexp(np.float32(1.0), -lvl)
        x = s * scale - np.float32(0.5)
        y = t * scale - np.float32(0.5)
        x0 = np.floor(x)
        y0 = np.floor(y)
        fx = (x - x0)[:, None]
        fy = (y - y0)[:, None]
        mw = w - 1  # sides are powers of two: wrap with a mask (also for negatives)
        mh = h - 1
        xi = x0.astype(np.int32) & mw
        yi = y0.astype(np.int32) & mh
        xj = (xi + 1) & mw
        r0 = o + yi * w
        r1 = o + ((yi + 1) & mh) * w
        tx = self.texels.view(np.uint32).reshape(-1)

        def tap(idx: np.ndarray) -> np.ndarray:
            return tx.take(idx).view(np.uint8).reshape(-1, 4)

        top = tap(r0 + xi) * (1 - fx) + tap(r0 + xj) * fx
        bot = tap(r1 + xi) * (1 - fx) + tap(r1 + xj) * fx
        return top * (1 - fy) + bot * fy  # (N, 4) float32, grey levels

    def sample(self, tex: np.ndarray, s: np.ndarray, t: np.ndarray,
               lod: np.ndarray) -> np.ndarray:
        """Trilinear samples ``(N, 3)`` float32 in [0, 1].

        ``tex`` (N,) int texture ids; ``s``, ``t`` (N,) float32 texel coordinates of level 0
        (column, row; texel centres at +0.5); ``lod`` (N,) float mip level (log2 of texels
        per pixel footprint), clipped to the pyramid.
        """
        tex = np.asarray(tex).astype(np.int32, copy=False)
        s = np.asarray(s, np.float32)
        t = np.asarray(t, np.float32)
        lod = np.clip(np.asarray(lod, np.float32), 0.0, self.n_levels - 1)
        l0 = np.minimum(np.floor(lod).astype(np.int32), self.n_levels - 1)
        l1 = np.minimum(l0 + 1, self.n_levels - 1)
        f = (lod - l0)[:, None]
        a = self._bilinear(tex, s, t, l0)
        b = self._bilinear(tex, s, t, l1)
        return ((a * (1 - f) + b * f) * np.float32(1.0 / 255.0))[:, :3]
