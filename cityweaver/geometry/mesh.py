"""BuildingMesh: a building's LoD≥2 surfaces as one triangle mesh with surface types.

Built from CityJSON geometries by :func:`mesh_from_geometry` / :func:`mesh_from_feature`:
vertices are merged within ``snap`` (default 1 mm, val3dity's snap tolerance), consecutive
duplicate ring points dropped, polygons triangulated in their own plane, and each triangle keeps
the index of its source polygon (``face_poly``) and that polygon's surface type.

Surface types without semantics (``semantic=False``) — the rule, kept in ``CLASSIFY`` and written
into BMQI metadata, deliberately does not use verticality for facades (otherwise a facade
verticality score would be 1 by construction):

1. *ground*: polygons facing down (unit normal z < ``ground_max_nz``) whose highest point is
   within ``ground_z_tol`` of the mesh's lowest point;
2. the *ground ring*: the vertices of ground polygons, or where there are none the vertices within
   ``ground_z_tol`` of the lowest point;
3. *wall* (facade): every other polygon that touches the ground ring (has a vertex on it),
   whatever its tilt;
4. of the rest, polygons facing up more than ``roof_min_nz`` are *roof*, near-vertical ones
   (|z| ≤ ``roof_min_nz``) are upper walls (steps between roof levels), downward ones *other*.

With semantics, GroundSurface / WallSurface / RoofSurface map to ground / wall / roof, every
other type (ClosureSurface, OuterCeilingSurface, ...) to other; surfaces with no semantic value
are classified by the rule above.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from cityweaver.geometry.surfaces import (
    MESH_TYPES,
    MULTISOLID_TYPES,
    SOLID_TYPES,
    SURFACE_GROUND,
    SURFACE_OTHER,
    SURFACE_ROOF,
    SURFACE_WALL,
    SurfaceSet,
    flatten_geometries,
)
from cityweaver.geometry.triangulate import cross, triangulate_rings
from cityweaver.io.arrays import sorted_unique

SNAP_TOLERANCE = 0.001
CLASSIFY = {
    "ground_max_nz": -0.9,   # unit normal z below this = facing down (within ~26° of nadir)
    "ground_z_tol": 0.5,     # m above the lowest point that still counts as the ground level
    "roof_min_nz": 0.17,     # sin(10°): non-ground-touching faces steeper than this are walls
}


class FaceGeometry:
    """Per-face areas and unit normals of ``self.vertices`` / ``self.faces`` (k, 3), computed
    once; shared by :class:`BuildingMesh` and BMQI's batch of meshes."""

    vertices: np.ndarray
    faces: np.ndarray

    @cached_property
    def _cross(self) -> np.ndarray:
        v, f = self.vertices, self.faces
        return cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])

    @cached_property
    def face_areas(self) -> np.ndarray:
        return 0.5 * np.linalg.norm(self._cross, axis=1)

    @cached_property
    def face_normals(self) -> np.ndarray:
        """Unit normals; zero vectors for zero-area faces."""
        n = np.linalg.norm(self._cross, axis=1, keepdims=True)
        return np.divide(self._cross, n, out=np.zeros_like(self._cross), where=n > 0)


@dataclass
class BuildingMesh(FaceGeometry):
    """Triangles of a building with the semantic type of the surface each came from."""

    vertices: np.ndarray                 # (n, 3) float64, merged within the snap tolerance
    faces: np.ndarray                    # (m, 3) int64, oriented like the source polygon
    face_type: np.ndarray                # (m,) int8 SURFACE_*
    face_poly: np.ndarray                # (m,) int64 index of the source polygon
    semantic: bool = False               # face_type came from semantics (else classified)
    surfaces: SurfaceSet = field(default_factory=SurfaceSet)  # rings in *mesh* vertex indices
    poly_type: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int8))
    poly_object: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    objects: list[str] = field(default_factory=list)   # city object id per poly_object value
    geometries: list[int] = field(default_factory=list)  # geometry index in its object, per geom

    # topology ------------------------------------------------------------------------------
    @cached_property
    def edges(self) -> np.ndarray:
        """Unique undirected edges (k, 2), smaller vertex index first."""
        return self._edge_data[0]

    @cached_property
    def edge_face_count(self) -> np.ndarray:
        """Number of faces using each edge of :attr:`edges`."""
        return self._edge_data[2]

    @cached_property
    def face_edges(self) -> np.ndarray:
        """(m, 3) index into :attr:`edges` of each face's edges (v0v1, v1v2, v2v0)."""
        return self._edge_data[1].reshape(-1, 3)

    @cached_property
    def _edge_data(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        f = self.faces
        e = np.stack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=1).reshape(-1, 2)
        e = np.sort(e, axis=1)
        if len(e) == 0:
            z = np.zeros(0, np.int64)
            return np.zeros((0, 2), np.int64), z, z
        key = e[:, 0] * (len(self.vertices) + 1) + e[:, 1]
        _, first, inverse, counts = np.unique(key, return_index=True, return_inverse=True,
                                                 return_counts=True)
        return e[first], inverse.reshape(-1), counts

    @cached_property
    def components(self) -> np.ndarray:
        """Connected component label per face (faces sharing a vertex are connected)."""
        if len(self.faces) == 0:
            return np.zeros(0, np.int64)
        labels = vertex_components(len(self.vertices), self.edges)
        return np.unique(labels[self.faces[:, 0]], return_inverse=True)[1].reshape(-1)

    @property
    def n_components(self) -> int:
        c = self.components
        return int(c.max()) + 1 if len(c) else 0

    def select(self, mask: np.ndarray) -> np.ndarray:
        """Faces (k, 3) of a boolean face mask (convenience for tests and scores)."""
        return self.faces[mask]


def vertex_components(n: int, edges: np.ndarray) -> np.ndarray:
    """Smallest vertex index of each vertex's component (hook-and-jump union-find, vectorised;
    a few iterations for building meshes, cheaper than building a scipy sparse graph)."""
    lab = np.arange(n)
    if len(edges) == 0:
        return lab
    a, b = edges[:, 0], edges[:, 1]
    while True:
        la, lb = lab[a], lab[b]
        diff = la != lb
        if not diff.any():
            return lab
        np.minimum.at(lab, np.maximum(la[diff], lb[diff]), np.minimum(la[diff], lb[diff]))
        while True:
            nxt = lab[lab]
            if np.array_equal(nxt, lab):
                break
            lab = nxt


# construction --------------------------------------------------------------------------------
def snap_points(vertices: np.ndarray, used: np.ndarray, snap: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """Merge the used vertices on a ``snap`` grid; returns (new vertices, old → new index)."""
    remap = np.full(len(vertices), -1, np.int64)
    if len(used) == 0:
        return np.zeros((0, 3)), remap
    merged, remap[used] = snap_groups(vertices[used], np.zeros(len(used), np.int64), snap)
    return merged, remap


def snap_groups(pts: np.ndarray, group: np.ndarray, snap: float) -> tuple[np.ndarray, np.ndarray]:
    """Merge points on a ``snap`` grid, group by group (points sorted by group; points of
    different groups never merge): (merged points, index of each input point's merged point).

    Each group's grid starts at its own minimum corner, and its merged points come in grid
    order (x, then y, then z cell), each the first input point of its cell: what one call per
    group gives, for many groups (the geometries of a validation batch) in a few numpy calls.
    """
    if len(pts) == 0:
        return np.zeros((0, 3)), np.zeros(0, np.int64)
    change = np.empty(len(pts), bool)
    change[0] = True
    np.not_equal(group[1:], group[:-1], out=change[1:])
    gid = np.cumsum(change) - 1
    lo = np.minimum.reduceat(pts, np.flatnonzero(change), axis=0)
    q = np.round((pts - lo[gid]) / (snap if snap > 0 else 1e-9)).astype(np.int64)
    span = q.max(axis=0) + 1
    if float(gid[-1] + 1) * np.prod(span.astype(np.float64)) < 2.0 ** 62:
        # one int64 key in (group, x, y, z) order: a 1-D stable sort is cheaper than lexsort
        key = ((gid * span[0] + q[:, 0]) * span[1] + q[:, 1]) * span[2] + q[:, 2]
        order = np.argsort(key, kind="stable")
        ks = key[order]
        new = np.empty(len(pts), bool)
        new[0] = True
        np.not_equal(ks[1:], ks[:-1], out=new[1:])
    else:
        order = np.lexsort((q[:, 2], q[:, 1], q[:, 0], gid))  # stable: first point of a cell
        qs, gs = q[order], gid[order]
        new = np.concatenate([[True], (qs[1:] != qs[:-1]).any(axis=1) | (gs[1:] != gs[:-1])])
    inverse = np.empty(len(pts), np.int64)
    inverse[order] = np.cumsum(new) - 1
    return pts[order[new]], inverse


def clean_rings(ss: SurfaceSet, remap: np.ndarray) -> SurfaceSet:
    """Rings in snapped indices without consecutive duplicates (or a closing repeat)."""
    rv = remap[ss.ring_verts]
    n = len(ss.ring_len)
    if n == 0:
        return SurfaceSet(rv, ss.ring_len.copy(), ss.ring_poly.copy(), ss.poly_solid,
                          ss.poly_shell, ss.poly_face, ss.poly_sem, ss.poly_type, ss.poly_geom)
    start = ss.ring_start
    ring_of = np.repeat(np.arange(n), ss.ring_len)
    pos = np.arange(len(rv)) - start[ring_of]
    nxt = start[ring_of] + (pos + 1) % ss.ring_len[ring_of]
    keep = rv != rv[nxt]
    keep |= ss.ring_len[ring_of] == 1
    rv2 = rv[keep]
    len2 = np.bincount(ring_of[keep], minlength=n)
    ok = len2 >= 3
    ring_keep = np.repeat(ok, len2)
    return SurfaceSet(rv2[ring_keep], len2[ok], ss.ring_poly[ok], ss.poly_solid, ss.poly_shell,
                      ss.poly_face, ss.poly_sem, ss.poly_type, ss.poly_geom)


def _poly_normals(mesh_v: np.ndarray, faces: np.ndarray, fpoly: np.ndarray, n_polys: int
                  ) -> np.ndarray:
    c = cross(mesh_v[faces[:, 1]] - mesh_v[faces[:, 0]], mesh_v[faces[:, 2]] - mesh_v[faces[:, 0]])
    s = np.stack([np.bincount(fpoly, c[:, k], n_polys) for k in range(3)], axis=1)
    ln = np.linalg.norm(s, axis=1, keepdims=True)
    return np.divide(s, ln, out=np.zeros_like(s), where=ln > 0)


def classify_polygons(vertices: np.ndarray, faces: np.ndarray, face_poly: np.ndarray,
                      n_polys: int, c: dict[str, float] | None = None,
                      group: np.ndarray | None = None) -> np.ndarray:
    """SURFACE_* per polygon by the semantics-free rule in the module docstring.

    ``group`` (per polygon, e.g. the BuildingPart) gives each group its own ground level, so
    parts standing on sloping terrain each find their ground.
    """
    c = {**CLASSIFY, **(c or {})}
    out = np.full(n_polys, SURFACE_OTHER, np.int8)
    if len(faces) == 0:
        return out
    group = np.zeros(n_polys, np.int64) if group is None else np.asarray(group, np.int64)
    nz = _poly_normals(vertices, faces, face_poly, n_polys)[:, 2]
    fz = vertices[faces][:, :, 2]
    gzmin = np.full(group.max() + 1, np.inf)
    np.minimum.at(gzmin, group[face_poly], fz.min(axis=1))
    pz_max = np.full(n_polys, -np.inf)
    np.maximum.at(pz_max, face_poly, fz.max(axis=1))
    level = gzmin[group] + c["ground_z_tol"]
    ground = (nz < c["ground_max_nz"]) & (pz_max <= level)
    on_ring = np.zeros(len(vertices), bool)
    if ground.any():
        on_ring[faces[ground[face_poly]].reshape(-1)] = True
    else:
        low = fz <= level[face_poly][:, None]
        on_ring[faces[low]] = True
    touches = np.zeros(n_polys, bool)
    np.logical_or.at(touches, face_poly, on_ring[faces].any(axis=1))
    out[nz > c["roof_min_nz"]] = SURFACE_ROOF
    out[np.abs(nz) <= c["roof_min_nz"]] = SURFACE_WALL
    out[touches] = SURFACE_WALL
    out[ground] = SURFACE_GROUND
    return out


def mesh_from_triangles(mesh_v: np.ndarray, faces: np.ndarray, fpoly: np.ndarray,
                        clean: SurfaceSet, classify: dict[str, float] | None = None,
                        group: np.ndarray | None = None) -> BuildingMesh:
    """Mesh from already snapped vertices, in-plane triangles and cleaned rings (shared by
    :func:`mesh_from_surfaces` and the validator, which has triangulated already)."""
    degenerate = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) \
        | (faces[:, 0] == faces[:, 2])
    faces, fpoly = faces[~degenerate], fpoly[~degenerate]
    ptype = clean.poly_type.astype(np.int8).copy()
    semantic = bool((ptype >= 0).any())
    missing = ptype < 0
    if missing.any():
        ptype[missing] = classify_polygons(mesh_v, faces, fpoly, clean.n_polys, classify,
                                           group)[missing]
    return BuildingMesh(vertices=mesh_v, faces=faces, face_type=ptype[fpoly], face_poly=fpoly,
                        semantic=semantic, surfaces=clean, poly_type=ptype,
                        poly_object=np.zeros(clean.n_polys, np.int64))


def mesh_from_surfaces(ss: SurfaceSet, vertices: np.ndarray, snap: float = SNAP_TOLERANCE,
                       classify: dict[str, float] | None = None,
                       group: np.ndarray | None = None) -> BuildingMesh:
    """Mesh of an already flattened SurfaceSet (indices into ``vertices``)."""
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    used = sorted_unique(ss.ring_verts) if len(ss.ring_verts) else np.zeros(0, np.int64)
    mesh_v, remap = snap_points(vertices, used, snap)
    clean = clean_rings(ss, remap)
    faces, fpoly = triangulate_rings(mesh_v, clean.ring_verts, clean.ring_len, clean.ring_poly,
                                     ss.n_polys)
    return mesh_from_triangles(mesh_v, faces, fpoly, clean, classify, group)


def mesh_from_geometry(geometry: dict[str, Any], vertices: np.ndarray,
                       snap: float = SNAP_TOLERANCE) -> BuildingMesh:
    """Mesh of one CityJSON surface or solid geometry whose boundaries index ``vertices``."""
    if geometry.get("type") not in MESH_TYPES:
        raise ValueError(f"not a surface or solid geometry: {geometry.get('type')!r}")
    return mesh_from_surfaces(flatten_geometries([geometry]), vertices, snap)


# feature level ---------------------------------------------------------------------------------
def lod_value(lod: Any) -> float:
    """Numeric value of a CityJSON ``lod`` ("2", "2.2", 2.2, ...); -1 when unreadable."""
    try:
        return float(lod)
    except (TypeError, ValueError):
        return -1.0


def pick_geometry(obj: dict[str, Any], min_lod: float = 2) -> int | None:
    """Index of the object's highest-LoD (≥ ``min_lod``) surface/solid geometry.

    At equal LoD a geometry with semantics wins (its surface types are known rather than
    guessed), then a solid over a surface collection."""
    best, best_key = None, None
    for i, g in enumerate(obj.get("geometry") or []):
        if g.get("type") not in MESH_TYPES:
            continue
        lod = lod_value(g.get("lod"))
        if lod < min_lod:
            continue
        key = (lod, bool((g.get("semantics") or {}).get("values")),
               g.get("type") in SOLID_TYPES + MULTISOLID_TYPES)
        if best_key is None or key > best_key:
            best, best_key = i, key
    return best


BUILDING_TYPES = ("Building", "BuildingPart")


def feature_geometries(feature: Any, min_lod: float = 2) -> list[tuple[str, int]]:
    """(object id, geometry index) of the geometry that represents each Building/BuildingPart."""
    picked = []
    for oid, obj in feature.city_objects.items():
        if obj.get("type") not in BUILDING_TYPES:
            continue
        gi = pick_geometry(obj, min_lod)
        if gi is not None:
            picked.append((oid, gi))
    return picked


def mesh_from_feature(feature: Any, min_lod: float = 2, snap: float = SNAP_TOLERANCE
                      ) -> BuildingMesh | None:
    """One mesh of the highest-LoD (≥ ``min_lod``) geometry of the building and its parts.

    Returns None when neither the building nor any BuildingPart has such a geometry.
    ``poly_object`` / ``objects`` and ``surfaces.poly_geom`` / ``geometries`` tell where each
    polygon came from.
    """
    picked = feature_geometries(feature, min_lod)
    if not picked:
        return None
    geoms = [feature.city_objects[oid]["geometry"][gi] for oid, gi in picked]
    ss = flatten_geometries(geoms)
    mesh = mesh_from_surfaces(ss, feature.vertices, snap, group=ss.poly_geom)
    mesh.objects = [oid for oid, _ in picked]
    mesh.geometries = [gi for _, gi in picked]
    mesh.poly_object = ss.poly_geom.copy()
    return mesh
