"""Per-building image crops: a north-up square around the footprint, resampled from the tiles.

The square is centred on the footprint's bounding box, its side the longer bbox side plus
``margin`` on each side, so the building keeps its aspect ratio in the image. A regular grid of
sample points is laid over it in the *buildings'* CRS and each point is reprojected into the CRS
of every tile that may hold it (pyproj), so tiles in another CRS, and crops that span several
tiles, come out seamless: each point takes its colour from whichever tile covers it. The tiles
come from any tile source (:class:`cityweaver.imagery.tiles.TileSource`): world-file, GeoTIFF
and mesh-code tiles, or an XYZ web-map folder in EPSG:3857. Sampling is
bilinear on a supersampled grid averaged down, so a large building seen through a 64-pixel crop
does not alias.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from cityweaver.imagery.tiles import TileSource

DEFAULT_SIZE = 64
DEFAULT_MARGIN = 0.1  # of the longer footprint side, on each side
MIN_COVERAGE = 0.5  # below this share of covered crop pixels the building has no image


@dataclass(frozen=True)
class CropWindow:
    """The square a crop covers, in the buildings' CRS: centre and side length."""

    cx: float
    cy: float
    side: float

    @classmethod
    def around(cls, bbox: tuple[float, float, float, float],
               margin: float = DEFAULT_MARGIN) -> CropWindow:
        xmin, ymin, xmax, ymax = bbox
        side = max(xmax - xmin, ymax - ymin, 1e-3) * (1 + 2 * margin)
        return cls((xmin + xmax) / 2, (ymin + ymax) / 2, side)

    def grid(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Sample points (n, n) at pixel centres; row 0 is the north edge."""
        t = (np.arange(n) + 0.5) / n - 0.5
        x = self.cx + t[None, :] * self.side
        y = self.cy - t[:, None] * self.side
        return np.broadcast_to(x, (n, n)).copy(), np.broadcast_to(y, (n, n)).copy()


def _bilinear(img: np.ndarray, col: np.ndarray, row: np.ndarray) -> np.ndarray:
    """Colours (k, 3) float at fractional pixel positions (clamped to the image)."""
    h, w = img.shape[:2]
    col = np.clip(col, 0, w - 1)
    row = np.clip(row, 0, h - 1)
    c0 = np.minimum(np.floor(col).astype(np.int64), w - 2 if w > 1 else 0)
    r0 = np.minimum(np.floor(row).astype(np.int64), h - 2 if h > 1 else 0)
    c1, r1 = np.minimum(c0 + 1, w - 1), np.minimum(r0 + 1, h - 1)
    fc, fr = (col - c0)[:, None], (row - r0)[:, None]
    top = img[r0, c0] * (1 - fc) + img[r0, c1] * fc
    bot = img[r1, c0] * (1 - fc) + img[r1, c1] * fc
    return top * (1 - fr) + bot * fr


def _supersampling(index: TileSource, window: CropWindow, size: int, src_crs: Any) -> int:
    """How many samples per crop pixel (1–4) so that samples are about one tile pixel apart."""
    step = window.side / size
    x = np.array([window.cx, window.cx + step, window.cx])
    y = np.array([window.cy, window.cy, window.cy + step])
    for tile, tx, ty in index.candidates(x, y, src_crs):
        col, row = tile.to_pixel(tx, ty)
        span = max(np.hypot(col[1] - col[0], row[1] - row[0]),
                   np.hypot(col[2] - col[0], row[2] - row[0]))
        return int(np.clip(np.ceil(span), 1, 4)) if np.isfinite(span) else 1
    return 1


def sample_points(index: TileSource, x: np.ndarray, y: np.ndarray, src_crs: Any = None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear colours (k, 3) float at the points (x, y) given in ``src_crs``, and which
    points (k,) bool some tile covered with data (the first tile that holds a point wins)."""
    xf, yf = np.asarray(x, dtype=np.float64).ravel(), np.asarray(y, dtype=np.float64).ravel()
    out = np.zeros((xf.size, 3))
    got = np.zeros(xf.size, dtype=bool)
    for tile, tx, ty in index.candidates(xf, yf, src_crs):
        col, row = tile.to_pixel(tx, ty)
        inside = (~got & np.isfinite(col) & np.isfinite(row) & (col >= -0.5)
                  & (col <= tile.width - 0.5) & (row >= -0.5) & (row <= tile.height - 0.5))
        if not inside.any():
            continue
        col = np.clip(col, 0, tile.width - 1)
        row = np.clip(row, 0, tile.height - 1)
        c0, r0 = int(np.floor(col[inside].min())), int(np.floor(row[inside].min()))
        c1 = min(int(np.floor(col[inside].max())) + 1, tile.width - 1)
        r1 = min(int(np.floor(row[inside].max())) + 1, tile.height - 1)
        rgb, mask, oc, orow = index.region(tile, c0, r0, c1, r1)
        lc, lr = col[inside] - oc, row[inside] - orow  # in the region's pixels
        if mask is not None:  # nearest pixel says whether there is data (alpha, nodata)
            ci = np.clip(np.rint(lc), 0, mask.shape[1] - 1).astype(np.int64)
            ri = np.clip(np.rint(lr), 0, mask.shape[0] - 1).astype(np.int64)
            keep = mask[ri, ci]
            inside[inside] = keep
            lc, lr = lc[keep], lr[keep]
            if not inside.any():
                continue
        out[inside] = _bilinear(rgb, lc, lr)
        got |= inside
    return out, got


def crop(index: TileSource, window: CropWindow, src_crs: Any = None,
         size: int = DEFAULT_SIZE) -> tuple[np.ndarray, float]:
    """The crop (size, size, 3) uint8 and the share of it that some tile covered."""
    k = _supersampling(index, window, size, src_crs)
    x, y = window.grid(size * k)
    out, got = sample_points(index, x, y, src_crs)
    coverage = float(got.mean())
    if 0 < coverage < 1:
        out[~got] = out[got].mean(axis=0)
    img = out.reshape(size, k, size, k, 3).mean(axis=(1, 3))
    return np.clip(np.rint(img), 0, 255).astype(np.uint8), coverage


def footprint_mask(footprint: Any, window: CropWindow, size: int = DEFAULT_SIZE) -> np.ndarray:
    """(size, size) bool: crop pixels whose centre lies in the footprint polygon."""
    import shapely

    x, y = window.grid(size)
    return shapely.contains_xy(footprint, x, y)


def building_crop(index: TileSource, footprint: Any, src_crs: Any = None,
                  size: int = DEFAULT_SIZE, margin: float = DEFAULT_MARGIN,
                  mask_outside: bool = False) -> tuple[np.ndarray, bool]:
    """The image crop of one building (shapely footprint in ``src_crs``) and whether it has one.

    Without enough tile coverage (``MIN_COVERAGE``) the crop is all zeros and the flag False:
    the model's "no image" input.
    """
    window = CropWindow.around(footprint.bounds, margin)
    img, coverage = crop(index, window, src_crs, size)
    if coverage < MIN_COVERAGE:
        return np.zeros((size, size, 3), np.uint8), False
    if mask_outside:
        img[~footprint_mask(footprint, window, size)] = 0
    return img, True


__all__ = [
    "DEFAULT_MARGIN",
    "DEFAULT_SIZE",
    "MIN_COVERAGE",
    "CropWindow",
    "building_crop",
    "crop",
    "footprint_mask",
    "sample_points",
]
