"""A tile index over a folder of aerial images: where each image lies, in which CRS.

Three ways an image is placed, tried in this order:

1. a world file beside it (``x.pgw`` / ``x.jgw`` / ``x.tfw`` / ``x.wld``, or ``x.png.wld``), with
   the CRS from a ``.prj`` beside it, else the ``crs`` option of the index;
2. GeoTIFF georeferencing, read with rasterio (GDAL): any transform and CRS GDAL knows;
3. a JIS X 0410 mesh-code name (``53394525.png``): the image spans the code's cell in
   JGD2011 geographic coordinates (EPSG:6668), north up.

Every tile is described by a pixel-centre affine ``x = a*col + b*row + c, y = d*col + e*row + f``
(the world-file convention: ``c, f`` is the centre of the upper-left pixel).

A *tile source* (:class:`TileSource`) is what crops read: :class:`TileIndex` here, and
:class:`cityweaver.imagery.xyz.XYZTiles` for ``{z}/{x}/{y}`` web-map folders;
:func:`cityweaver.imagery.sources.open_tiles` picks one for a folder.
"""

from __future__ import annotations

import collections
import functools
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from cityweaver import log
from cityweaver.errors import InputError
from cityweaver.geo import meshcode

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff")
WORLD_SUFFIXES = {".png": (".pgw", ".pngw"), ".jpg": (".jgw", ".jpgw"),
                  ".jpeg": (".jgw", ".jpegw"), ".tif": (".tfw", ".tifw"),
                  ".tiff": (".tfw", ".tiffw")}
MESH_CRS = 6668  # JGD2011 geographic: the frame mesh codes are defined in


@dataclass
class Tile:
    """One georeferenced image: its file, size, pixel-centre affine and CRS (None: unknown)."""

    path: Path
    width: int
    height: int
    affine: np.ndarray  # (2, 3): [[a, b, c], [d, e, f]]
    crs: Any = None  # pyproj.CRS or None
    how: str = "worldfile"

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the pixel edges, in the tile's CRS."""
        cols = np.array([-0.5, self.width - 0.5, -0.5, self.width - 0.5])
        rows = np.array([-0.5, -0.5, self.height - 0.5, self.height - 0.5])
        x, y = self.to_world(cols, rows)
        return float(x.min()), float(y.min()), float(x.max()), float(y.max())

    def to_world(self, col: np.ndarray, row: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        (a, b, c), (d, e, f) = self.affine
        return a * col + b * row + c, d * col + e * row + f

    def to_pixel(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World → fractional (col, row), pixel centres at integers."""
        (a, b, c), (d, e, f) = self.affine
        det = a * e - b * d
        dx, dy = np.asarray(x) - c, np.asarray(y) - f
        return (e * dx - b * dy) / det, (-d * dx + a * dy) / det


def read_world_file(path: str | Path) -> np.ndarray:
    """The 6 numbers of a world file as a (2, 3) pixel-centre affine."""
    try:
        vals = [float(t) for t in Path(path).read_text(encoding="ascii").split()]
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"cannot read world file: {e}", str(path)) from None
    except ValueError:
        raise InputError("a world file holds 6 numbers", str(path)) from None
    if len(vals) != 6:
        raise InputError(f"a world file holds 6 numbers, found {len(vals)}", str(path))
    a, d, b, e_, c, f = vals
    if a * e_ - b * d == 0:
        raise InputError("world file describes a degenerate (zero-area) pixel", str(path))
    return np.array([[a, b, c], [d, e_, f]])


def world_file_text(affine: np.ndarray) -> str:
    (a, b, c), (d, e, f) = np.asarray(affine, dtype=np.float64)
    return "".join(f"{float(v)!r}\n" for v in (a, d, b, e, c, f))


def parse_crs(value: Any) -> Any:
    """A pyproj CRS from an EPSG int, ``EPSG:N``, WKT or a CRS; None stays None."""
    if value is None:
        return None
    import pyproj

    try:
        if isinstance(value, int):
            return pyproj.CRS.from_epsg(value)
        return pyproj.CRS.from_user_input(value)
    except pyproj.exceptions.CRSError as e:
        raise InputError(f"unknown CRS {str(value)[:60]!r}: {e}") from None


def _find_world_file(img: Path) -> Path | None:
    for suffix in WORLD_SUFFIXES.get(img.suffix.lower(), ()) + (".wld",):
        for cand in (img.with_suffix(suffix), img.with_suffix(suffix.upper()),
                     img.with_name(img.name + ".wld")):
            if cand.is_file():
                return cand
    return None


def image_size(path: Path) -> tuple[int, int]:
    from PIL import Image

    try:
        with Image.open(path) as im:
            return im.size
    except (OSError, SyntaxError) as e:
        raise InputError(f"cannot read image: {e}", str(path)) from None


def _mesh_affine(code: str, width: int, height: int) -> np.ndarray:
    b = meshcode.bounds(code)
    a = (b.east - b.west) / width
    e = -(b.north - b.south) / height
    return np.array([[a, 0.0, b.west + a / 2], [0.0, e, b.north + e / 2]])


def _geotiff(path: Path) -> tuple[np.ndarray, Any, int, int] | None:
    """(affine, CRS, width, height) of a GeoTIFF read with rasterio (GDAL); None when the
    file carries no georeference."""
    import rasterio
    from rasterio.errors import NotGeoreferencedWarning, RasterioIOError

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NotGeoreferencedWarning)
            with rasterio.open(path) as ds:
                t, crs, w, h = ds.transform, ds.crs, ds.width, ds.height
    except RasterioIOError as e:
        raise InputError(f"cannot read GeoTIFF: {e}", str(path)) from None
    if t.is_identity and crs is None:
        return None
    affine = np.array([[t.a, t.b, t.c + (t.a + t.b) / 2], [t.d, t.e, t.f + (t.d + t.e) / 2]])
    return affine, (parse_crs(crs.to_wkt()) if crs else None), w, h


WHOLE_READ_PIXELS = 4096 * 4096  # larger GeoTIFFs are read window by window, not whole
STRETCH_SIDE = 1024  # the decimated read that finds a wide band's range


def _open_geotiff(path: Path) -> Any:
    import rasterio

    return rasterio.open(path)


@functools.lru_cache(maxsize=64)
def _geotiff_layout(path: str) -> tuple[tuple[int, ...], float | None, float | None]:
    """(the colour bands to read, the low and high of a wide band's data) of a GeoTIFF; the
    range from a read decimated to at most STRETCH_SIDE pixels a side (exact when smaller),
    so windows of one file are stretched alike."""
    with _open_geotiff(Path(path)) as ds:
        alpha = [i + 1 for i, c in enumerate(ds.colorinterp) if c.name == "alpha"]
        bands = tuple(i + 1 for i in range(ds.count) if i + 1 not in alpha)[:3]
        if ds.dtypes[bands[0] - 1] == "uint8":
            return bands, None, None
        shape = (len(bands), min(ds.height, STRETCH_SIDE), min(ds.width, STRETCH_SIDE))
        data = ds.read(bands, out_shape=shape).astype(np.float64)
        mask = ds.dataset_mask(out_shape=shape[1:]) > 0
    use = np.isfinite(data) & mask[None]
    if not use.any():
        return bands, 0.0, 0.0
    return bands, float(data[use].min()), float(data[use].max())


def _read_geotiff_pixels(path: Path, window: tuple[int, int, int, int] | None = None
                         ) -> tuple[np.ndarray, np.ndarray | None]:
    """RGB (h, w, 3) uint8 and the data mask of a GeoTIFF, whole or the window (col0, row0,
    col1, row1), both ends inclusive."""
    from rasterio.errors import NotGeoreferencedWarning, RasterioIOError
    from rasterio.windows import Window

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NotGeoreferencedWarning)
            bands, lo, hi = _geotiff_layout(str(path))
            win = None if window is None else Window(
                window[0], window[1], window[2] - window[0] + 1, window[3] - window[1] + 1)
            with _open_geotiff(path) as ds:
                data = np.moveaxis(ds.read(list(bands), window=win), 0, -1)
                mask = ds.dataset_mask(window=win) > 0
    except RasterioIOError as e:
        raise InputError(f"cannot read image: {e}", str(path)) from None
    if lo is None or hi is None:
        rgb = data
    else:
        arr = np.where(np.isfinite(data), data.astype(np.float64), lo)
        scale = 255.0 / (hi - lo) if hi > lo else 0.0
        rgb = np.clip(np.rint((arr - lo) * scale), 0, 255).astype(np.uint8)
    if rgb.shape[2] < 3:
        rgb = np.repeat(rgb[..., :1], 3, axis=2)
    return np.ascontiguousarray(rgb), (None if mask.all() else mask)


def is_geotiff(tile: Tile) -> bool:
    return tile.path.suffix.lower() in (".tif", ".tiff")


def read_pixels(tile: Tile) -> tuple[np.ndarray, np.ndarray | None]:
    """A tile's RGB pixels (h, w, 3) uint8 and which hold data ((h, w) bool: alpha > 0 or
    not GDAL nodata), the mask None where every pixel does. GeoTIFFs are read with rasterio,
    other images with Pillow."""
    if is_geotiff(tile):
        return _read_geotiff_pixels(tile.path)
    from PIL import Image

    try:
        with Image.open(tile.path) as im:
            has_alpha = im.mode in ("RGBA", "LA", "PA") or "transparency" in im.info
            arr = np.asarray(im.convert("RGBA" if has_alpha else "RGB"))
    except (OSError, SyntaxError) as e:
        raise InputError(f"cannot read image: {e}", str(tile.path)) from None
    if not has_alpha:
        return arr, None
    mask = arr[..., 3] > 0
    return np.ascontiguousarray(arr[..., :3]), (None if mask.all() else mask)


def open_tile(path: str | Path, crs: Any = None) -> Tile | None:
    """Describe one image file, or None when nothing places it (no world file, tags or code)."""
    p = Path(path)
    wf = _find_world_file(p)
    if wf is not None:
        w, h = image_size(p)
        prj = p.with_suffix(".prj")
        tile_crs = parse_crs(prj.read_text(encoding="utf-8", errors="replace")) \
            if prj.is_file() else crs
        return Tile(p, w, h, read_world_file(wf), tile_crs, "worldfile")
    if p.suffix.lower() in (".tif", ".tiff"):
        got = _geotiff(p)
        if got is not None:
            affine, tile_crs, w, h = got
            return Tile(p, w, h, affine, tile_crs if tile_crs is not None else crs, "geotiff")
    code = meshcode.code_from_name(p.name)
    if code is not None:
        w, h = image_size(p)
        return Tile(p, w, h, _mesh_affine(code, w, h), parse_crs(MESH_CRS), "meshcode")
    return None


def _crs_key(crs: Any) -> str:
    return "" if crs is None else crs.to_wkt()


def _bbox_hits(bounds: np.ndarray, x: Any, y: Any) -> np.ndarray:
    """Which tile bounds (k, 4) meet the bounding box of the finite points (x, y)."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    ok = np.isfinite(x) & np.isfinite(y)
    if not ok.any():
        return np.zeros(len(bounds), dtype=bool)
    lo_x, hi_x, lo_y, hi_y = x[ok].min(), x[ok].max(), y[ok].min(), y[ok].max()
    return ((bounds[:, 0] <= hi_x) & (bounds[:, 2] >= lo_x) & (bounds[:, 1] <= hi_y)
            & (bounds[:, 3] >= lo_y))


_TRANSFORMERS: dict[tuple[str, str], Any] = {}


def cached_transformer(src: Any, dst: Any) -> Any:
    """A pyproj transformer src → dst (x/y order), cached per process; None when either CRS
    is unknown or both are the same."""
    if src is None or dst is None:
        return None
    key = (_crs_key(src), _crs_key(dst))
    if key[0] == key[1]:
        return None
    if key not in _TRANSFORMERS:
        import pyproj

        _TRANSFORMERS[key] = pyproj.Transformer.from_crs(src, dst, always_xy=True)
    return _TRANSFORMERS[key]


class PixelCache:
    """The pixels and data mask of the tiles read last (:func:`read_pixels`), least recently
    used out: a crop meets a handful of tiles, its neighbours the same ones."""

    def __init__(self) -> None:
        self._items: collections.OrderedDict[Path, tuple[np.ndarray, np.ndarray | None]] = \
            collections.OrderedDict()

    def read(self, tile: Tile, size: int) -> tuple[np.ndarray, np.ndarray | None]:
        """The tile's (rgb, mask), from the cache, keeping at most ``size`` tiles."""
        if tile.path in self._items:
            self._items.move_to_end(tile.path)
            return self._items[tile.path]
        got = read_pixels(tile)
        self._items[tile.path] = got
        while len(self._items) > size:
            self._items.popitem(last=False)
        return got


class TileSource(Protocol):
    """What a crop reads: the tiles under some points, and their pixels."""

    unreadable: list[str]

    def __len__(self) -> int: ...

    def __iter__(self) -> Iterator[Tile]: ...

    def candidates(self, x: np.ndarray, y: np.ndarray, src_crs: Any
                   ) -> Iterator[tuple[Tile, np.ndarray, np.ndarray]]:
        """Tiles that may hold the points (x, y) given in ``src_crs``, each with the points
        in the tile's CRS."""
        ...

    def region(self, tile: Tile, c0: int, r0: int, c1: int, r1: int
               ) -> tuple[np.ndarray, np.ndarray | None, int, int]:
        """RGB pixels (h, w, 3) uint8 holding at least the tile's columns c0..c1 and rows
        r0..r1 (inclusive), which of them hold data ((h, w) bool, None: all), and the column
        and row of their first pixel in the tile."""
        ...


@dataclass
class TileIndex:
    """Every placed image under a folder, grouped by CRS, with a small cache of pixels.

    ``crs`` is the CRS of world-file images that have no ``.prj``; a tile whose CRS stays
    unknown is assumed to be in the buildings' CRS. ``warn``: say on stderr how many images
    are unreadable or unplaced (a caller that reports each one itself turns it off).
    """

    root: Path
    crs: Any = None
    cache_size: int = 4
    warn: bool = True
    whole_read_pixels: int = WHOLE_READ_PIXELS  # larger GeoTIFFs: read window by window
    tiles: list[Tile] = field(default_factory=list)
    unplaced: list[Path] = field(default_factory=list)
    unreadable: list[str] = field(default_factory=list)  # one message per broken image

    def __post_init__(self) -> None:
        self.root = Path(self.root)
        if not self.root.is_dir():
            raise InputError("not a folder of image tiles", str(self.root))
        self.crs = parse_crs(self.crs)
        for p in sorted(self.root.rglob("*")):
            if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file():
                try:
                    tile = open_tile(p, self.crs)
                except InputError as e:  # one broken file must not hide the other tiles
                    self.unreadable.append(str(e))
                    continue
                (self.tiles.append(tile) if tile else self.unplaced.append(p))
        if self.unreadable and self.warn:
            log.warn(f"{len(self.unreadable)} unreadable image(s) in {self.root} are ignored, "
                     f"e.g. {self.unreadable[0]}")
        if self.unplaced and self.warn:
            log.warn(f"{len(self.unplaced)} image(s) in {self.root} have no world file, "
                     f"GeoTIFF tags or mesh-code name and are ignored")
        members: dict[str, tuple[Any, list[int]]] = {}
        for i, t in enumerate(self.tiles):
            members.setdefault(_crs_key(t.crs), (t.crs, []))[1].append(i)
        # CRS key → (CRS, tile indices, their bounds (k, 4))
        self._groups: dict[str, tuple[Any, list[int], np.ndarray]] = {
            key: (crs, idx, np.array([self.tiles[i].bounds for i in idx]).reshape(-1, 4))
            for key, (crs, idx) in members.items()}
        self._pixels = PixelCache()

    def __len__(self) -> int:
        return len(self.tiles)

    def __iter__(self) -> Iterator[Tile]:
        return iter(self.tiles)

    def transformer(self, src: Any, dst: Any) -> Any:
        """A cached pyproj transformer src → dst (x/y order), None when no reprojection."""
        return cached_transformer(src, dst)

    def candidates(self, x: np.ndarray, y: np.ndarray, src_crs: Any
                   ) -> Iterator[tuple[Tile, np.ndarray, np.ndarray]]:
        """Tiles whose bounds meet the points (x, y) given in ``src_crs``, with the points in
        each tile's CRS.

        Tiles of a known CRS come first. Points in an unknown CRS only meet tiles of unknown
        CRS (nothing says how to reproject them); tiles of unknown CRS are taken to be in the
        points' CRS.
        """
        groups = sorted(self._groups.values(), key=lambda g: g[0] is None)
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        # the points' bbox outline (corners and edge midpoints) decides which tiles to try,
        # so only groups that may hold the points pay for reprojecting all of them
        gx = np.array([x.min(), (x.min() + x.max()) / 2, x.max()])
        gy = np.array([y.min(), (y.min() + y.max()) / 2, y.max()])
        ox, oy = (a.ravel() for a in np.meshgrid(gx, gy))
        for crs, idx, b in groups:
            if src_crs is None and crs is not None:
                continue
            tr = self.transformer(src_crs, crs)
            hit = _bbox_hits(b, *((ox, oy) if tr is None else tr.transform(ox, oy)))
            if not hit.any():
                continue
            tx, ty = (x, y) if tr is None else tr.transform(x, y)
            tx, ty = np.asarray(tx, dtype=np.float64), np.asarray(ty, dtype=np.float64)
            for j in np.flatnonzero(hit & _bbox_hits(b, tx, ty)):
                yield self.tiles[idx[j]], tx, ty

    def region(self, tile: Tile, c0: int, r0: int, c1: int, r1: int
               ) -> tuple[np.ndarray, np.ndarray | None, int, int]:
        """Pixels holding columns c0..c1, rows r0..r1 (see :class:`TileSource`): a window of
        a GeoTIFF larger than ``whole_read_pixels``, else the whole image (cached)."""
        if is_geotiff(tile) and tile.width * tile.height > self.whole_read_pixels:
            rgb, mask = _read_geotiff_pixels(tile.path, (c0, r0, c1, r1))
            return rgb, mask, c0, r0
        rgb, mask = self._pixels.read(tile, self.cache_size)
        return rgb, mask, 0, 0


__all__ = [
    "IMAGE_SUFFIXES",
    "MESH_CRS",
    "PixelCache",
    "Tile",
    "TileIndex",
    "TileSource",
    "cached_transformer",
    "image_size",
    "open_tile",
    "parse_crs",
    "read_pixels",
    "read_world_file",
    "world_file_text",
]
