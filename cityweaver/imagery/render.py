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
from cityweaver.imagery.tiles import MESH_CRS, parse_crs, world_file_text
from cityweaver.io.atomic import atomic_output
from cityweaver.io.files import expand_inputs
from cityweaver.io.inputs import open_buildings

SUN_AZIMUTH_DEG = 135.0  # from north, clockwise: the sun in the south-east (a morning flight)
SUN_ELEVATION_DEG = 45.0
AMBIENT = 0.35
ROOF_PALETTE = np.array([[150, 150, 150], [118, 118, 124], [86, 86, 92], [160, 92, 72],
                         [96, 106, 132], [176, 166, 146]], dtype=np.float32)
GROUND_RGB = np.array([100, 118, 86], dtype=np.float32)
GREENNESS_THRESHOLD = 11.0  # ground is above, every (noisy) roof below
GRID_TILE_M = 1000.0
MIN_ABS_NZ = 0.02  # faces steeper than this are walls: invisible from straight above
CHUNK = 1 << 22  # candidate pixels per rasterisation step (bounds memory)
MAX_TILE_PIXELS = 250e6  # ~1 km tiles: --gsd below ~0.06 m would not fit in memory


@dataclass
class Scene:
    """Visible (non-vertical, non-ground) triangles of many buildings, with their colours."""

    epsg: int | None
    tris: list[np.ndarray] = field(default_factory=list)  # (k, 3, 3) in the source CRS
    rgb: list[np.ndarray] = field(default_factory=list)  # (k, 3) float32
    buildings: int = 0
    no_geometry: int = 0
    failed: list[str] = field(default_factory=list)

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        if not self.tris:
            return np.zeros((0, 3, 3)), np.zeros((0, 3), np.float32)
        return np.concatenate(self.tris), np.concatenate(self.rgb)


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
    az, el = math.radians(SUN_AZIMUTH_DEG), math.radians(SUN_ELEVATION_DEG)
    return np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])


def _metric(tris: np.ndarray, geographic: bool) -> np.ndarray:
    """Triangles in (locally) metric units, so normals mean something in a lat/lon CRS."""
    if not geographic:
        return tris
    lat0 = math.radians(float(np.mean(tris[..., 1])))
    scale = np.array([111_320.0 * math.cos(lat0), 110_574.0, 1.0])
    return (tris - tris.reshape(-1, 3)[0]) * scale


def shade(tris: np.ndarray, building_id: str, geographic: bool = False
          ) -> tuple[np.ndarray, np.ndarray]:
    """(visible mask, colour (k, 3)) of a building's triangles under the fixed sun."""
    m = _metric(tris, geographic)
    n = np.cross(m[:, 1] - m[:, 0], m[:, 2] - m[:, 0])
    length = np.linalg.norm(n, axis=1)
    n = n / np.where(length > 0, length, 1.0)[:, None]
    n *= np.where(n[:, 2] < 0, -1.0, 1.0)[:, None]  # seen from above: the upper side
    visible = (length > 0) & (n[:, 2] > MIN_ABS_NZ)
    light = AMBIENT + (1 - AMBIENT) * np.clip(n @ sun_vector(), 0, 1)
    h = zlib.crc32(building_id.encode("utf-8"))
    base = ROOF_PALETTE[h % len(ROOF_PALETTE)] * (0.92 + 0.16 * ((h >> 8) % 101) / 100)
    return visible, (light[:, None] * base[None, :]).astype(np.float32)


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
        visible, rgb = shade(tris, feature.id, is_geographic(stream.epsg))
        scene.tris.append(tris[visible])
        scene.rgb.append(rgb[visible])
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
def zbuffer(uv: np.ndarray, z: np.ndarray, height: int, width: int,
            chunk: int = CHUNK) -> np.ndarray:
    """Index of the highest triangle covering each pixel centre, -1 where none (h, w) int32.

    ``uv`` (k, 3, 2) continuous pixel coordinates, ``z`` (k, 3) heights. Candidate pixels of
    each triangle's bounding box are enumerated in chunks, tested with barycentric
    coordinates, and reduced to the maximum height per pixel.
    """
    best_z = np.full(height * width, -np.inf, dtype=np.float64)
    best_t = np.full(height * width, -1, dtype=np.int32)
    if not len(uv):
        return best_t.reshape(height, width)
    u, v = uv[..., 0], uv[..., 1]
    i0 = np.clip(np.ceil(u.min(1) - 0.5), 0, width).astype(np.int64)
    i1 = np.clip(np.floor(u.max(1) - 0.5), -1, width - 1).astype(np.int64)
    j0 = np.clip(np.ceil(v.min(1) - 0.5), 0, height).astype(np.int64)
    j1 = np.clip(np.floor(v.max(1) - 0.5), -1, height - 1).astype(np.int64)
    ni, nj = i1 - i0 + 1, j1 - j0 + 1
    area2 = (u[:, 1] - u[:, 0]) * (v[:, 2] - v[:, 0]) - (u[:, 2] - u[:, 0]) * (v[:, 1] - v[:, 0])
    count = np.where((ni > 0) & (nj > 0) & (np.abs(area2) > 1e-12), ni * nj, 0)
    bounds = _chunks(count, chunk)
    for a, b in bounds:
        _raster_chunk(a, b, count, i0, j0, ni, uv, z, area2, width, best_z, best_t)
    return best_t.reshape(height, width)


def _chunks(count: np.ndarray, chunk: int) -> list[tuple[int, int]]:
    cum = np.cumsum(count)
    out, a = [], 0
    while a < len(count):
        base = cum[a - 1] if a else 0
        b = int(np.searchsorted(cum, base + chunk, side="right"))
        b = max(b, a + 1)
        out.append((a, b))
        a = b
    return out


def _raster_chunk(a: int, b: int, count: np.ndarray, i0: np.ndarray, j0: np.ndarray,
                  ni: np.ndarray, uv: np.ndarray, z: np.ndarray, area2: np.ndarray,
                  width: int, best_z: np.ndarray, best_t: np.ndarray) -> None:
    n = count[a:b]
    total = int(n.sum())
    if total == 0:
        return
    t = np.repeat(np.arange(a, b), n)
    start = np.cumsum(n) - n
    r = np.arange(total) - np.repeat(start, n)
    px = i0[t] + r % ni[t]
    py = j0[t] + r // ni[t]
    cx, cy = px + 0.5, py + 0.5
    u, v = uv[t, :, 0], uv[t, :, 1]
    w1 = ((cx - u[:, 0]) * (v[:, 2] - v[:, 0]) - (u[:, 2] - u[:, 0]) * (cy - v[:, 0])) / area2[t]
    w2 = ((u[:, 1] - u[:, 0]) * (cy - v[:, 0]) - (cx - u[:, 0]) * (v[:, 1] - v[:, 0])) / area2[t]
    w0 = 1.0 - w1 - w2
    eps = -1e-9
    inside = (w0 >= eps) & (w1 >= eps) & (w2 >= eps)
    t, px, py = t[inside], px[inside], py[inside]
    zt = z[t]
    zz = w0[inside] * zt[:, 0] + w1[inside] * zt[:, 1] + w2[inside] * zt[:, 2]
    pid = py * width + px
    order = np.lexsort((zz, pid))
    ps = pid[order]
    last = np.ones(len(ps), dtype=bool)
    last[:-1] = ps[1:] != ps[:-1]
    sel = order[last]
    p, zs = pid[sel], zz[sel]
    better = zs > best_z[p]
    best_z[p[better]] = zs[better]
    best_t[p[better]] = t[sel][better]


def ground_texture(height: int, width: int, rng: np.random.Generator) -> np.ndarray:
    """A muted green-grey ground with low-frequency variation, (h, w, 3) float32."""
    from PIL import Image

    coarse = rng.normal(0.0, 1.0, (height // 48 + 2, width // 48 + 2)).astype(np.float32)
    low = np.asarray(Image.fromarray(coarse, mode="F").resize((width, height),
                                                               Image.Resampling.BILINEAR))
    return GROUND_RGB[None, None, :] + 7.0 * low[:, :, None]


def render_tile(tile: TileGrid, uv: np.ndarray, z: np.ndarray, rgb: np.ndarray,
                seed: int = 0) -> np.ndarray:
    """The tile's image (h, w, 3) uint8: shaded roofs over the ground, with mild noise."""
    rng = np.random.default_rng([seed, zlib.crc32(tile.name.encode())])
    top = zbuffer(uv, z, tile.height, tile.width)
    img = ground_texture(tile.height, tile.width, rng)
    hit = top >= 0
    img[hit] = rgb[top[hit]]
    img += rng.integers(-5, 6, size=img.shape, dtype=np.int16)
    return np.clip(img, 0, 255).astype(np.uint8)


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


def plan_scenes(scenes: Sequence[Scene], gsd: float, summary: RenderSummary
                ) -> dict[str, tuple[TileGrid, list[tuple[np.ndarray, ...]]]]:
    """Triangles of every scene per output tile. Mesh-code tiles are shared by all scenes in
    Japan (each reprojected to lat/lon), so a PLATEAU file in one plane-rectangular CRS and a
    CityJSON file in another meet on one tile instead of overwriting each other."""
    parts: dict[str, tuple[TileGrid, list[tuple[np.ndarray, ...]]]] = {}
    for scene in scenes:
        tris, rgb = scene.arrays()
        summary.triangles += len(tris)
        if not len(tris):
            continue
        for tile, sel, xy in plan_tiles(tris, scene.epsg, gsd):
            entry = parts.setdefault(tile.name, (tile, []))
            entry[1].append((tile.uv(xy[..., 0], xy[..., 1]), tris[sel, :, 2], rgb[sel]))
    return parts


def render_ortho(inputs: Sequence[str | Path], out_dir: str | Path, gsd: float = 0.25,
                 fmt: str = "jpg", seed: int = 0, progress: bool = False) -> RenderSummary:
    """Render stand-in orthophoto tiles of every building in ``inputs`` into ``out_dir``."""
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
    for _name, (tile, chunks) in sorted(plan_scenes(scenes, gsd, summary).items()):
        uv, z, rgb = (np.concatenate(a) for a in zip(*chunks, strict=True))
        img = render_tile(tile, uv, z, rgb, seed)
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
    "zbuffer",
]
