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


def clean_footprint(footprint: Polygon | MultiPolygon, tol: float = 0.01, inward: bool = True
                    ) -> Polygon:
    """A valid, counter-clockwise polygon without collinear/duplicate corners (within ``tol``),
    inside the given one (:func:`simplify_inward`). ``inward=False`` simplifies to either side
    (shapely's Douglas-Peucker), for the triangle-token model, whose quantised prompt moves
    corners to either side anyway.

    A MultiPolygon keeps its largest part (one solid per building); a self-intersecting
    polygon is an error, not silently repaired, because its "area" is ambiguous.
    """
    if footprint is None or footprint.is_empty:
        raise FootprintError("empty footprint")
    if isinstance(footprint, MultiPolygon):
        footprint = max(footprint.geoms, key=lambda g: g.area)
    if not footprint.is_valid:
        raise FootprintError("footprint is not a valid polygon (self-intersection?)")
    footprint = _drop_bad_holes(orient(footprint, sign=1.0))
    poly = simplify_inward(footprint, tol) if inward else _simplify_any_side(footprint, tol)
    if poly is None or not poly.is_valid:
        raise FootprintError(f"footprint cannot be cleaned into a simple polygon "
                             f"({footprint.area:.2f} m²)")
    if poly.area < MIN_AREA:
        raise FootprintError(f"footprint too small ({footprint.area:.2f} m²)")
    if 2 * poly.area / poly.length < MIN_EDGE:  # mean width: a sliver, not a building
        raise FootprintError(f"footprint is a sliver ({2 * poly.area / poly.length * 100:.1f} "
                             f"cm wide on average)")
    return poly


def _simplify_any_side(footprint: Polygon, tol: float) -> Polygon | None:
    """Douglas-Peucker within ``tol`` after dropping corners closer than MIN_EDGE."""
    # corners closer than MIN_EDGE would make slivers the millimetre grid cannot keep apart
    short = shapely.remove_repeated_points(footprint, MIN_EDGE)
    poly = orient(short.simplify(tol, preserve_topology=True), sign=1.0)
    if isinstance(poly, Polygon) and not poly.is_valid:
        # dropping a short edge pinched a narrow part: keep the footprint's own corners
        poly = orient(footprint.simplify(tol, preserve_topology=True), sign=1.0)
    return poly if isinstance(poly, Polygon) and not poly.is_empty else None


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




def simplify_inward(poly: Polygon, tol: float, min_edge: float = MIN_EDGE) -> Polygon | None:
    """``poly`` (exterior counter-clockwise, holes clockwise) without the corners that lie
    within ``tol`` of the chord of the corners kept around them, and without edges shorter
    than ``min_edge``, removing only corners whose removal cuts area off: the result lies
    inside ``poly``.

    Why not shapely's simplify: Douglas-Peucker moves an edge to either side, and two
    BuildingParts sharing a wall then overlap by millimetres in the generated solids
    (val3dity 601) where their input did not. Corners on a straight line (within 1e-9 m) go
    whatever side they bend to; a short edge between two reflex corners (a slot narrower than
    ``min_edge``) stays. None where a ring collapses to fewer than three corners.
    """
    rings = [np.asarray(poly.exterior.coords)[:-1]] + [np.asarray(r.coords)[:-1]
                                                       for r in poly.interiors]
    every = np.concatenate(rings)
    kept = [_simplify_ring(r, tol, min_edge, every) for r in rings]
    if len(kept[0]) < 3:
        return None
    holes = [h for h in kept[1:] if len(h) >= 3 and Polygon(h).area >= MIN_HOLE]
    return Polygon(kept[0], holes)


def _simplify_ring(ring: np.ndarray, tol: float, min_edge: float, others: np.ndarray
                   ) -> np.ndarray:
    """One ring of :func:`simplify_inward`: the cheapest allowed removal first, repeated
    (only the two neighbours' costs change with each removal)."""
    keep = list(range(len(ring)))

    def cost(k: int) -> float:
        n = len(keep)
        return _removal_cost(ring, keep[k - 1], keep[k], keep[(k + 1) % n], tol, min_edge,
                             others)

    costs = [cost(k) for k in range(len(keep))]
    while len(keep) > 3:
        best = int(np.argmin(costs))
        if not np.isfinite(costs[best]):
            break
        del keep[best], costs[best]
        n = len(keep)
        for k in ((best - 1) % n, best % n):
            costs[k] = cost(k)
    return ring[keep]


def _removal_cost(ring: np.ndarray, u: int, v: int, w: int, tol: float, min_edge: float,
                  others: np.ndarray) -> float:
    """How far corner ``v`` (between kept corners ``u`` and ``w``) strays from the chord u-w,
    over every original corner it stands for (0 where ``v`` is on the chord itself); inf where
    removing it is not allowed."""
    a, b, c = ring[u], ring[v], ring[w]
    turn = (b[0] - a[0]) * (c[1] - b[1]) - (b[1] - a[1]) * (c[0] - b[0])
    chord = c - a
    length = float(np.hypot(*chord))
    if length < 1e-12:
        return 0.0  # a spike back onto itself: nothing lost either way
    if abs(turn) / length <= 1e-9:
        return 0.0  # on the line through its neighbours: the outline does not change
    if turn < 0:
        return np.inf  # a reflex corner: removing it would add area outside the input
    pts = ring[_between(u, w, len(ring))]
    worst = float(np.max(np.abs(chord[0] * (pts[:, 1] - a[1])
                                - chord[1] * (pts[:, 0] - a[0]))) / length)
    short = min(np.hypot(*(b - a)), np.hypot(*(c - b))) < min_edge
    if worst > tol and not short:
        return np.inf
    if _corners_in_triangle(a, b, c, others):
        return np.inf  # the new edge would cross another part of the outline
    return worst


def _between(u: int, w: int, n: int) -> np.ndarray:
    """Original corner indices strictly between ``u`` and ``w``, going forward round a ring."""
    return np.arange(u + 1, u + (w - u) % n) % n


def _corners_in_triangle(a: np.ndarray, b: np.ndarray, c: np.ndarray, pts: np.ndarray
                         ) -> bool:
    """Whether any point lies strictly inside triangle a, b, c (counter-clockwise)."""
    def side(p: np.ndarray, q: np.ndarray) -> np.ndarray:
        return (q[0] - p[0]) * (pts[:, 1] - p[1]) - (q[1] - p[1]) * (pts[:, 0] - p[0])
    eps = 1e-12
    inside = (side(a, b) > eps) & (side(b, c) > eps) & (side(c, a) > eps)
    return bool(inside.any())
