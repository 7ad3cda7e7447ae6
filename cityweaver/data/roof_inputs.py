"""What the roof model sees of a building, and what it is taught: one definition for both the
dataset and generation, so that a building is encoded the same way in training and use.

Per building, on its crop window (a north-up square around the footprint,
:class:`~cityweaver.imagery.crop.CropWindow`), ``size`` × ``size`` pixels:

- channels: RGB of the aerial crop (zeros without one), the footprint mask, and the signed
  distance to the outline (inside positive) as a share of the window's side;
- scalars (:data:`cityweaver.model.roofnet.SCALARS` order): log height, log window side, log
  footprint area, storeys (/5, or 0 with a "missing" flag), whether the data lie in Japan (the
  JGD2011 frames, where PLATEAU's measuredHeight means something else than NRW's), whether the
  height is a measuredHeight attribute, whether there is an image, and the LoD1 solid's top
  over the height (0 with a "missing" flag): PLATEAU's LoD1 top tracks the roof's mean height
  (correlation 0.95 on Matsumoto) where its measuredHeight tracks the ridge;
- the target: the roof's height above the ground over the input height, per pixel (NaN where
  the ground truth has no roof).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import shapely
from shapely.geometry import Polygon

from cityweaver.imagery.crop import CropWindow

SIZE = 32
MARGIN = 0.1
IMAGE_MEAN, IMAGE_STD = 0.45, 0.25
JAPAN_EPSG = frozenset({*range(6669, 6688), *range(10162, 10175), 6697, 6668})


@dataclass(frozen=True)
class RoofInput:
    """One building as the model takes it (arrays ready to stack into a batch)."""

    window: CropWindow
    mask: np.ndarray      # (S, S) bool
    distance: np.ndarray  # (S, S) float32
    scalars: np.ndarray   # (8,) float32

    def grid(self) -> np.ndarray:
        """(S, S, 2) xy of the pixel centres."""
        x, y = self.window.grid(self.mask.shape[0])
        return np.stack([x, y], axis=-1)


def window_of(footprint: Polygon, margin: float = MARGIN) -> CropWindow:
    return CropWindow.around(footprint.bounds, margin)


def storeys_of(attributes: dict[str, Any]) -> float | None:
    st = attributes.get("storeysAboveGround")
    if not isinstance(st, int | float | str) or isinstance(st, bool):
        return None
    try:
        value = float(st)
    except ValueError:
        return None
    return value if math.isfinite(value) and 0 < value < 200 else None


def roof_input(footprint: Polygon, height: float, attributes: dict[str, Any],
               epsg: int | None, height_source: str, has_image: bool,
               window: CropWindow | None = None, size: int = SIZE,
               lod1_height: float | None = None) -> RoofInput:
    """The footprint channels and scalars of one building."""
    win = window or window_of(footprint)
    x, y = win.grid(size)
    mask = shapely.contains_xy(footprint, x, y)
    d = shapely.distance(footprint.boundary, shapely.points(x.ravel(), y.ravel()))
    sd = np.where(mask, d.reshape(size, size), -d.reshape(size, size)) / win.side
    st = storeys_of(attributes)
    scalars = np.array([math.log(height / 10.0), math.log(win.side / 20.0),
                        math.log(max(footprint.area, 1.0) / 100.0),
                        st / 5.0 if st is not None else 0.0, 0.0 if st is not None else 1.0,
                        1.0 if epsg in JAPAN_EPSG else 0.0,
                        1.0 if height_source == "measuredHeight" else 0.0,
                        1.0 if has_image else 0.0,
                        lod1_height / height - 1.0 if lod1_height else 0.0,
                        0.0 if lod1_height else 1.0], dtype=np.float32)
    return RoofInput(win, mask, np.clip(sd, -0.5, 0.5).astype(np.float32), scalars)


def channels(image: np.ndarray | None, inp: RoofInput) -> np.ndarray:
    """(5, S, S) float32: normalised RGB (zeros without an image), mask, 2 × distance."""
    s = inp.mask.shape[0]
    rgb = (np.zeros((s, s, 3), np.float32) if image is None
           else (image.astype(np.float32) / 255.0 - IMAGE_MEAN) / IMAGE_STD)
    return np.concatenate([rgb.transpose(2, 0, 1), inp.mask[None].astype(np.float32),
                           2.0 * inp.distance[None]], axis=0)


__all__ = ["MARGIN", "SIZE", "RoofInput", "channels", "roof_input", "window_of"]
