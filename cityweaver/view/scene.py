"""Buildings as a few large triangle meshes: what the page uploads to the GPU.

One draw call per building would make 10,000 buildings stutter, so buildings are merged into
chunks of at most 65,535 vertices (16-bit indices), the buildings of a chunk spatially near
each other so that a click's ray tests only the chunks whose bounds it meets. Each building's
vertices and triangles are contiguous in its chunk: the page colours a building by filling its
vertex range, and maps a picked triangle back to its building by a binary search over the
buildings' first vertices.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cityweaver.evaluate.matching import prefer_generated
from cityweaver.geo.crs import is_geographic
from cityweaver.geometry.mesh import feature_geometries
from cityweaver.geometry.surfaces import flatten_geometries
from cityweaver.geometry.triangulate import triangulate_rings
from cityweaver.io.features import Feature

CHUNK_VERTICES = 65535
SPATIAL_CELL = 200.0  # metres: buildings are ordered cell by cell before they are chunked


@dataclass
class BuildingGeometry:
    """One building's triangles in real coordinates and a point on its roof."""

    id: str
    vertices: np.ndarray  # (n, 3) float64
    faces: np.ndarray     # (m, 3) int64
    anchor: np.ndarray    # (3,) the centroid of its most upward-facing (largest in plan) triangle


@dataclass
class Chunk:
    """Buildings ``b0:b1`` of the layer (in layer order) merged into one mesh."""

    b0: int
    b1: int
    positions: np.ndarray  # (v, 3) float32, relative to the scene origin
    indices: np.ndarray    # (t * 3,) uint16 or uint32, into this chunk's positions
    first_vertex: np.ndarray  # (b1 - b0,) uint32: each building's first vertex in the chunk
    first_index: np.ndarray   # (b1 - b0 + 1,) uint32: each building's first index entry


@dataclass
class Layer:
    """The buildings of one input set (generated, or the ground truth), ready to pack."""

    name: str
    buildings: list[BuildingGeometry]
    chunks: list[Chunk] = field(default_factory=list)

    @property
    def n_triangles(self) -> int:
        return sum(len(b.faces) for b in self.buildings)


def building_geometry(feature: Feature, min_lod: float = 1) -> BuildingGeometry | None:
    """One building's triangles (:func:`triangulate_features` of one)."""
    return triangulate_features([feature], min_lod)[0]


def triangulate_features(features: list[Feature], min_lod: float = 1
                         ) -> list[BuildingGeometry | None]:
    """Each building's generated ``lod "2.0"`` solid where it has one (``generate`` keeps
    the input's LoD2 "2" beside it, numerically the same LoD), else its highest-LoD (≥
    ``min_lod``) surfaces, as triangles, parts included; None for a building with no surface
    geometry to show (a LoD0 footprint only).

    All buildings' polygons are triangulated in one batch (one call per building costs five
    times as much on a city), without the validator's snapping: what is drawn is the
    geometry as it is, zero-area triangles dropped.
    """
    geoms: list[dict] = []
    owner: list[int] = []
    for i, f in enumerate(features):
        g = prefer_generated(f)
        for oid, gi in feature_geometries(g, min_lod):
            geoms.append(g.city_objects[oid]["geometry"][gi])
            owner.append(i)
    out: list[BuildingGeometry | None] = [None] * len(features)
    if not geoms:
        return out
    ss = flatten_geometries(geoms)
    voff = np.cumsum([0, *(len(f.vertices) for f in features)])
    points = np.concatenate([np.asarray(f.vertices, np.float64).reshape(-1, 3)
                             for f in features])
    poly_owner = np.asarray(owner, np.int64)[ss.poly_geom]
    ring_off = voff[poly_owner[ss.ring_poly]]
    ring_verts = ss.ring_verts + np.repeat(ring_off, ss.ring_len)
    faces, fpoly = triangulate_rings(points, ring_verts, ss.ring_len, ss.ring_poly, ss.n_polys)
    tri = points[faces]
    normal2 = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    keep = np.linalg.norm(normal2, axis=1) > 1e-12
    faces, face_owner, up = faces[keep], poly_owner[fpoly[keep]], np.abs(normal2[keep, 2])
    # by building, and within it the most upward-facing (largest projected) triangle first:
    # its centroid is the building's anchor, the point a scripted click aims at
    order = np.lexsort((-up, face_owner))
    faces, face_owner = faces[order], face_owner[order]
    bounds = np.searchsorted(face_owner, np.arange(len(features) + 1))
    for i, (a, b) in enumerate(zip(bounds[:-1], bounds[1:], strict=True)):
        if b > a:
            used, local = np.unique(faces[a:b], return_inverse=True)
            out[i] = BuildingGeometry(features[i].id, points[used], local.reshape(-1, 3),
                                      points[faces[a]].mean(axis=0))
    return out


def spatial_order(buildings: list[BuildingGeometry]) -> list[int]:
    """Building indices cell by cell (rows of :data:`SPATIAL_CELL` squares, alternating
    direction), so consecutive buildings, and therefore chunks, are near each other."""
    if not buildings:
        return []
    c = np.array([b.anchor[:2] for b in buildings])
    cell = np.floor((c - c.min(axis=0)) / SPATIAL_CELL).astype(np.int64)
    col = np.where(cell[:, 1] % 2 == 0, cell[:, 0], -cell[:, 0])  # boustrophedon
    return np.lexsort((c[:, 0], col, cell[:, 1])).tolist()


def make_chunks(buildings: list[BuildingGeometry], origin: np.ndarray,
                max_vertices: int = CHUNK_VERTICES) -> list[Chunk]:
    """Consecutive buildings merged into chunks of at most ``max_vertices`` vertices
    (a building above 65,535 is a chunk of its own with 32-bit indices)."""
    chunks: list[Chunk] = []
    start = 0
    while start < len(buildings):
        end, n = start, 0
        while end < len(buildings) and (end == start or n + len(buildings[end].vertices)
                                        <= max_vertices):
            n += len(buildings[end].vertices)
            end += 1
        chunks.append(_chunk(buildings, start, end, origin))
        start = end
    return chunks


def _chunk(buildings: list[BuildingGeometry], b0: int, b1: int, origin: np.ndarray) -> Chunk:
    part = buildings[b0:b1]
    sizes = np.array([len(b.vertices) for b in part], np.int64)
    first_vertex = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    positions = np.concatenate([b.vertices for b in part]) - origin
    indices = np.concatenate([b.faces.ravel() + off for b, off in zip(part, first_vertex,
                                                                       strict=True)])
    n_index = np.array([b.faces.size for b in part], np.int64)
    first_index = np.concatenate([[0], np.cumsum(n_index)])
    dtype = np.uint16 if len(positions) <= CHUNK_VERTICES else np.uint32
    return Chunk(b0, b1, positions.astype(np.float32), indices.astype(dtype),
                 first_vertex.astype(np.uint32), first_index.astype(np.uint32))


BATCH = 1024  # buildings triangulated at once


def metres_per_degree(lat: float) -> tuple[float, float]:
    """Metres per degree of longitude and of latitude at ``lat`` on the GRS80 / WGS84
    ellipsoid (the usual series, good to a centimetre per degree)."""
    p = math.radians(lat)
    return (111_412.84 * math.cos(p) - 93.5 * math.cos(3 * p),
            111_132.92 - 559.82 * math.cos(2 * p) + 1.175 * math.cos(4 * p))


def in_metres(stream: Any) -> Iterator[Feature]:
    """The stream's features with x/y in metres where its CRS is geographic (x = lon,
    y = lat, as the readers give them): a local equirectangular frame around the first
    vertex, exact enough to look at a city (0.1 % over 10 km); projected CRSs pass as they
    are. A page of degrees beside metres of height would be a needle forest."""
    ref: tuple[float, float] | None = None
    scale = (1.0, 1.0)
    for f in stream:
        if not is_geographic(stream.epsg) or len(f.vertices) == 0:
            yield f
            continue
        if ref is None:
            ref = (float(f.vertices[0, 0]), float(f.vertices[0, 1]))
            scale = metres_per_degree(ref[1])
        v = np.array(f.vertices, dtype=np.float64)
        v[:, 0] = (v[:, 0] - ref[0]) * scale[0]
        v[:, 1] = (v[:, 1] - ref[1]) * scale[1]
        yield Feature(f.id, f.city_objects, v)


def build_layer(name: str, features: Iterable[Feature], min_lod: float = 1
                ) -> tuple[Layer, list[Feature], int]:
    """The layer of every feature that has surfaces (spatially ordered), those features in
    the same order, and how many had nothing to show."""
    kept: list[tuple[BuildingGeometry, Feature]] = []
    skipped = 0
    for batch in _batches(features, BATCH):
        for g, f in zip(triangulate_features(batch, min_lod), batch, strict=True):
            if g is None:
                skipped += 1
            else:
                kept.append((g, f))
    order = spatial_order([g for g, _ in kept])
    kept = [kept[i] for i in order]
    return Layer(name, [g for g, _ in kept]), [f for _, f in kept], skipped


def _batches(items: Iterable[Feature], n: int) -> Iterable[list[Feature]]:
    batch: list[Feature] = []
    for item in items:
        batch.append(item)
        if len(batch) == n:
            yield batch
            batch = []
    if batch:
        yield batch


def scene_origin(layers: list[Layer]) -> np.ndarray:
    """The bbox centre of every building at ground level: float32 positions relative to it
    keep millimetres over tens of kilometres."""
    pts = np.concatenate([b.vertices for layer in layers for b in layer.buildings])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    return np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])


__all__ = ["CHUNK_VERTICES", "BuildingGeometry", "Chunk", "Layer", "build_layer",
           "building_geometry", "make_chunks", "scene_origin", "spatial_order",
           "in_metres", "triangulate_features"]
