"""Repair of open building shells, for training data: T-junctions split, holes filled.

Real LoD2 solids (NRW above all) fail val3dity's 302 SHELL_NOT_CLOSED for two reasons:

- *T-junctions*: a vertex of one polygon lies on an edge of its neighbour, which does not list
  it (edge A-B on one side, A-M and M-B on the other). Nothing is missing, the unpaired edges
  bound a zero-area "hole". Inserting M into the ring that lacks it changes no coordinate and no
  shape (M lies on the edge within ``T_JUNCTION_TOL``), only the topology.
- *missing faces*: the unpaired edges bound a real opening. When every opening is bounded by one
  loop of unpaired edges (no vertex where two loops touch), each is closed with one new polygon,
  the loop reversed (so it faces like its neighbours), whose type follows where it is: facing
  down at the base → GroundSurface, near vertical → WallSurface, facing up → RoofSurface,
  facing down above the base → OuterFloorSurface (the thresholds of ``mesh.CLASSIFY``). Its
  triangulation is the usual in-plane earcut of :mod:`cityweaver.geometry.triangulate` wherever
  the polygon is meshed.

Nothing here decides whether the result is right: callers re-validate the repaired geometry
(``cityweaver.quality.validate``), which checks the new polygons (planarity, self-intersection)
and the shell (closed, manifold, orientation) like any other.

The core works on one shell given as polygons of rings of snapped vertex ids
(:func:`repair_shell`); :func:`repair_feature` applies it to every solid LoD≥2 geometry of a
building's CityJSON objects, in the feature's own vertex indices.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cityweaver.geometry.mesh import (
    BUILDING_TYPES,
    CLASSIFY,
    SNAP_TOLERANCE,
    lod_value,
    snap_points,
)
from cityweaver.geometry.surfaces import MULTISOLID_TYPES, SOLID_TYPES
from cityweaver.geometry.tjunctions import (
    T_JUNCTION_TOL,
    Splits,
    edge_splits,
    ring_edges,
    split_rings,
)
from cityweaver.geometry.triangulate import newell_normals
from cityweaver.io.arrays import sorted_unique

# T_JUNCTION_TOL (m): a vertex this close to an unpaired edge, and at least this far from its
# ends, lies on it. val3dity's snap tolerance: inserting such a vertex moves the polygon by no
# more than the snapping of vertices does; a vertex farther off leaves a sliver opening, which
# is filled.
Polygon = list[np.ndarray]  # exterior ring first, then holes; vertex ids, no closing repeat


@dataclass
class ShellRepair:
    """What :func:`repair_shell` did to one shell."""

    polygons: list[Polygon]                                  # the shell's polygons, repaired
    filled: list[tuple[np.ndarray, str]] = field(default_factory=list)  # (ring, semantic type)
    t_junctions: int = 0          # vertices inserted into rings
    closed: bool = True           # no unpaired edge is left (as far as rings tell)

    @property
    def changed(self) -> bool:
        return bool(self.t_junctions or self.filled)


def unpaired_edges(edges: np.ndarray) -> np.ndarray:
    """The directed edges whose undirected edge occurs once (boundary of an opening)."""
    if len(edges) == 0:
        return edges
    key = np.sort(edges, axis=1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return edges[cnt[inv.reshape(-1)] == 1]


def t_junction_splits(points: np.ndarray, edges: np.ndarray, tol: float = T_JUNCTION_TOL
                      ) -> Splits:
    """(a, b) → the vertices to insert between a and b, in order from a, for every unpaired
    edge that has endpoints of other unpaired edges lying on it (the rule of
    :mod:`cityweaver.geometry.tjunctions`). Only such vertices count: a T-junction leaves
    both sides unpaired."""
    open_e = unpaired_edges(edges)
    return edge_splits(points, open_e, sorted_unique(open_e), tol)


def split_t_junctions(points: np.ndarray, polygons: list[Polygon], tol: float = T_JUNCTION_TOL,
                      rounds: int = 3) -> tuple[list[Polygon], int]:
    """Polygons with every T-junction vertex inserted into the ring edge it lies on; returns
    them and how many vertices were inserted. Repeated (a vertex inserted may reveal another)
    until nothing changes, at most ``rounds`` times."""
    inserted = 0
    for _ in range(rounds):
        open_e = unpaired_edges(ring_edges(polygons))
        polygons, added = split_rings(points, polygons, open_e, sorted_unique(open_e), tol)
        if added == 0:
            break
        inserted += added
    return polygons, inserted


def boundary_loops(open_edges: np.ndarray) -> list[np.ndarray] | None:
    """The unpaired directed edges chained into closed loops (vertex ids in edge order);
    None when they do not form separate simple loops (a vertex starts or ends two of them)."""
    if len(open_edges) == 0:
        return []
    src, dst = open_edges[:, 0], open_edges[:, 1]
    if len(sorted_unique(src)) < len(src) or len(sorted_unique(dst)) < len(dst) \
            or not np.array_equal(np.sort(src), np.sort(dst)):
        return None
    nxt = dict(zip(src.tolist(), dst.tolist(), strict=True))
    loops, seen = [], set()
    for start in src.tolist():
        if start in seen:
            continue
        loop, v = [], start
        while v not in seen:
            seen.add(v)
            loop.append(v)
            v = nxt[v]
        loops.append(np.array(loop, np.int64))
    return loops


def fill_type(points: np.ndarray, ring: np.ndarray, base_z: float,
              c: dict[str, float] | None = None) -> str:
    """The semantic type a polygon ``ring`` would have where it is (module docstring)."""
    c = {**CLASSIFY, **(c or {})}
    n = newell_normals(points, ring, np.array([len(ring)]))[0]
    nz = n[2] / max(float(np.linalg.norm(n)), 1e-12)
    if nz < c["ground_max_nz"]:
        at_base = points[ring, 2].max() <= base_z + c["ground_z_tol"]
        return "GroundSurface" if at_base else "OuterFloorSurface"
    if abs(nz) <= c["roof_min_nz"]:
        return "WallSurface"
    return "RoofSurface" if nz > 0 else "OuterFloorSurface"


def repair_shell(points: np.ndarray, polygons: list[Polygon], tol: float = T_JUNCTION_TOL
                 ) -> ShellRepair:
    """T-junctions split, then each opening bounded by one loop filled (module docstring).

    ``polygons`` index ``points`` with snapped ids (equal position = equal id). Openings whose
    boundary is not a set of separate loops, or whose loop has under 3 vertices or no area,
    are left open (``closed`` False)."""
    polygons, inserted = split_t_junctions(points, polygons, tol)
    rep = ShellRepair(polygons, t_junctions=inserted)
    loops = boundary_loops(unpaired_edges(ring_edges(polygons)))
    if loops is None:
        rep.closed = False
        return rep
    base_z = float(points[sorted_unique(np.concatenate([r for p in polygons for r in p])), 2].min())
    for loop in loops:
        ring = loop[::-1].copy()  # the opening's edges run the other way round in its filler
        area2 = np.linalg.norm(newell_normals(points, ring, np.array([len(ring)]))[0])
        if len(ring) < 3 or area2 <= tol * tol:
            rep.closed = False
            continue
        rep.filled.append((ring, fill_type(points, ring, base_z)))
    return rep


# ----- CityJSON geometries and features ---------------------------------------------------------
@dataclass
class FeatureRepair:
    """What :func:`repair_feature` did to a building (summed over its geometries)."""

    feature: Any
    geometries: list[tuple[str, int]] = field(default_factory=list)  # (object id, index) changed
    t_junctions: int = 0
    holes: dict[str, int] = field(default_factory=dict)  # semantic type → polygons added

    @property
    def changed(self) -> bool:
        return bool(self.geometries)

    @property
    def n_holes(self) -> int:
        return sum(self.holes.values())


def _shells(geometry: dict[str, Any]) -> list[list]:
    """The shells (lists of surfaces) of a solid geometry's boundaries, in flatten order."""
    gtype, b = geometry.get("type"), geometry.get("boundaries") or []
    if gtype in SOLID_TYPES:
        return list(b)
    if gtype in MULTISOLID_TYPES:
        return [shell for solid in b for shell in solid]
    return [b]  # CompositeSurface: one shell


def _semantic_index(sem: dict[str, Any], stype: str) -> int:
    """Index of a parentless semantic surface of ``stype`` (appended when there is none)."""
    surfaces = sem.setdefault("surfaces", [])
    for i, s in enumerate(surfaces):
        if isinstance(s, dict) and s.get("type") == stype and set(s) <= {"type"}:
            return i
    surfaces.append({"type": stype})
    return len(surfaces) - 1


def _shell_values(geometry: dict[str, Any]) -> list[list] | None:
    """The semantic ``values`` list of every shell (same order as :func:`_shells`), or None."""
    sem = geometry.get("semantics")
    if not sem or sem.get("values") is None:
        return None
    v = sem["values"]
    gtype = geometry.get("type")
    if gtype in SOLID_TYPES:
        return list(v)
    if gtype in MULTISOLID_TYPES:
        return [shell for solid in v for shell in solid]
    return [v]


def repair_geometry(geometry: dict[str, Any], vertices: np.ndarray, snap: float = SNAP_TOLERANCE,
                    tol: float = T_JUNCTION_TOL) -> tuple[dict[str, Any], int, list[str]]:
    """A repaired deep copy of a solid (or CompositeSurface) geometry whose boundaries index
    ``vertices`` (which are not changed: repairs only reuse existing vertices); returns it, the
    T-junction vertices inserted and the semantic type of every polygon added."""
    g = copy.deepcopy(geometry)
    shells = _shells(g)
    used = sorted_unique(np.array([v for sh in shells for s in sh for r in s for v in r], np.int64))
    if len(used) == 0:
        return g, 0, []
    pts, remap = snap_points(np.asarray(vertices, np.float64), used, snap)
    original = np.zeros(len(pts), np.int64)
    original[remap[used[::-1]]] = used[::-1]  # the first original vertex of each snapped one
    values = _shell_values(g)
    inserted, added = 0, []
    for k, shell in enumerate(shells):
        polys = [[_drop_repeats(remap[np.asarray(r, np.int64)]) for r in s] for s in shell]
        rep = repair_shell(pts, polys, tol)
        if not rep.changed:
            continue
        inserted += rep.t_junctions
        for s, before, after in zip(shell, polys, rep.polygons, strict=True):
            for i, (r0, r1) in enumerate(zip(before, after, strict=True)):
                if len(r1) != len(r0):  # only rings that got vertices are rewritten
                    s[i] = original[r1].tolist()
        for ring, stype in rep.filled:
            shell.append([original[ring].tolist()])
            if values is not None:
                values[k].append(_semantic_index(g["semantics"], stype))
            added.append(stype)
    return g, inserted, added


def _drop_repeats(ring: np.ndarray) -> np.ndarray:
    """A snapped ring without consecutive repeats (nor a closing one)."""
    if len(ring) < 2:
        return ring
    return ring[ring != np.roll(ring, -1)]


def repair_feature(feature: Any, only: set[tuple[Any, Any]] | None = None, min_lod: float = 2,
                   snap: float = SNAP_TOLERANCE, tol: float = T_JUNCTION_TOL) -> FeatureRepair:
    """A copy of the building with every solid LoD≥``min_lod`` geometry of its Building /
    BuildingPart objects repaired, or only the (object id, geometry index) pairs in ``only``
    (e.g. those the validator found open); geometries that need nothing are kept as they
    are."""
    objects = dict(feature.city_objects)
    out = FeatureRepair(feature)
    for oid, obj in feature.city_objects.items():
        if obj.get("type") not in BUILDING_TYPES:
            continue
        geoms = list(obj.get("geometry") or [])
        for gi, geom in enumerate(geoms):
            if geom.get("type") not in SOLID_TYPES + MULTISOLID_TYPES + ("CompositeSurface",) \
                    or lod_value(geom.get("lod")) < min_lod \
                    or (only is not None and (oid, gi) not in only):
                continue
            new, inserted, added = repair_geometry(geom, feature.vertices, snap, tol)
            if not (inserted or added):
                continue
            geoms[gi] = new
            objects[oid] = {**obj, "geometry": geoms}
            out.geometries.append((oid, gi))
            out.t_junctions += inserted
            for stype in added:
                out.holes[stype] = out.holes.get(stype, 0) + 1
    if out.changed:
        out.feature = type(feature)(feature.id, objects, feature.vertices)
    return out


__all__ = [
    "T_JUNCTION_TOL",
    "FeatureRepair",
    "ShellRepair",
    "boundary_loops",
    "fill_type",
    "repair_feature",
    "repair_geometry",
    "repair_shell",
    "ring_edges",
    "split_t_junctions",
    "t_junction_splits",
    "unpaired_edges",
]
