"""Stand-in orthophotos rendered from LoD2 (else LoD1) models, for areas without real photos.

Buildings are rasterised top-down with a numpy z-buffer (no Python loop over triangles): each
pixel shows the highest roof triangle above it, flat-shaded by its normal under a fixed sun
(``SUN_AZIMUTH_DEG`` from north, ``SUN_ELEVATION_DEG`` up), so gabled, hipped and flat roofs
look different as in a photo. Each building gets a roof colour from a small palette (a stable
hash of its id); the ground is a muted green-grey with low-frequency variation; mild noise is
added everywhere. Ground colours are chosen *greener* than every roof colour
(``greenness = G - (R + B) / 2``), which is what lets tests find the roofs in the pixels.

Tiles: where the data lie in Japan the tiles are JIS X 0410 third-order mesh cells (~1 km),
named by their 8-digit code, in JGD2011 geographic coordinates (EPSG:6668) with the pixel size
chosen so a pixel is about ``gsd`` metres. Elsewhere the tiles are 1 km squares of the data's
own CRS named ``tile_EPSG<n>_E<km>_N<km>`` (``tile_local_...`` without a CRS), so data in
different CRSs never overwrite each other's tiles. Every tile gets a world file (``.pgw`` /
``.jgw``) and, when
the CRS is known, a ``.prj`` (WKT), so :class:`cityweaver.imagery.tiles.TileIndex` and GIS tools
place it. Only tiles that contain a building are written. JPEG (quality 92) is the default:
PNG of a noisy 17-megapixel tile takes ~12 s to encode and ~30 MB, JPEG 0.4 s and ~2 MB.
"""

from __future__ import annotations

import math
import os
import time
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cityweaver import log
from cityweaver.errors import InputError
from cityweaver.geo import meshcode
from cityweaver.geo.crs import is_geographic
from cityweaver.geometry import SURFACE_GROUND, mesh_from_feature
from cityweaver.geometry.raster import plane_coefficients, zbuffer
from cityweaver.imagery.style import (
    FAMILIES,
    Style,
    building_colours,
    cast_shadows,
    clutter,
    finish,
    ground,
    light,
    random_style,
    texture,
)
from cityweaver.imagery.tiles import MESH_CRS, parse_crs, world_file_text
from cityweaver.io.atomic import atomic_output
from cityweaver.io.files import expand_inputs
from cityweaver.io.inputs import open_buildings

GREENNESS_THRESHOLD = 11.0  # ground is above, every (noisy) roof below
GRID_TILE_M = 1000.0
MIN_ABS_NZ = 0.02  # faces steeper than this are walls: invisible from straight above
MAX_TILE_PIXELS = 250e6  # ~1 km tiles: --gsd below ~0.06 m would not fit in memory


@dataclass
class Scene:
    """Visible (non-vertical, non-ground) triangles of many buildings, with their normals.

    Colours and light are applied per tile (:func:`render_tile`), so that each tile, or each
    crop, can have its own :class:`~cityweaver.imagery.style.Style`.
    """

    epsg: int | None
    tris: list[np.ndarray] = field(default_factory=list)     # (k, 3, 3) in the source CRS
    normals: list[np.ndarray] = field(default_factory=list)  # (k, 3) metric, upward
    ids: list[str] = field(default_factory=list)             # one per building
    buildings: int = 0
    no_geometry: int = 0
    failed: list[str] = field(default_factory=list)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(triangles, normals, owner building index) of the whole scene."""
        if not self.tris:
            return np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros(0, np.int64)
        owner = np.repeat(np.arange(len(self.tris)), [len(t) for t in self.tris])
        return np.concatenate(self.tris), np.concatenate(self.normals), owner


@dataclass
class RenderSummary:
    tiles: list[Path] = field(default_factory=list)
    buildings: int = 0
    no_geometry: int = 0
    triangles: int = 0
    pixels: int = 0
    seconds: float = 0.0
    failed: list[str] = field(default_factory=list)  # unreadable inputs, skipped


def sun_vector() -> np.ndarray:
    return Style().sun()


def _metric(tris: np.ndarray, geographic: bool) -> np.ndarray:
    """Triangles in (locally) metric units, so normals mean something in a lat/lon CRS."""
    if not geographic:
        return tris
    lat0 = math.radians(float(np.mean(tris[..., 1])))
    scale = np.array([111_320.0 * math.cos(lat0), 110_574.0, 1.0])
    return (tris - tris.reshape(-1, 3)[0]) * scale


def upward_normals(tris: np.ndarray, geographic: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(visible mask, unit normals (k, 3) of the upper side) of triangles seen from above."""
    m = _metric(tris, geographic)
    n = np.cross(m[:, 1] - m[:, 0], m[:, 2] - m[:, 0])
    length = np.linalg.norm(n, axis=1)
    n = n / np.where(length > 0, length, 1.0)[:, None]
    n *= np.where(n[:, 2] < 0, -1.0, 1.0)[:, None]
    return (length > 0) & (n[:, 2] > MIN_ABS_NZ), n


def shade(tris: np.ndarray, building_id: str, geographic: bool = False,
          style: Style | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(visible mask, colour (k, 3)) of one building's triangles in ``style`` (default: the
    fixed look)."""
    style = style or Style()
    visible, n = upward_normals(tris, geographic)
    base = building_colours([building_id], style.family, 0)[0]
    return visible, (light(n, style)[:, None] * base[None, :]).astype(np.float32)


def collect_scenes(inputs: Sequence[str | Path], progress: bool = False) -> list[Scene]:
    """Read every building of ``inputs`` (one scene per CRS) as visible coloured triangles."""
    scenes: dict[int | None, Scene] = {}
    failed: list[str] = []
    for path in expand_inputs(inputs):
        try:
            _collect_file(path, scenes)
        except InputError as e:  # one bad file in a folder does not stop the others
            failed.append(str(e))
            log.warn(f"skipped {e}")
        if progress:
            log.info(f"render-ortho: read {path}")
    out = list(scenes.values()) or [Scene(None)]
    out[0].failed = failed
    return out


def _collect_file(path: str, scenes: dict[int | None, Scene]) -> None:
    stream = open_buildings([path])
    for feature in stream:
        scene = scenes.setdefault(stream.epsg, Scene(stream.epsg))
        mesh = mesh_from_feature(feature, min_lod=2) or mesh_from_feature(feature, min_lod=1)
        if mesh is None or not len(mesh.faces):
            scene.no_geometry += 1
            continue
        keep = np.asarray(mesh.face_type) != SURFACE_GROUND
        tris = np.asarray(mesh.vertices)[np.asarray(mesh.faces)[keep]]
        visible, normals = upward_normals(tris, is_geographic(stream.epsg))
        scene.tris.append(tris[visible])
        scene.normals.append(normals[visible])
        scene.ids.append(feature.id)
        scene.buildings += 1


# ----- tiling ---------------------------------------------------------------------------
@dataclass
class TileGrid:
    """One output tile: name, pixel size, CRS and the world ↔ continuous-pixel mapping."""

    name: str
    width: int
    height: int
    x0: float  # west edge
    y1: float  # north edge
    dx: float  # pixel width in CRS units
    dy: float  # pixel height in CRS units
    epsg: int | None

    def uv(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Continuous pixel coordinates: pixel (i, j) spans [i, i+1) × [j, j+1)."""
        return np.stack([(x - self.x0) / self.dx, (self.y1 - y) / self.dy], axis=-1)

    def affine(self) -> np.ndarray:
        return np.array([[self.dx, 0.0, self.x0 + self.dx / 2],
                         [0.0, -self.dy, self.y1 - self.dy / 2]])


_CELL_LAT, _CELL_LON = 30 / 3600, 45 / 3600


def _mesh_cell_code(iy: int, ix: int) -> str:
    p, q, r = iy // 80, (iy % 80) // 10, iy % 10
    u, v, w = ix // 80, (ix % 80) // 10, ix % 10
    return f"{p:02d}{u:02d}{q}{v}{r}{w}"


def _mesh_tile(iy: int, ix: int, gsd: float) -> TileGrid:
    south, west = iy * _CELL_LAT, 100.0 + ix * _CELL_LON
    w_m, h_m = meshcode.cell_size_m(8, south + _CELL_LAT / 2)
    width, height = max(1, round(w_m / gsd)), max(1, round(h_m / gsd))
    return TileGrid(_mesh_cell_code(iy, ix), width, height, west, south + _CELL_LAT,
                    _CELL_LON / width, _CELL_LAT / height, MESH_CRS)


def _in_japan(tris: np.ndarray, epsg: int | None) -> tuple[bool, Any]:
    """Whether the data lie inside the JIS mesh domain, and the transformer to EPSG:6668."""
    if epsg is None or not len(tris):
        return False, None
    import pyproj

    tr = pyproj.Transformer.from_crs(parse_crs(epsg), parse_crs(MESH_CRS), always_xy=True)
    c = tris.reshape(-1, 3).mean(axis=0)
    lon, lat = tr.transform(c[0], c[1])
    return bool(20 <= lat <= 46.5 and 122 <= lon <= 154), tr


def plan_tiles(tris: np.ndarray, epsg: int | None, gsd: float
               ) -> list[tuple[TileGrid, np.ndarray, np.ndarray]]:
    """Tiles touched by the triangles: (tile, indices of its triangles, their (k, 3, 2) xy)."""
    japan, tr = _in_japan(tris, epsg)
    if japan:
        lon, lat = tr.transform(tris[..., 0].ravel(), tris[..., 1].ravel())
        xy = np.stack([lon, lat], axis=-1).reshape(-1, 3, 2)
        ix = np.floor((xy[..., 0] - 100.0) / _CELL_LON).astype(np.int64)
        iy = np.floor(xy[..., 1] / _CELL_LAT).astype(np.int64)

        def make(j: int, i: int) -> TileGrid:
            return _mesh_tile(int(j), int(i), gsd)
    else:
        if is_geographic(epsg):
            raise InputError(f"render-ortho outside Japan needs a projected CRS, not EPSG:{epsg}")
        xy = tris[..., :2]
        ix = np.floor(xy[..., 0] / GRID_TILE_M).astype(np.int64)
        iy = np.floor(xy[..., 1] / GRID_TILE_M).astype(np.int64)
        n = round(GRID_TILE_M / gsd)

        tag = f"EPSG{epsg}" if epsg is not None else "local"

        def make(j: int, i: int) -> TileGrid:
            return TileGrid(f"tile_{tag}_E{i:d}_N{j:d}", n, n, i * GRID_TILE_M,
                            (j + 1) * GRID_TILE_M, GRID_TILE_M / n, GRID_TILE_M / n, epsg)
    x_lo, x_hi, y_lo, y_hi = ix.min(1), ix.max(1), iy.min(1), iy.max(1)
    # a triangle meets at most 2 × 2 cells (it is far smaller than a 1 km tile)
    cells = set()
    for jj, ii in ((y_lo, x_lo), (y_lo, x_hi), (y_hi, x_lo), (y_hi, x_hi)):
        pairs = np.unique(np.stack([jj, ii], axis=1), axis=0)
        cells |= {(int(j), int(i)) for j, i in pairs}
    out = []
    for j, i in sorted(cells):
        sel = np.flatnonzero((x_lo <= i) & (x_hi >= i) & (y_lo <= j) & (y_hi >= j))
        if len(sel):
            out.append((make(j, i), sel, xy[sel]))
    return out


# ----- rasterisation --------------------------------------------------------------------
def ground_texture(height: int, width: int, rng: np.random.Generator) -> np.ndarray:
    """The default style's ground: a muted green-grey with low-frequency variation."""
    return ground(height, width, 1.0, Style(), rng)


@dataclass
class TileTriangles:
    """What a tile needs of its triangles: pixel positions, heights, normals, base colours."""

    uv: np.ndarray      # (k, 3, 2) continuous pixel coordinates
    z: np.ndarray       # (k, 3) heights, metres
    normals: np.ndarray  # (k, 3) upward unit normals (metric)
    base: np.ndarray    # (k, 3) unlit roof colour of each triangle's building
    owner: np.ndarray   # (k,) building number (varies the tile-row period)

    @classmethod
    def join(cls, parts: Sequence[TileTriangles]) -> TileTriangles:
        return cls(*(np.concatenate([getattr(p, f) for p in parts])
                     for f in ("uv", "z", "normals", "base", "owner")))


def render_tile(tile: TileGrid, tt: TileTriangles, seed: int = 0, style: Style | None = None,
                pixel_m: float = 0.25) -> np.ndarray:
    """The tile's image (h, w, 3) uint8: lit roofs over the ground, in ``style``.

    ``pixel_m``: the pixel's size in metres (textures, clutter and shadows are in metres).
    """
    style = style or Style()
    rng = np.random.default_rng([seed, zlib.crc32(tile.name.encode())])
    top = zbuffer(tt.uv, tt.z, tile.height, tile.width)
    img = ground(tile.height, tile.width, pixel_m, style, rng)
    hit = top >= 0
    k = top[hit]
    rgb = (light(tt.normals, style)[:, None] * tt.base).astype(np.float32)
    img[hit] = rgb[k]
    if style.family != "default":
        rows, cols = np.nonzero(hit)
        if style.texture > 0:
            img[hit] *= texture(tt.normals[k], cols * pixel_m, -rows * pixel_m, tt.owner[k],
                                style)[:, None].astype(np.float32)
        if style.clutter > 0:
            clutter(img, hit, pixel_m, style, rng)
        if style.shadows > 0:
            img[cast_shadows(_pixel_heights(tt, top), pixel_m, style)] *= 1 - style.shadows
    return finish(img, style, rng)


def _pixel_heights(tt: TileTriangles, top: np.ndarray) -> np.ndarray:
    """(h, w) height at each pixel centre: the top triangle's plane there, the lowest roof
    height where there is none (the ground, near enough for shadows)."""
    zmap = np.full(top.shape, float(tt.z.min()) if len(tt.z) else 0.0)
    hit = top >= 0
    if hit.any():
        rows, cols = np.nonzero(hit)
        coef = plane_coefficients(np.concatenate([tt.uv, tt.z[..., None]], axis=2))[top[hit]]
        zmap[hit] = coef[:, 0] * (cols + 0.5) + coef[:, 1] * (rows + 0.5) + coef[:, 2]
    return zmap


def write_tile(tile: TileGrid, img: np.ndarray, out_dir: Path, fmt: str = "jpg") -> Path:
    """Write the image, its world file and (CRS known) its .prj, each atomically."""
    from PIL import Image

    ext = {"png": ".png", "jpg": ".jpg", "jpeg": ".jpg"}[fmt]
    path = out_dir / f"{tile.name}{ext}"
    with atomic_output(path, "wb") as fh:
        if ext == ".png":
            Image.fromarray(img).save(fh, format="PNG", compress_level=1)
        else:
            Image.fromarray(img).save(fh, format="JPEG", quality=92)
    with atomic_output(path.with_suffix(".pgw" if ext == ".png" else ".jgw")) as fh:
        fh.write(world_file_text(tile.affine()))
    written = [path, path.with_suffix(".pgw" if ext == ".png" else ".jgw")]
    crs = parse_crs(tile.epsg)
    if crs is not None:
        with atomic_output(path.with_suffix(".prj")) as fh:
            fh.write(crs.to_wkt())
        written.append(path.with_suffix(".prj"))
    for p in written:  # temporary files are created private; tiles are meant to be shared
        os.chmod(p, 0o644)
    return path


def plan_scenes(scenes: Sequence[Scene], gsd: float, summary: RenderSummary, family: str,
                seed: int) -> dict[str, tuple[TileGrid, list[TileTriangles]]]:
    """Triangles of every scene per output tile. Mesh-code tiles are shared by all scenes in
    Japan (each reprojected to lat/lon), so a PLATEAU file in one plane-rectangular CRS and a
    CityJSON file in another meet on one tile instead of overwriting each other."""
    parts: dict[str, tuple[TileGrid, list[TileTriangles]]] = {}
    for scene in scenes:
        tris, normals, owner = scene.arrays()
        summary.triangles += len(tris)
        if not len(tris):
            continue
        base = building_colours(scene.ids, family, seed)[owner]
        for tile, sel, xy in plan_tiles(tris, scene.epsg, gsd):
            entry = parts.setdefault(tile.name, (tile, []))
            entry[1].append(TileTriangles(tile.uv(xy[..., 0], xy[..., 1]), tris[sel, :, 2],
                                          normals[sel], base[sel], owner[sel]))
    return parts


def render_ortho(inputs: Sequence[str | Path], out_dir: str | Path, gsd: float = 0.25,
                 fmt: str = "jpg", seed: int = 0, progress: bool = False,
                 style: str | Style = "default") -> RenderSummary:
    """Render stand-in orthophoto tiles of every building in ``inputs`` into ``out_dir``.

    ``style``: a :class:`Style`, or a family name (``default``, ``train``: a style drawn per
    tile from the seed and the tile's name, ``unseen``).
    """
    if not gsd > 0:
        raise InputError(f"--gsd must be positive, not {gsd}")
    if (1000.0 / gsd) ** 2 > MAX_TILE_PIXELS:
        raise InputError(f"--gsd {gsd} makes tiles of over {MAX_TILE_PIXELS / 1e6:.0f} "
                         f"megapixels; use {1000 / MAX_TILE_PIXELS ** 0.5:.2f} m or more")
    if fmt not in ("png", "jpg", "jpeg"):
        raise InputError(f"unknown image format {fmt!r} (png or jpg)")
    t0 = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = RenderSummary()
    scenes = collect_scenes(inputs, progress)
    for scene in scenes:
        summary.buildings += scene.buildings
        summary.no_geometry += scene.no_geometry
        summary.failed += scene.failed
    family = style.family if isinstance(style, Style) else style
    if family not in FAMILIES:
        raise InputError(f"unknown style {family!r} (choose {', '.join(FAMILIES)})")
    for _name, (tile, chunks) in sorted(plan_scenes(scenes, gsd, summary, family, seed).items()):
        tile_style = style if isinstance(style, Style) else random_style(
            np.random.default_rng([seed, zlib.crc32(tile.name.encode())]), family)
        img = render_tile(tile, TileTriangles.join(chunks), seed, tile_style, gsd)
        summary.tiles.append(write_tile(tile, img, out, fmt))
        summary.pixels += tile.width * tile.height
    summary.seconds = time.perf_counter() - t0
    return summary


__all__ = [
    "GREENNESS_THRESHOLD",
    "RenderSummary",
    "TileGrid",
    "ground_texture",
    "plan_tiles",
    "render_ortho",
    "render_tile",
    "shade",
    "sun_vector",
]
