"""A closed 2.5D solid from a planar partition of the footprint, one roof plane per cell.

Every LoD2 building without overhangs is this: its roof, seen from above, splits the footprint
into cells, each lying in one plane; walls stand vertically on the footprint's edges up to the
roof, and where two neighbouring cells are at different heights a vertical step wall closes the
gap between them. Building the solid from (cell polygon, plane) pairs therefore gives walls that
are vertical and exactly on the footprint, and a shell that is closed by construction.

Steps:

1. the cells are noded (shapely ``polygonize`` of all their boundaries, unless they are the
   faces of one arrangement already), so that neighbouring faces share every vertex;
2. nodes closer than ``NODE_MERGE`` are merged (a footprint corner wins, two corners never
   merge), so that no roof polygon gets an edge so short that the millimetre grid would swing
   its direction (needle triangles fail val3dity's 204); where that would fold a thin face,
   only nodes closer than ``XY_SNAP`` merge, so that no two vertices fall within the
   validators' 1 mm snap tolerance;
3. where two faces' heights swap order along their shared edge, the edge gets a node at the
   crossing;
4. heights of the faces meeting at a node within ``Z_SNAP`` of each other are made equal, so
   that a ridge is one shared edge, not a 2 mm step;
5. the faces of one plane are merged again (shared edges cancelled);
6. every noded edge gets the wall its two sides' heights call for: none where they agree, a quad
   or a triangle facing the lower side where they differ (outside the footprint is the ground);
   the floor is the outline of all faces at the ground; vertical wall sides pass through every
   height at which another face meets that node, so there is no T-junction.

All vertices come from one node set, so the shell is closed without any tolerance search.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass

import numpy as np
import shapely
from scipy.spatial import cKDTree
from shapely.geometry import Polygon
from shapely.geometry.polygon import orient

from cityweaver.geometry.shell import Shell
from cityweaver.geometry.surfaces import SURFACE_GROUND, SURFACE_ROOF, SURFACE_WALL
from cityweaver.geometry.triangulate import signed_area

GRID = 1e-3        # metres: vertices lie on the writer's millimetre grid
XY_SNAP = 2.5e-3   # metres: no two distinct nodes are closer (they would snap together)
NODE_MERGE = 0.05  # metres: nodes closer than this merge where no face folds
Z_SNAP = 5e-3      # metres: heights of two faces at one node closer than this are one height
MIN_FACE = 1e-4    # m²: faces smaller than this take the plane of their longest neighbour
MIN_RISE = 0.05    # metres: a roof is kept at least this far above the ground
AREA_TOL = 2e-3    # metres: the faces' area may differ from the footprint's by this times its
                   # perimeter (nodes on the millimetre grid); a collapsed face loses more

Plane = tuple[float, float, float]  # z = a·x + b·y + c
Rings = list[list[int]]             # node ids: the exterior counter-clockwise, holes clockwise


@dataclass(frozen=True)
class Cell:
    """One roof cell: its polygon (xy) and plane."""

    polygon: Polygon
    plane: Plane

    def z(self, xy: np.ndarray) -> np.ndarray:
        a, b, c = self.plane
        return np.asarray(a * xy[..., 0] + b * xy[..., 1] + c)


class PartitionError(ValueError):
    """The cells cannot be made into a valid solid (empty, folded, not one outline...)."""


def solid_from_cells(footprint: Polygon, ground_z: float, cells: list[Cell],
                     min_rise: float = MIN_RISE, noded: bool = False) -> Shell:
    """The closed shell of a 2.5D building: floor, outer and step walls, one roof per plane.

    ``noded``: the cells already tile the footprint with shared vertices (the faces of one
    arrangement, as :func:`cityweaver.geometry.roof_primitives.roof_cells` makes them);
    noding them again would cut slivers wherever a cell vertex lies on a footprint edge only
    to within floating-point error.
    """
    if not cells:
        raise PartitionError("no roof cells")
    if noded:
        faces = [c.polygon for c in cells]
        owner = _absorb_slivers(faces, list(range(len(cells))))
    else:
        faces, owner = _noded_faces(footprint, cells)
    xy, face_rings = _simple_node_faces(faces, footprint)
    xy = _split_crossings(face_rings, owner, cells, xy)
    z_of = _snap_heights(face_rings, owner, cells, xy, ground_z + min_rise)
    vert = _Vertices(xy)
    polys: list[tuple[Rings, int]] = []
    by_plane: dict[Plane, list[int]] = defaultdict(list)
    for k, o in enumerate(owner):  # faces in one plane merge, whichever cell they came from
        if face_rings[k]:
            by_plane[cells[o].plane].append(k)
    if not by_plane:
        raise PartitionError("every roof face collapsed")
    for ks in by_plane.values():
        merged = _merge([face_rings[k] for k in ks], xy)
        for rings in merged if merged is not None else [face_rings[k] for k in ks]:
            polys.append(([[vert(i, _z_in(z_of, i, ks)) for i in r] for r in rings],
                          SURFACE_ROOF))
    walls, border = _edges(face_rings, z_of, ground_z)
    loops = _loops(border)
    floor = None if loops is None else _as_polygons(loops, xy)
    if floor is None or len(floor) != 1:
        raise PartitionError("the outline of the roof faces is not one polygon")
    polys.append(([[vert(i, ground_z) for i in reversed(r)] for r in floor[0]], SURFACE_GROUND))
    for a, b, zl, zr in walls:  # after every roof vertex exists, so `between` sees them all
        ring = _wall(a, b, zl, zr, vert)
        if ring:
            polys.append(([ring], SURFACE_WALL))
    shell = Shell(np.asarray(vert.coords, dtype=np.float64))
    for rings, t in polys:
        shell.add(rings, t)
    return shell


# ----- faces and nodes ------------------------------------------------------------------
def _noded_faces(footprint: Polygon, cells: list[Cell]) -> tuple[list[Polygon], list[int]]:
    """Faces that tile the footprint with shared vertices, and the cell each belongs to."""
    lines = [footprint.boundary] + [c.polygon.boundary for c in cells]
    noded = shapely.union_all(lines, grid_size=1e-6)
    faces = [f for f in shapely.get_parts(shapely.polygonize([noded]))
             if footprint.contains(f.representative_point())]
    if not faces:
        raise PartitionError("no roof faces inside the footprint")
    polys = np.array([c.polygon for c in cells], dtype=object)
    shapely.prepare(polys)
    owner = []
    for f in faces:
        p = f.representative_point()
        hit = np.flatnonzero(shapely.intersects(polys, p))
        owner.append(int(hit[0]) if len(hit) else int(np.argmin(shapely.distance(polys, p))))
    return faces, _absorb_slivers(faces, owner)


def _absorb_slivers(faces: list[Polygon], owner: list[int]) -> list[int]:
    """Faces below MIN_FACE take the owner of the neighbour they share the longest edge with."""
    owner = list(owner)
    big = [j for j, g in enumerate(faces) if g.area >= MIN_FACE]
    for k, f in enumerate(faces):
        if f.area >= MIN_FACE or not big:
            continue
        shared = [f.boundary.intersection(faces[j].boundary).length for j in big]
        owner[k] = owner[big[int(np.argmax(shared))]]
    return owner


def _ring_xy(ring: shapely.LinearRing) -> np.ndarray:
    return np.asarray(ring.coords, dtype=np.float64)[:-1, :2]


def _clean(ring: list[int]) -> list[int]:
    """Without consecutive repeats and without spikes (a, b, a); [] if under 3 nodes remain."""
    out = list(ring)
    changed = True
    while changed and len(out) >= 3:
        changed = False
        out = [i for k, i in enumerate(out) if i != out[k - 1]]
        n = len(out)
        for k in range(n):
            if n >= 3 and out[k - 1] == out[(k + 1) % n]:
                out = [i for j, i in enumerate(out) if j not in (k, (k + 1) % n)]
                changed = True
                break
    return out if len(out) >= 3 else []


def _simple_node_faces(faces: list[Polygon], footprint: Polygon) -> tuple[np.ndarray, list[Rings]]:
    """Node the faces at NODE_MERGE, or at XY_SNAP where that folds a face, loses part of the
    footprint (a face thinner than NODE_MERGE collapsing along the outline) or reaches
    outside it (two outline nodes merged across a reflex corner: BuildingParts sharing a
    wall would overlap, 601)."""
    for merge in (NODE_MERGE, XY_SNAP):
        xy, face_rings = _node_faces(faces, footprint, merge)
        shapes = [Polygon(xy[r[0]], [xy[h] for h in r[1:]]) for r in face_rings if r]
        lost = abs(sum(p.area for p in shapes) - footprint.area)
        if all(p.is_valid for p in shapes) and lost <= AREA_TOL * footprint.length and (
                merge == XY_SNAP or _inside(shapes, footprint)):
            return xy, face_rings
    raise PartitionError("the roof faces do not tile the footprint as simple polygons")


def _inside(shapes: list[Polygon], footprint: Polygon) -> bool:
    """Whether the faces stay within the footprint (up to the millimetre grid's rounding)."""
    outside = shapely.union_all(shapes).difference(footprint.buffer(GRID))
    return bool(outside.area <= GRID * GRID)


def _node_faces(faces: list[Polygon], footprint: Polygon, merge: float
                ) -> tuple[np.ndarray, list[Rings]]:
    """Node coordinates (on the mm grid) and each face's rings as node ids."""
    rings_xy = [[_ring_xy(r) for r in [f.exterior, *f.interiors]]
                for f in (orient(f, 1.0) for f in faces)]
    pts = np.concatenate([r for rs in rings_xy for r in rs])
    corners = np.concatenate([_ring_xy(r) for r in [footprint.exterior, *footprint.interiors]])
    allp = np.round(np.concatenate([corners, pts]) / GRID) * GRID
    roots = _merged_roots(allp, len(corners), merge)
    uniq, node_of = np.unique(roots, return_inverse=True)
    xy = allp[uniq]
    out: list[Rings] = []
    k = len(corners)
    for rs in rings_xy:
        face: Rings = []
        for r in rs:
            ids = _clean([int(node_of[k + j]) for j in range(len(r))])
            k += len(r)
            if ids and abs(signed_area(xy[ids])) > 1e-9:
                face.append(ids)
        out.append(face if face and signed_area(xy[face[0]]) > 0 else [])
    return xy, out


def _merged_roots(pts: np.ndarray, n_corners: int, tol: float) -> np.ndarray:
    """Union-find over point pairs closer than ``tol``, closest first; a footprint corner
    (the first ``n_corners`` points) is the root where one is involved; two corners merge only
    when they are the same point within XY_SNAP."""
    pairs = cKDTree(pts).query_pairs(tol, output_type="ndarray")
    parent = np.arange(len(pts))
    if len(pairs):
        d = np.linalg.norm(pts[pairs[:, 0]] - pts[pairs[:, 1]], axis=1)
        pairs = pairs[np.argsort(d, kind="stable")]

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = int(parent[i])
        return i

    for a, b in pairs:
        ra, rb = find(int(a)), find(int(b))
        if ra == rb:
            continue
        if ra < n_corners and rb < n_corners:
            if np.linalg.norm(pts[ra] - pts[rb]) < XY_SNAP:
                parent[max(ra, rb)] = min(ra, rb)
            continue
        parent[max(ra, rb)] = min(ra, rb)
    return np.array([find(i) for i in range(len(pts))])


def _half_edges(face_rings: list[Rings]) -> dict[tuple[int, int], int]:
    half: dict[tuple[int, int], int] = {}
    for k, rings in enumerate(face_rings):
        for ring in rings:
            for j, a in enumerate(ring):
                half[(a, ring[(j + 1) % len(ring)])] = k
    return half


def _split_crossings(face_rings: list[Rings], owner: list[int], cells: list[Cell],
                     xy: np.ndarray) -> np.ndarray:
    """Give a node to every shared edge along which the two faces' heights swap order (after
    nodes moved), in both faces' rings; returns the grown node array."""
    half = _half_edges(face_rings)
    new_xy: list[np.ndarray] = []
    inserts: dict[tuple[int, int], int] = {}
    for (a, b), k in half.items():
        k2 = half.get((b, a))
        if k2 is None or (b, a) < (a, b):
            continue
        ca, cb = cells[owner[k]], cells[owner[k2]]
        da = float(ca.z(xy[a]) - cb.z(xy[a]))
        db = float(ca.z(xy[b]) - cb.z(xy[b]))
        if da * db < 0 and min(abs(da), abs(db)) > Z_SNAP:
            x = xy[a] + (xy[b] - xy[a]) * (da / (da - db))
            inserts[(a, b)] = inserts[(b, a)] = len(xy) + len(new_xy)
            new_xy.append(np.round(x / GRID) * GRID)
    if not inserts:
        return xy
    for rings in face_rings:
        for r, ring in enumerate(rings):
            out = []
            for j, a in enumerate(ring):
                out.append(a)
                node = inserts.get((a, ring[(j + 1) % len(ring)]))
                if node is not None:
                    out.append(node)
            rings[r] = out
    return np.concatenate([xy, np.asarray(new_xy)])


def _snap_heights(face_rings: list[Rings], owner: list[int], cells: list[Cell],
                  xy: np.ndarray, floor: float) -> dict[tuple[int, int], float]:
    """Height (on the mm grid) of each (node, face); equal where within Z_SNAP at a node."""
    z_of: dict[tuple[int, int], float] = {}
    at_node: dict[int, list[tuple[float, int]]] = defaultdict(list)
    for k, rings in enumerate(face_rings):
        cell = cells[owner[k]]
        for ring in rings:
            zs = np.maximum(cell.z(xy[ring]), floor)
            for i, z in zip(ring, zs, strict=True):
                at_node[i].append((float(z), k))
    for i, items in at_node.items():
        items.sort()
        group = [items[0]]
        for z, k in [*items[1:], (np.inf, -1)]:
            if z - group[0][0] > Z_SNAP:
                zm = round(float(np.mean([g[0] for g in group])) / GRID) * GRID
                for _, kk in group:
                    z_of[(i, kk)] = zm
                group = []
            group.append((z, k))
    return z_of


def _z_in(z_of: dict[tuple[int, int], float], node: int, faces: list[int]) -> float:
    for k in faces:
        z = z_of.get((node, k))
        if z is not None:
            return z
    raise PartitionError(f"node {node} has no height in its plane")


# ----- polygons -------------------------------------------------------------------------
def _loops(edges: list[tuple[int, int]]) -> list[list[int]] | None:
    """Directed edges chained into loops; None where a node starts two edges (ambiguous)."""
    nxt: dict[int, int] = {}
    for a, b in edges:
        if a in nxt:
            return None
        nxt[a] = b
    loops, seen = [], set()
    for a, _ in edges:
        if a in seen:
            continue
        loop = [a]
        seen.add(a)
        while nxt.get(loop[-1], a) != a:
            loop.append(nxt[loop[-1]])
            if loop[-1] in seen:
                return None
            seen.add(loop[-1])
        if nxt.get(loop[-1]) != a:
            return None
        loops.append(loop)
    return loops


def _as_polygons(loops: list[list[int]], xy: np.ndarray) -> list[Rings] | None:
    """Counter-clockwise loops are exteriors; each clockwise loop is a hole of the smallest
    exterior that contains it (None if none does)."""
    outer = [lp for lp in loops if signed_area(xy[lp]) > 0]
    holes = [lp for lp in loops if signed_area(xy[lp]) <= 0]
    polys: list[Rings] = [[lp] for lp in outer]
    shapes = [Polygon(xy[lp]) for lp in outer]
    for h in holes:
        probe = shapely.Point(*xy[h[0]])
        inside = [k for k, s in enumerate(shapes)
                  if s.buffer(XY_SNAP).contains(probe) and s.area > abs(signed_area(xy[h]))]
        if not inside:
            return None
        polys[min(inside, key=lambda j: shapes[j].area)].append(h)
    return polys


def _merge(face_list: list[Rings], xy: np.ndarray) -> list[Rings] | None:
    """Faces of one plane merged by cancelling their shared edges; None when a merged polygon
    would not be valid (it touches itself): then the faces stay apart."""
    if len(face_list) == 1:
        return face_list
    edges = [(r[k], r[(k + 1) % len(r)]) for rings in face_list for r in rings
             for k in range(len(r))]
    es = set(edges)
    loops = _loops([e for e in edges if (e[1], e[0]) not in es])
    polys = None if loops is None else _as_polygons(loops, xy)
    if polys is None:
        return None
    for rings in polys:
        outer = shapely.LinearRing(xy[rings[0]])
        if not Polygon(xy[rings[0]], [xy[h] for h in rings[1:]]).is_valid or any(
                shapely.LinearRing(xy[h]).distance(outer) < XY_SNAP for h in rings[1:]):
            return None
    return polys


# ----- walls ----------------------------------------------------------------------------
class _Vertices:
    """3D vertices keyed by (node, height in mm), with the heights in use at each node."""

    def __init__(self, xy: np.ndarray) -> None:
        self.xy = xy
        self.ids: dict[tuple[int, int], int] = {}
        self.coords: list[tuple[float, float, float]] = []
        self.levels: dict[int, set[int]] = defaultdict(set)

    def __call__(self, node: int, z: float) -> int:
        return self.at(node, int(round(z / GRID)))

    def at(self, node: int, zkey: int) -> int:
        key = (node, zkey)
        k = self.ids.get(key)
        if k is None:
            k = self.ids[key] = len(self.coords)
            self.coords.append((float(self.xy[node, 0]), float(self.xy[node, 1]), zkey * GRID))
            self.levels[node].add(zkey)
        return k

    def between(self, node: int, z_from: int, z_to: int) -> list[int]:
        """Vertex ids at ``node`` strictly between two heights (mm keys), in walking order."""
        lo, hi = sorted((z_from, z_to))
        inner = sorted(z for z in self.levels[node] if lo < z < hi)
        if z_from > z_to:
            inner.reverse()
        return [self.ids[(node, z)] for z in inner]


Wall = tuple[int, int, tuple[float, float], tuple[float, float]]


def _edges(face_rings: list[Rings], z_of: dict[tuple[int, int], float], ground_z: float
           ) -> tuple[list[Wall], list[tuple[int, int]]]:
    """Every noded edge once with the heights on its left and right, and the outline edges."""
    half = _half_edges(face_rings)
    walls: list[Wall] = []
    border: list[tuple[int, int]] = []
    for (a, b), k in half.items():
        right = half.get((b, a))
        if right is None:
            border.append((a, b))
            zr = (ground_z, ground_z)
        elif (b, a) < (a, b):
            continue  # its twin handles this edge
        else:
            zr = (z_of[(a, right)], z_of[(b, right)])
        walls.append((a, b, (z_of[(a, k)], z_of[(b, k)]), zr))
    return walls, border


def _wall(a: int, b: int, zl: tuple[float, float], zr: tuple[float, float],
          vert: _Vertices) -> list[int]:
    """The vertical wall on edge a→b between its left (zl) and right (zr) heights: the higher
    side is the solid and the wall faces the lower one; its vertical sides pass through every
    height at which another face meets the node."""
    ka = [int(round(z / GRID)) for z in (zl[0], zr[0])]
    kb = [int(round(z / GRID)) for z in (zl[1], zr[1])]
    da, db = ka[0] - ka[1], kb[0] - kb[1]
    if da == 0 and db == 0:
        return []
    if da * db < 0:
        raise PartitionError("roof heights cross along an edge")
    if da > 0 or db > 0:   # solid on the left: a_low → b_low → b_high → a_high
        p, q, lo_p, lo_q, hi_p, hi_q = a, b, ka[1], kb[1], ka[0], kb[0]
    else:                  # solid on the right: walk b → a
        p, q, lo_p, lo_q, hi_p, hi_q = b, a, kb[0], ka[0], kb[1], ka[1]
    ring = [vert.at(p, lo_p), vert.at(q, lo_q), *vert.between(q, lo_q, hi_q),
            vert.at(q, hi_q), vert.at(p, hi_p), *vert.between(p, hi_p, lo_p)]
    return _clean(ring)


__all__ = ["Cell", "PartitionError", "Plane", "solid_from_cells"]
