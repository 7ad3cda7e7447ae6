"""A building's stand-in crop rendered directly from the scene around it, in any style.

Rendering whole tiles for every style a dataset wants would cost minutes per km²; a crop of
a few thousand pixels costs milliseconds. The crop is rendered by the tile renderer itself
(:func:`cityweaver.imagery.render.render_tile`, neighbours included) on the building's crop
window, supersampled and averaged down as :func:`cityweaver.imagery.crop.crop` does, so it is
what a crop cut from a tile of the same style would be.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cityweaver.imagery.crop import CropWindow
from cityweaver.imagery.render import Scene, TileGrid, TileTriangles, render_tile
from cityweaver.imagery.style import Style, building_colours

SUPERSAMPLE = 2


@dataclass
class SceneIndex:
    """A scene's triangles with their bounding boxes, for cutting windows out of it."""

    tris: np.ndarray
    normals: np.ndarray
    owner: np.ndarray
    ids: list[str]
    lo: np.ndarray  # (k, 2) bbox corners
    hi: np.ndarray

    @classmethod
    def of(cls, scene: Scene) -> SceneIndex:
        tris, normals, owner = scene.arrays()
        xy = tris[..., :2]
        return cls(tris, normals, owner, list(scene.ids), xy.min(axis=1), xy.max(axis=1))


def render_window(index: SceneIndex, window: CropWindow, size: int, style: Style,
                  seed: int, name: str) -> np.ndarray:
    """(size, size, 3) uint8 crop of ``window`` in ``style``; ``name`` seeds its noise."""
    n = size * SUPERSAMPLE
    x0, y1 = window.cx - window.side / 2, window.cy + window.side / 2
    px = window.side / n
    sel = np.flatnonzero((index.hi[:, 0] >= x0) & (index.lo[:, 0] <= x0 + window.side)
                         & (index.hi[:, 1] >= y1 - window.side) & (index.lo[:, 1] <= y1))
    tile = TileGrid(name, n, n, x0, y1, px, px, None)
    tris = index.tris[sel]
    owner = index.owner[sel]
    used = sorted(set(owner.tolist()))
    colours = np.zeros((len(index.ids), 3))
    if used:
        colours[used] = building_colours([index.ids[i] for i in used], style.family, seed)
    tt = TileTriangles(tile.uv(tris[..., 0], tris[..., 1]), tris[..., 2], index.normals[sel],
                       colours[owner], owner)
    img = render_tile(tile, tt, seed, style, px)
    return np.asarray(img.reshape(size, SUPERSAMPLE, size, SUPERSAMPLE, 3).mean(axis=(1, 3))
                      .round().astype(np.uint8))


__all__ = ["SceneIndex", "render_window"]
