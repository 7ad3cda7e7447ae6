"""XYZ web-map tiles: a ``{z}/{x}/{y}.{png,jpg}`` folder in Web Mercator (EPSG:3857).

GSI's seamless orthophotos (``cyberjapandata.gsi.go.jp/xyz/seamlessphoto/{z}/{x}/{y}.jpg``) and
PLATEAU's ortho tiles come this way: at zoom ``z`` the square ``±HALF_WORLD`` metres of Web
Mercator is cut into ``2**z × 2**z`` tiles, ``x`` counted from the west, ``y`` from the north
(the XYZ / "slippy map" convention, not TMS). :class:`XYZTiles` is a tile source like
:class:`cityweaver.imagery.tiles.TileIndex` (the same ``candidates`` / ``region``),
so a crop does not care which kind it reads: each crop sample point is reprojected into
EPSG:3857 with pyproj, the tiles under the points are found by arithmetic (no index of the
whole pyramid is held), and crops spanning tile borders take each point from the tile that
holds it. One zoom level is read: the one given, else the highest present.

:func:`write_pyramid` cuts any tile source (world-file, GeoTIFF, mesh-code tiles) into such a
pyramid, with RGBA PNGs whose alpha is 0 where the source had no pixel.
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cityweaver import log
from cityweaver.errors import InputError
from cityweaver.imagery.crop import sample_points
from cityweaver.imagery.tiles import (
    PixelCache,
    Tile,
    TileSource,
    cached_transformer,
    image_size,
    parse_crs,
)
from cityweaver.io.arrays import sorted_unique

WEB_MERCATOR = 3857
HALF_WORLD = math.pi * 6378137.0  # 20037508.342789244 m: Web Mercator's x (and y) extent
MAX_ZOOM = 30
XYZ_SUFFIXES = (".png", ".jpg", ".jpeg")
TILE_PIXELS = 256


def tile_span(zoom: int) -> float:
    """Side of one tile at ``zoom``, in Web Mercator metres."""
    return 2 * HALF_WORLD / (1 << zoom)


def tile_bounds(zoom: int, x: int, y: int) -> tuple[float, float, float, float]:
    """(xmin, ymin, xmax, ymax) of tile ``z/x/y`` in EPSG:3857 metres."""
    s = tile_span(zoom)
    xmin, ymax = -HALF_WORLD + x * s, HALF_WORLD - y * s
    return xmin, ymax - s, xmin + s, ymax


def tile_affine(zoom: int, x: int, y: int, width: int = TILE_PIXELS,
                height: int = TILE_PIXELS) -> np.ndarray:
    """The pixel-centre affine (the world-file convention of :class:`Tile`) of ``z/x/y``."""
    xmin, _, _, ymax = tile_bounds(zoom, x, y)
    a, e = tile_span(zoom) / width, -tile_span(zoom) / height
    return np.array([[a, 0.0, xmin + a / 2], [0.0, e, ymax + e / 2]])


def tile_of(mx: Any, my: Any, zoom: int) -> tuple[np.ndarray, np.ndarray]:
    """Column and row (x, y) of the tiles holding Web Mercator points, clamped to the world."""
    n = 1 << zoom
    s = tile_span(zoom)
    tx = np.floor((np.asarray(mx, dtype=np.float64) + HALF_WORLD) / s)
    ty = np.floor((HALF_WORLD - np.asarray(my, dtype=np.float64)) / s)
    return (np.clip(tx, 0, n - 1).astype(np.int64), np.clip(ty, 0, n - 1).astype(np.int64))


def zoom_for(pixel_m: float, tile_pixels: int = TILE_PIXELS) -> int:
    """The lowest zoom whose pixels (Web Mercator metres) are no larger than ``pixel_m``."""
    if not (pixel_m > 0 and math.isfinite(pixel_m)):
        raise ValueError(f"pixel size must be positive, got {pixel_m}")
    z = math.ceil(math.log2(2 * HALF_WORLD / (tile_pixels * pixel_m)) - 1e-9)
    return int(min(max(z, 0), MAX_ZOOM))


def _int_name(name: str) -> int | None:
    return int(name) if name.isdigit() and len(name) < 10 else None


def zoom_levels(root: str | Path) -> list[int]:
    """The zoom levels of an XYZ folder: integer sub-folders holding ``x/y.{png,jpg}`` tiles."""
    found = []
    with contextlib.suppress(OSError), os.scandir(root) as it:
        for z_entry in it:
            z = _int_name(z_entry.name)
            if z is None or z > MAX_ZOOM or not z_entry.is_dir():
                continue
            if any(True for _ in _tiles_of(Path(z_entry.path), stop_at_first=True)):
                found.append(z)
    return sorted(found)


def _tiles_of(zdir: Path, stop_at_first: bool = False) -> Iterator[tuple[int, int, Path]]:
    with os.scandir(zdir) as xs:
        for x_entry in sorted(xs, key=lambda e: e.name):
            x = _int_name(x_entry.name)
            if x is None or not x_entry.is_dir():
                continue
            with os.scandir(x_entry.path) as ys:
                for y_entry in sorted(ys, key=lambda e: e.name):
                    stem, dot, suffix = y_entry.name.rpartition(".")
                    y = _int_name(stem)
                    if y is None or not dot or f".{suffix.lower()}" not in XYZ_SUFFIXES:
                        continue
                    yield x, y, Path(y_entry.path)
                    if stop_at_first:
                        return


def is_xyz_folder(root: str | Path) -> bool:
    """Whether ``root`` holds ``{z}/{x}/{y}.{png,jpg}`` tiles."""
    return bool(zoom_levels(root))


@dataclass
class XYZTiles:
    """The tiles of one zoom level of an XYZ folder, as a tile source (see the module text).

    ``zoom``: the level to read (default: the highest present). ``cache_size`` tiles' pixels
    are kept (a 64-pixel crop of a large building at zoom 19 meets a dozen tiles). Tiles are
    opened when a crop first needs them, so an unreadable one is warned about then (``warn``
    is kept for the interface of :class:`cityweaver.imagery.tiles.TileIndex`).
    """

    root: Path
    zoom: int | None = None
    cache_size: int = 64
    warn: bool = True
    unreadable: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.root = Path(self.root)
        if not self.root.is_dir():
            raise InputError("not a folder of image tiles", str(self.root))
        levels = zoom_levels(self.root)
        if not levels:
            raise InputError("no {z}/{x}/{y}.png or .jpg tiles in this folder", str(self.root))
        if self.zoom is None:
            self.zoom = levels[-1]
        elif self.zoom not in levels:
            raise InputError(f"no tiles at zoom {self.zoom}; zoom levels present: "
                             f"{', '.join(map(str, levels))}", str(self.root))
        self.crs = parse_crs(WEB_MERCATOR)
        self.levels = levels
        self._files = {(x, y): p for x, y, p in _tiles_of(self.root / str(self.zoom))}
        self._tiles: dict[tuple[int, int], Tile | None] = {}
        self._pixels = PixelCache()

    @property
    def level(self) -> int:
        assert self.zoom is not None
        return self.zoom

    def __len__(self) -> int:
        return len(self._files)

    def __iter__(self) -> Iterator[Tile]:
        for key in sorted(self._files):
            tile = self.tile(*key)
            if tile is not None:
                yield tile

    def tile(self, x: int, y: int) -> Tile | None:
        """Tile ``x/y`` of the zoom level read, None where there is no (readable) file."""
        key = (x, y)
        if key not in self._tiles:
            path = self._files.get(key)
            tile = None
            if path is not None:
                try:
                    w, h = image_size(path)
                    tile = Tile(path, w, h, tile_affine(self.level, x, y, w, h), self.crs, "xyz")
                except InputError as e:  # one broken tile must not hide the others
                    self.unreadable.append(str(e))  # found late: always said, once
                    log.warn(f"{e}; that tile is ignored")
            self._tiles[key] = tile
        return self._tiles[key]

    def candidates(self, x: np.ndarray, y: np.ndarray, src_crs: Any
                   ) -> Iterator[tuple[Tile, np.ndarray, np.ndarray]]:
        """Tiles under the points (x, y) given in ``src_crs``, with the points in EPSG:3857.

        Points in an unknown CRS (``None``) meet no tile: nothing says how to reproject them.
        """
        if src_crs is None:
            return
        tr = cached_transformer(src_crs, self.crs)
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        mx, my = (x, y) if tr is None else tr.transform(x, y)
        mx, my = np.asarray(mx, dtype=np.float64), np.asarray(my, dtype=np.float64)
        ok = np.isfinite(mx) & np.isfinite(my) & (np.abs(my) <= HALF_WORLD)
        if not ok.any():
            return
        tx, ty = tile_of(mx[ok], my[ok], self.level)
        n = 1 << self.level
        for key in sorted_unique(tx * n + ty).tolist():  # each tile once, west to east
            tile = self.tile(key // n, key % n)
            if tile is not None:
                yield tile, mx, my

    def region(self, tile: Tile, c0: int, r0: int, c1: int, r1: int
               ) -> tuple[np.ndarray, np.ndarray | None, int, int]:
        """The whole tile (cached): its pixels, which hold data (alpha > 0), offset 0, 0."""
        rgb, mask = self._pixels.read(tile, self.cache_size)
        return rgb, mask, 0, 0


def source_bounds(source: TileSource, crs: Any) -> tuple[float, float, float, float]:
    """(xmin, ymin, xmax, ymax) of every tile of ``source``, in ``crs`` (edges densified)."""
    boxes = []
    for tile in source:
        b = tile.bounds
        tr = cached_transformer(tile.crs, crs)
        boxes.append(b if tr is None else tr.transform_bounds(*b, densify_pts=21))
    if not boxes:
        raise InputError("no georeferenced tiles to cut into a pyramid")
    arr = np.array(boxes)
    return (float(arr[:, 0].min()), float(arr[:, 1].min()), float(arr[:, 2].max()),
            float(arr[:, 3].max()))


def source_pixel_m(source: TileSource) -> float:
    """The finest pixel of ``source``'s tiles, in Web Mercator metres at the tile's centre."""
    best = math.inf
    merc = parse_crs(WEB_MERCATOR)
    for tile in source:
        tr = cached_transformer(tile.crs, merc)
        col = np.array([tile.width / 2, tile.width / 2 + 1, tile.width / 2])
        row = np.array([tile.height / 2, tile.height / 2, tile.height / 2 + 1])
        x, y = tile.to_world(col, row)
        if tr is not None:
            x, y = (np.asarray(v) for v in tr.transform(x, y))
        best = min(best, float(np.hypot(x[1] - x[0], y[1] - y[0])),
                   float(np.hypot(x[2] - x[0], y[2] - y[0])))
    return best


def _render_tile(source: TileSource, zoom: int, x: int, y: int, merc: Any
                 ) -> np.ndarray | None:
    """(256, 256, 4) uint8 RGBA of tile ``z/x/y`` sampled from ``source``; None when empty."""
    aff = tile_affine(zoom, x, y)
    idx = (np.arange(TILE_PIXELS) + 0.0)
    mx = aff[0, 0] * idx[None, :] + aff[0, 2] + np.zeros((TILE_PIXELS, 1))
    my = aff[1, 1] * idx[:, None] + aff[1, 2] + np.zeros((1, TILE_PIXELS))
    colours, got = sample_points(source, mx.ravel(), my.ravel(), merc)
    if not got.any():
        return None
    rgba = np.zeros((TILE_PIXELS * TILE_PIXELS, 4), np.uint8)
    rgba[:, :3] = np.clip(np.rint(colours), 0, 255).astype(np.uint8)
    rgba[:, 3] = np.where(got, 255, 0)
    rgba[~got, :3] = 0
    return rgba.reshape(TILE_PIXELS, TILE_PIXELS, 4)


def _halve(children: list[list[np.ndarray | None]]) -> np.ndarray | None:
    """A parent tile from its 2 × 2 children (alpha-weighted means of 2 × 2 pixels)."""
    if all(c is None for row in children for c in row):
        return None
    full = np.zeros((2 * TILE_PIXELS, 2 * TILE_PIXELS, 4), np.float64)
    for r in range(2):
        for c in range(2):
            child = children[r][c]
            if child is not None:
                full[r * TILE_PIXELS:(r + 1) * TILE_PIXELS,
                     c * TILE_PIXELS:(c + 1) * TILE_PIXELS] = child
    blocks = full.reshape(TILE_PIXELS, 2, TILE_PIXELS, 2, 4)
    w = blocks[..., 3:4] / 255.0
    wsum = w.sum(axis=(1, 3))
    rgb = (blocks[..., :3] * w).sum(axis=(1, 3)) / np.maximum(wsum, 1e-12)
    out = np.zeros((TILE_PIXELS, TILE_PIXELS, 4), np.uint8)
    out[..., :3] = np.clip(np.rint(rgb), 0, 255).astype(np.uint8)
    out[..., 3] = np.where(wsum[..., 0] > 0, 255, 0)
    out[out[..., 3] == 0, :3] = 0
    return out


def _save(img: np.ndarray, path: Path, fmt: str) -> None:
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "png":
        Image.fromarray(img, "RGBA").save(path, compress_level=1)
    else:  # JPEG has no alpha: empty pixels stay black
        Image.fromarray(np.ascontiguousarray(img[..., :3]), "RGB").save(path, quality=92)


def _load(path: Path) -> np.ndarray:
    """A written tile back as RGBA (a JPEG's pixels all opaque)."""
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("RGBA"))


@dataclass
class PyramidSummary:
    out_dir: Path
    zoom: int
    min_zoom: int
    tiles: dict[int, int]  # zoom -> tiles written


def write_pyramid(source: TileSource, out_dir: str | Path, zoom: int | None = None,
                  min_zoom: int | None = None, fmt: str = "png",
                  bbox: tuple[float, float, float, float] | None = None,
                  bbox_crs: Any = 4326) -> PyramidSummary:
    """Cut ``source`` into ``out_dir/{z}/{x}/{y}.{fmt}`` from ``zoom`` (default: the lowest
    zoom at least as fine as the source's pixels, :func:`zoom_for`) down to ``min_zoom``
    (default: ``zoom`` only). ``zoom`` is sampled from the source bilinearly at each tile
    pixel's centre; each lower level averages its 2 × 2 children. Tiles with no source
    pixel are not written; ``bbox`` (xmin, ymin, xmax, ymax in ``bbox_crs``, default lon/lat)
    limits the tiles to those it meets. Written into a hidden folder beside ``out_dir`` and
    moved into place at the end; an existing non-empty ``out_dir`` is refused."""
    if fmt not in ("png", "jpg"):
        raise ValueError(f"format must be png or jpg, got {fmt!r}")
    out = Path(out_dir)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputError("the output exists and is not an empty folder: choose another",
                         str(out))
    merc = parse_crs(WEB_MERCATOR)
    zoom = zoom_for(source_pixel_m(source)) if zoom is None else int(zoom)
    min_zoom = zoom if min_zoom is None else int(min_zoom)
    if not 0 <= min_zoom <= zoom <= MAX_ZOOM:
        raise InputError(f"zoom levels must satisfy 0 <= min zoom <= zoom <= {MAX_ZOOM}, "
                         f"got {min_zoom} and {zoom}")
    xmin, ymin, xmax, ymax = source_bounds(source, merc)
    if bbox is not None:
        tr = cached_transformer(parse_crs(bbox_crs), merc)
        bx = bbox if tr is None else tr.transform_bounds(*bbox, densify_pts=21)
        xmin, ymin = max(xmin, bx[0]), max(ymin, bx[1])
        xmax, ymax = min(xmax, bx[2]), min(ymax, bx[3])
        if xmin > xmax or ymin > ymax:
            raise InputError("the bounding box does not meet the source tiles")
    (x0, x1), (y0, y1) = (tile_of([xmin, xmax], [ymax, ymin], zoom))
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".part", dir=out.parent))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes 0700; the pyramid gets the usual mode
    counts: dict[int, int] = {}
    try:
        level: set[tuple[int, int]] = set()  # tiles written; coarser levels read them back
        for ty in range(int(y0), int(y1) + 1):
            for tx in range(int(x0), int(x1) + 1):
                img = _render_tile(source, zoom, tx, ty, merc)
                if img is not None:
                    level.add((tx, ty))
                    _save(img, tmp / str(zoom) / str(tx) / f"{ty}.{fmt}", fmt)
        counts[zoom] = len(level)
        for z in range(zoom - 1, min_zoom - 1, -1):
            up: set[tuple[int, int]] = set()
            for px, py in sorted({(kx // 2, ky // 2) for kx, ky in level}):
                kids = [[_load(tmp / str(z + 1) / str(2 * px + c) / f"{2 * py + r}.{fmt}")
                         if (2 * px + c, 2 * py + r) in level else None for c in range(2)]
                        for r in range(2)]
                img = _halve(kids)
                if img is not None:
                    up.add((px, py))
                    _save(img, tmp / str(z) / str(px) / f"{py}.{fmt}", fmt)
            counts[z] = len(up)
            level = up
        if out.exists():
            out.rmdir()
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return PyramidSummary(out, zoom, min_zoom, counts)


__all__ = [
    "HALF_WORLD",
    "WEB_MERCATOR",
    "PyramidSummary",
    "XYZTiles",
    "is_xyz_folder",
    "source_bounds",
    "source_pixel_m",
    "tile_affine",
    "tile_bounds",
    "tile_of",
    "tile_span",
    "write_pyramid",
    "zoom_for",
    "zoom_levels",
]
