"""How a stand-in orthophoto looks: sun, colours, texture, clutter, shadows, camera faults.

A model trained on one fixed look (one sun, six flat colours) learns to read exactly that
shading and fails on photographs, so the look is a :class:`Style`, drawn from a family by
:func:`random_style`:

- ``default``: the one look render-ortho always had (the sun in the south-east at 45°, six
  palette colours, mild noise), so that old tiles stay reproducible;
- ``train``: the sun anywhere from east through south to west (azimuth 60-240°, 30-70° high),
  roof colours of tiles, slate and metal roofs, grass, soil and asphalt grounds, trees and cars,
  cast shadows, blur, noise, JPEG and a small misregistration of crops: what the roof model
  is trained on;
- ``unseen``: a sun from the north-west and low (azimuth 300°, 25°), colours and grounds never
  drawn in training, stronger blur and JPEG: what held-out measurements use to check that the
  model did not learn the training look.

Everything here works on images already rasterised (:mod:`cityweaver.imagery.render`): per
pixel, the winning triangle's unit normal, base colour and height.
"""

from __future__ import annotations

import io
import math
import zlib
from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageFilter

FAMILIES = ("default", "train", "unseen")

PALETTES = {  # roof colours (RGB 0-255) a building draws from
    "default": np.array([[150, 150, 150], [118, 118, 124], [86, 86, 92], [160, 92, 72],
                         [96, 106, 132], [176, 166, 146]], np.float32),
    "train": np.array([[70, 72, 78], [96, 98, 104], [128, 128, 132], [160, 160, 158],
                       [190, 188, 182], [120, 70, 56], [150, 90, 66], [88, 100, 128],
                       [70, 88, 110], [100, 120, 96], [172, 150, 120], [205, 205, 200],
                       [232, 230, 226], [186, 64, 52], [72, 112, 172], [214, 200, 176],
                       [60, 96, 150], [150, 46, 40]], np.float32),
    "unseen": np.array([[140, 96, 150], [60, 140, 140], [180, 170, 90], [110, 60, 90]],
                       np.float32),
}
GROUNDS = {
    "default": np.array([[100, 118, 86]], np.float32),
    "train": np.array([[96, 116, 80], [110, 124, 90], [124, 118, 100], [98, 98, 96],
                       [132, 128, 116], [84, 100, 70]], np.float32),
    "unseen": np.array([[176, 150, 128], [150, 140, 160]], np.float32),
}
TREE_RGB = np.array([62, 84, 52], np.float32)
SHADOW_REACH_M = 12.0  # cast shadows are traced this far (tall towers' are cut short)


@dataclass(frozen=True)
class Style:
    """Everything that decides how a rendered orthophoto looks."""

    family: str = "default"
    sun_azimuth: float = 135.0   # degrees from north, clockwise
    sun_elevation: float = 45.0  # degrees above the horizon
    ambient: float = 0.35
    shadows: float = 0.0         # darkening of cast shadows (0: none)
    texture: float = 0.0         # amplitude of tile rows along the fall line
    clutter: float = 0.0         # trees per 100 m² (cars: a third of that)
    noise: float = 5.0           # uniform pixel noise amplitude
    blur: float = 0.0            # Gaussian blur sigma, pixels
    jpeg: int = 0                # quality of a JPEG round trip (0: none)
    shift: float = 0.0           # misregistration of a crop, metres (sigma)

    def sun(self) -> np.ndarray:
        az, el = math.radians(self.sun_azimuth), math.radians(self.sun_elevation)
        return np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el),
                         math.sin(el)])


def random_style(rng: np.random.Generator, family: str = "train") -> Style:
    """A style drawn from a family (see the module docstring); ``default`` and ``unseen`` are
    one fixed style each."""
    if family == "default":
        return Style()
    if family == "unseen":
        return Style("unseen", 300.0, 25.0, 0.3, 0.5, 0.5, 0.5, 6.0, 1.2, 35, 0.3)
    if family != "train":
        raise ValueError(f"unknown style family {family!r} (choose {', '.join(FAMILIES)})")
    return Style("train", sun_azimuth=float(rng.uniform(60, 240)),
                 sun_elevation=float(rng.uniform(30, 70)), ambient=float(rng.uniform(0.25, 0.7)),
                 shadows=float(rng.uniform(0.0, 0.6)), texture=float(rng.uniform(0.0, 1.0)),
                 clutter=float(rng.uniform(0.0, 1.0)), noise=float(rng.uniform(2, 10)),
                 blur=float(rng.uniform(0, 1.2)), jpeg=int(rng.choice([0, 40, 60, 80, 95])),
                 shift=float(rng.uniform(0, 0.4)))


def building_colours(ids: list[str], family: str, seed: int) -> np.ndarray:
    """(n, 3) float64 base roof colour per building: a stable function of its id and the seed
    (a building split over two tiles gets one colour)."""
    out = np.zeros((len(ids), 3))
    pal = PALETTES[family]
    for k, bid in enumerate(ids):
        h = zlib.crc32(bid.encode("utf-8"))
        if family == "default":  # what render-ortho always drew
            out[k] = pal[h % len(pal)] * (0.92 + 0.16 * ((h >> 8) % 101) / 100)
            continue
        r = np.random.default_rng([seed, h])
        out[k] = np.clip(pal[r.integers(len(pal))] * r.uniform(0.85, 1.15)
                         + r.normal(0, 6, 3), 0, 255)
    return out


def light(normals: np.ndarray, style: Style) -> np.ndarray:
    """Lambert light (k,) of upward unit normals under the style's sun."""
    return np.asarray(style.ambient + (1 - style.ambient) * np.clip(normals @ style.sun(), 0, 1))


def ground(h: int, w: int, pixel_m: float, style: Style, rng: np.random.Generator
           ) -> np.ndarray:
    """(h, w, 3) float32 ground: a base colour with low-frequency variation."""
    choices = GROUNDS[style.family]
    base = choices[0] if len(choices) == 1 else choices[rng.integers(len(choices))]
    cell = 48 if style.family == "default" else max(2, int(round(12.0 / pixel_m)))
    coarse = rng.normal(0.0, 1.0, (h // cell + 2, w // cell + 2)).astype(np.float32)
    low = np.asarray(Image.fromarray(coarse, mode="F").resize((w, h), Image.Resampling.BILINEAR))
    amp = 7.0 if style.family == "default" else 12.0
    return np.asarray(base[None, None, :] + np.float32(amp) * low[:, :, None], dtype=np.float32)


def texture(normals: np.ndarray, x_m: np.ndarray, y_m: np.ndarray, owner: np.ndarray,
            style: Style) -> np.ndarray:
    """(k,) brightness factor of tile rows across the fall line (flat roofs: none)."""
    down = normals[:, :2]
    ln = np.linalg.norm(down, axis=1)
    down = down / np.where(ln > 1e-6, ln, 1)[:, None]
    s = x_m * down[:, 0] + y_m * down[:, 1]
    period = 0.35 + 0.25 * ((owner * 2654435761) % 100) / 100.0
    return np.asarray(1.0 + 0.06 * style.texture
                      * np.where(ln > 0.05, np.sin(2 * math.pi * s / period), 0.0))


def clutter(img: np.ndarray, roof: np.ndarray, pixel_m: float, style: Style,
            rng: np.random.Generator) -> None:
    """Trees (dark green discs, beside roofs) and cars (small boxes on the ground), in place;
    each drawn in its own small patch, so a 17-megapixel tile costs little."""
    h, w = roof.shape
    area = h * w * pixel_m * pixel_m
    for _ in range(int(rng.poisson(style.clutter * area / 100.0))):
        cx, cy, r = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(1.0, 3.5) / pixel_m
        _patch(img, roof, cx, cy, r, r, TREE_RGB * rng.uniform(0.8, 1.2), disc=True)
    for _ in range(int(rng.poisson(style.clutter * area / 300.0))):
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        lx, ly = (2.25, 0.9) if rng.random() < 0.5 else (0.9, 2.25)
        _patch(img, roof, cx, cy, lx / pixel_m, ly / pixel_m, rng.uniform(40, 230, 3))


def _patch(img: np.ndarray, roof: np.ndarray, cx: float, cy: float, rx: float, ry: float,
           colour: np.ndarray, disc: bool = False) -> None:
    h, w = roof.shape
    x0, x1 = max(0, int(cx - rx)), min(w, int(cx + rx) + 1)
    y0, y1 = max(0, int(cy - ry)), min(h, int(cy + ry) + 1)
    if x0 >= x1 or y0 >= y1:
        return
    yy, xx = np.mgrid[y0:y1, x0:x1] + 0.5
    shape = ((xx - cx) / rx) ** 2 + ((yy - cy) / ry) ** 2 < 1 if disc else \
        (np.abs(xx - cx) < rx) & (np.abs(yy - cy) < ry)
    shape &= ~roof[y0:y1, x0:x1]
    img[y0:y1, x0:x1][shape] = colour


def cast_shadows(height: np.ndarray, pixel_m: float, style: Style) -> np.ndarray:
    """(h, w) bool: pixels with something between them and the sun that rises above the ray.

    Stepping one pixel at a time towards the sun up to ``SHADOW_REACH_M``; image columns run
    east and rows south.
    """
    az = math.radians(style.sun_azimuth)
    dx, dy = math.sin(az), -math.cos(az)
    rise = math.tan(math.radians(style.sun_elevation)) * pixel_m
    h, w = height.shape
    shadow = np.zeros((h, w), dtype=bool)
    for k in range(1, int(SHADOW_REACH_M / pixel_m) + 1):
        ox, oy = int(round(k * dx)), int(round(k * dy))
        if abs(ox) >= w or abs(oy) >= h:
            break
        ys, yd = (slice(oy, h), slice(0, h - oy)) if oy >= 0 else (slice(0, h + oy), slice(-oy, h))
        xs, xd = (slice(ox, w), slice(0, w - ox)) if ox >= 0 else (slice(0, w + ox), slice(-ox, w))
        shadow[yd, xd] |= height[ys, xs] > height[yd, xd] + k * rise
    return shadow


def finish(img: np.ndarray, style: Style, rng: np.random.Generator) -> np.ndarray:
    """Noise, blur and a JPEG round trip: (h, w, 3) float → uint8."""
    if style.family == "default":  # render-ortho's old integer noise, bit for bit
        img = img + rng.integers(-5, 6, size=img.shape, dtype=np.int16)
        return np.clip(img, 0, 255).astype(np.uint8)
    out = np.clip(img + rng.uniform(-style.noise, style.noise, img.shape), 0, 255)
    out = out.astype(np.uint8)
    if style.blur > 0.05:
        out = np.asarray(Image.fromarray(out).filter(ImageFilter.GaussianBlur(style.blur)))
    if style.jpeg:
        buf = io.BytesIO()
        Image.fromarray(out).save(buf, format="JPEG", quality=int(style.jpeg))
        out = np.asarray(Image.open(io.BytesIO(buf.getvalue())).convert("RGB"))
    return out


__all__ = ["FAMILIES", "Style", "building_colours", "cast_shadows", "clutter", "finish",
           "ground", "light", "random_style", "texture"]
