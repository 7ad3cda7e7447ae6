"""A building's footprint as a shapely polygon.

The footprint is the union of the ground surfaces projected on the xy plane, built from their
rings (exterior and holes: a handful of polygons per building, so it is cheap); a mesh without
ground faces (a roof-only MultiSurface, a generated mesh missing its floor) uses the outline of
the horizontal projection of all its triangles instead, unioned (vectorised shapely 2) on a grid
of the snap tolerance so shared edges fuse without slivers.
"""

from __future__ import annotations

import numpy as np
import shapely
from shapely.geometry import MultiPolygon, Polygon
from shapely.geometry.base import BaseGeometry
from shapely.geometry.polygon import orient

from cityweaver.geometry.mesh import SNAP_TOLERANCE, BuildingMesh
from cityweaver.geometry.surfaces import SURFACE_GROUND

MIN_PROJECTED_AREA = 1e-8  # m²: projected triangles smaller than this are vertical, skipped
MIN_EDGE = 0.05  # metres: shorter footprint edges are dropped
MIN_AREA = 0.05  # square metres: smaller footprints (slivers) get no solid
MIN_HOLE = 1.0  # square metres: smaller courtyards are dropped


def projected_union(vertices: np.ndarray, faces: np.ndarray, grid: float = SNAP_TOLERANCE
                    ) -> BaseGeometry:
    """Union of the triangles' xy projections (vertical triangles skipped)."""
    if len(faces) == 0:
        return shapely.Polygon()
    xy = vertices[faces][:, :, :2]
    d1, d2 = xy[:, 1] - xy[:, 0], xy[:, 2] - xy[:, 0]
    area = 0.5 * np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])
    xy = xy[area > MIN_PROJECTED_AREA]
    if len(xy) == 0:
        return shapely.Polygon()
    origin = xy.reshape(-1, 2).min(axis=0)
    rings = np.concatenate([xy, xy[:, :1]], axis=1) - origin
    polys = shapely.polygons(rings)
    merged = shapely.union_all(polys, grid_size=grid)
    return shapely.affinity.translate(merged, xoff=origin[0], yoff=origin[1])


def ground_polygons(meshes: list[BuildingMesh]) -> tuple[np.ndarray, np.ndarray]:
    """The ground surfaces' rings projected on xy, one shapely polygon each (made valid), of
    every mesh at once: (polygons, index of the mesh each belongs to), in polygon order."""
    sss = [m.surfaces for m in meshes]
    nr = np.array([len(s.ring_len) for s in sss])
    if nr.sum() == 0:
        return np.zeros(0, object), np.zeros(0, np.int64)
    v_off = np.cumsum([0] + [len(m.vertices) for m in meshes])[:-1]
    p_off = np.cumsum([0] + [len(m.poly_type) for m in meshes])[:-1]
    ring_poly = np.concatenate([s.ring_poly + o for s, o in zip(sss, p_off, strict=True)])
    ring_len = np.concatenate([s.ring_len for s in sss])
    ground = np.concatenate([m.poly_type for m in meshes]) == SURFACE_GROUND
    sel = ground[ring_poly]
    if not sel.any():
        return np.zeros(0, object), np.zeros(0, np.int64)
    rv = np.concatenate([s.ring_verts + o for s, o in zip(sss, v_off, strict=True)])
    xy = np.concatenate([m.vertices[:, :2] for m in meshes])[rv[np.repeat(sel, ring_len)]]
    ring_id = np.repeat(np.arange(sel.sum()), ring_len[sel])
    polys, poly_of_ring = np.unique(ring_poly[sel], return_inverse=True)
    out = shapely.polygons(shapely.linearrings(xy, indices=ring_id), indices=poly_of_ring)
    valid = shapely.is_valid(out)
    if not valid.all():
        out[~valid] = shapely.make_valid(out[~valid])
    mesh_of_poly = np.searchsorted(p_off, polys, side="right") - 1
    return out, mesh_of_poly


def footprint(mesh: BuildingMesh, grid: float = SNAP_TOLERANCE) -> BaseGeometry:
    """The xy footprint: ground surfaces, else the outline of the whole horizontal projection."""
    return footprints([mesh], grid)[0]


def footprints(meshes: list[BuildingMesh], grid: float = SNAP_TOLERANCE) -> list[BaseGeometry]:
    """:func:`footprint` of many meshes; the ground polygons of all are made in one batch
    (building shapely polygons one by one was most of the cost of a footprint)."""
    polys, mesh_of = ground_polygons(meshes)
    keep = shapely.area(polys) > 0 if len(polys) else np.zeros(0, bool)
    polys, mesh_of = polys[keep], mesh_of[keep]
    bounds = np.searchsorted(mesh_of, np.arange(len(meshes) + 1))
    out = []
    for k, mesh in enumerate(meshes):
        parts = polys[bounds[k]:bounds[k + 1]]
        fp = None
        if len(parts) == 1:
            fp = parts[0]
        elif len(parts):
            fp = shapely.union_all(list(parts), grid_size=grid)
        if fp is None or fp.is_empty:
            fp = projected_union(mesh.vertices, mesh.faces, grid)
            if not fp.is_empty:  # the outline: holes of a projection are courtyards, keep them
                fp = shapely.make_valid(fp)
        out.append(fp)
    return out

class FootprintError(ValueError):
    """A footprint no solid can be built on (empty, self-intersecting, zero height...)."""


def clean_footprint(footprint: Polygon | MultiPolygon, tol: float = 0.01) -> Polygon:
    """A valid, counter-clockwise polygon without collinear/duplicate corners (within ``tol``).

    A MultiPolygon keeps its largest part (one solid per building); a self-intersecting
    polygon is an error, not silently repaired, because its "area" is ambiguous.
    """
    if footprint is None or footprint.is_empty:
        raise FootprintError("empty footprint")
    if isinstance(footprint, MultiPolygon):
        footprint = max(footprint.geoms, key=lambda g: g.area)
    if not footprint.is_valid:
        raise FootprintError("footprint is not a valid polygon (self-intersection?)")
    footprint = _drop_bad_holes(footprint)
    # corners closer than MIN_EDGE would make slivers the millimetre grid cannot keep apart
    short = shapely.remove_repeated_points(footprint, MIN_EDGE)
    poly = orient(short.simplify(tol, preserve_topology=True), sign=1.0)
    if isinstance(poly, Polygon) and not poly.is_valid:
        # dropping a short edge pinched a narrow part: keep the footprint's own corners
        poly = orient(footprint.simplify(tol, preserve_topology=True), sign=1.0)
    if not isinstance(poly, Polygon) or poly.is_empty or not poly.is_valid:
        raise FootprintError(f"footprint cannot be cleaned into a simple polygon "
                             f"({footprint.area:.2f} m²)")
    if poly.area < MIN_AREA:
        raise FootprintError(f"footprint too small ({footprint.area:.2f} m²)")
    return poly


def _drop_bad_holes(poly: Polygon) -> Polygon:
    """Without courtyards under MIN_HOLE m² or touching the outline or each other.

    Such holes are digitising artefacts, and one touching the outline at a point would make
    the solid non-manifold there (val3dity 303) although the polygon itself is valid.
    """
    if not poly.interiors:
        return poly
    outer = shapely.LinearRing(poly.exterior.coords)
    keep: list[shapely.LinearRing] = []
    for ring in poly.interiors:
        r = shapely.LinearRing(ring.coords)
        if (Polygon(r).area < MIN_HOLE or r.distance(outer) < MIN_EDGE
                or any(r.distance(k) < MIN_EDGE for k in keep)):
            continue
        keep.append(r)
    return Polygon(poly.exterior.coords, [k.coords for k in keep])


