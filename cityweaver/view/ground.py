"""The ortho image under the buildings: one north-up square crop of the tiles, as a JPEG.

The crop is made by the same code as the generator's per-building crops
(:func:`cityweaver.imagery.crop.crop`), so tiles in another CRS, or a scene spanning several
tiles, are reprojected and stitched the same way; the page lays it on a plane at ground level.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cityweaver import log
from cityweaver.imagery.crop import CropWindow, crop
from cityweaver.imagery.sources import open_tiles
from cityweaver.imagery.tiles import parse_crs

MAX_PIXELS = 2048  # side of the ground image; WebGL guarantees 4096, phones 2048+
TARGET_GSD = 0.25  # m per pixel wanted where the scene is small enough
MARGIN = 0.05      # of the scene's longer side, on each side
JPEG_QUALITY = 85


@dataclass(frozen=True)
class GroundImage:
    """A JPEG and the square it covers in the buildings' CRS."""

    jpeg: bytes
    window: CropWindow
    coverage: float


def ground_image(tiles: str | Path, bbox: tuple[float, float, float, float],
                 epsg: int | None) -> GroundImage | None:
    """The tiles' crop of the scene's bbox (xmin, ymin, xmax, ymax); None, with a warning,
    where no tile covers any of it."""
    from PIL import Image

    index = open_tiles(Path(tiles))  # any tile folder --images takes, XYZ included
    window = CropWindow.around(bbox, MARGIN)
    size = int(min(MAX_PIXELS, max(64, math.ceil(window.side / TARGET_GSD))))
    pixels, coverage = crop(index, window, parse_crs(epsg), size)
    if coverage <= 0:
        log.warn(f"no image tile in {tiles} covers the buildings: no ground image")
        return None
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(pixels)).save(buf, "JPEG", quality=JPEG_QUALITY)
    return GroundImage(buf.getvalue(), window, coverage)


__all__ = ["GroundImage", "ground_image"]
