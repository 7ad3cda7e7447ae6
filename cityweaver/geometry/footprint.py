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
from shapely.geometry.base import BaseGeometry

from cityweaver.geometry.mesh import SNAP_TOLERANCE, BuildingMesh
from cityweaver.geometry.surfaces import SURFACE_GROUND

MIN_PROJECTED_AREA = 1e-8  # m²: projected triangles smaller than this are vertical, skipped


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


def ground_polygons(mesh: BuildingMesh) -> list[BaseGeometry]:
    """The ground surfaces' rings projected on xy, one shapely polygon each (made valid)."""
    ss = mesh.surfaces
    ground = np.flatnonzero(mesh.poly_type == SURFACE_GROUND)
    if len(ground) == 0 or len(ss.ring_len) == 0:
        return []
    start = ss.ring_start
    xy = mesh.vertices[:, :2]
    sel = np.flatnonzero(np.isin(ss.ring_poly, ground))
    polys: dict[int, list[np.ndarray]] = {}
    for r in sel.tolist():
        polys.setdefault(int(ss.ring_poly[r]), []).append(
            xy[ss.ring_verts[start[r]:start[r] + ss.ring_len[r]]])
    out = [shapely.Polygon(rings[0], rings[1:]) for rings in polys.values()]
    valid = shapely.is_valid(out)
    return [p if ok else shapely.make_valid(p) for p, ok in zip(out, valid)]


def footprint(mesh: BuildingMesh, grid: float = SNAP_TOLERANCE) -> BaseGeometry:
    """The xy footprint: ground surfaces, else the outline of the whole horizontal projection."""
    parts = [p for p in ground_polygons(mesh) if p.area > 0]
    fp = None
    if len(parts) == 1:
        fp = parts[0]
    elif parts:
        fp = shapely.union_all(parts, grid_size=grid)
    if fp is None or fp.is_empty:
        fp = projected_union(mesh.vertices, mesh.faces, grid)
        if not fp.is_empty:  # the outline: holes of a projection are courtyards, keep them
            fp = shapely.make_valid(fp)
    return fp
