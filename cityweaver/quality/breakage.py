"""Deliberately broken copies of a building mesh, for calibrating BMQI and the validator.

Each function returns a new :class:`BuildingMesh` (the input is not modified) with one defect
that LoD2.0 forbids: a tilted facade, a box sticking out of the footprint, a missing roof face,
vertex noise, a collapsed (zero-area) roof. Score the copy against the *original* footprint
(``bmqi.score(broken, footprint(original))``): the footprint is the reference the defect is
measured against.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry

from cityweaver.geometry import SURFACE_GROUND, SURFACE_ROOF, SURFACE_WALL, BuildingMesh, footprint
from cityweaver.io.arrays import sorted_unique


def _copy(mesh: BuildingMesh, vertices: np.ndarray | None = None, faces: np.ndarray | None = None,
          face_type: np.ndarray | None = None, face_poly: np.ndarray | None = None
          ) -> BuildingMesh:
    return BuildingMesh(
        vertices=mesh.vertices.copy() if vertices is None else vertices,
        faces=mesh.faces.copy() if faces is None else faces,
        face_type=mesh.face_type.copy() if face_type is None else face_type,
        face_poly=mesh.face_poly.copy() if face_poly is None else face_poly,
        semantic=mesh.semantic, surfaces=mesh.surfaces, poly_type=mesh.poly_type,
        poly_object=mesh.poly_object, objects=mesh.objects, geometries=mesh.geometries)


def largest_polygon(mesh: BuildingMesh, surface_type: int) -> int | None:
    """Polygon index of the largest surface of a type (None if there is none)."""
    sel = mesh.face_type == surface_type
    if not sel.any():
        return None
    area = np.bincount(mesh.face_poly[sel], weights=mesh.face_areas[sel])
    return int(np.argmax(area))


def _wall_frame(mesh: BuildingMesh, poly: int) -> tuple[np.ndarray, np.ndarray, float, float]:
    """(vertex ids, outward horizontal unit normal, base z, top z) of a wall polygon."""
    faces = mesh.faces[mesh.face_poly == poly]
    ids = sorted_unique(faces)
    n = (mesh.face_normals[mesh.face_poly == poly] *
         mesh.face_areas[mesh.face_poly == poly, None]).sum(axis=0)
    n[2] = 0.0
    n /= max(np.linalg.norm(n), 1e-12)
    z = mesh.vertices[ids, 2]
    return ids, n, float(z.min()), float(z.max())


def tilt_wall(mesh: BuildingMesh, degrees: float = 5.0) -> BuildingMesh:
    """Lean the largest facade outwards by ``degrees`` about its base (a shear of its points)."""
    poly = largest_polygon(mesh, SURFACE_WALL)
    if poly is None:
        return _copy(mesh)
    ids, n, z0, _ = _wall_frame(mesh, poly)
    v = mesh.vertices.copy()
    v[ids, :2] += np.outer((v[ids, 2] - z0) * np.tan(np.radians(degrees)), n[:2])
    return _copy(mesh, vertices=v)


def _outer_walls(mesh: BuildingMesh, fp: BaseGeometry) -> list[int]:
    """Wall polygons, largest first, whose outward side leaves the footprint."""
    sel = mesh.face_type == SURFACE_WALL
    if not sel.any():
        return []
    area = np.bincount(mesh.face_poly[sel], weights=mesh.face_areas[sel])
    out = []
    for poly in np.argsort(-area).tolist():
        if area[poly] <= 0:
            break
        ids, n, _, _ = _wall_frame(mesh, poly)
        c = mesh.vertices[ids].mean(axis=0)
        if not fp.intersects(shapely.Point(c[0] + n[0], c[1] + n[1])):
            out.append(poly)
            if len(out) >= 1:
                break
    return out


def box_out(mesh: BuildingMesh, beyond: float = 2.0, fp: BaseGeometry | None = None
            ) -> BuildingMesh:
    """Add a closed box that starts 0.5 m inside the largest outer facade (one facing out of the
    footprint) and sticks out ``beyond`` metres."""
    fp = footprint(mesh) if fp is None else fp
    walls = _outer_walls(mesh, fp) if not fp.is_empty else []
    poly = walls[0] if walls else largest_polygon(mesh, SURFACE_WALL)
    if poly is None:
        return _copy(mesh)
    ids, n, z0, z1 = _wall_frame(mesh, poly)
    c = mesh.vertices[ids].mean(axis=0)
    t = np.array([-n[1], n[0], 0.0])
    h = max(0.5 * (z1 - z0), 1.0)
    corners = []
    for dz in (0.0, h):
        for a, b in ((-0.5, -1.0), (beyond, -1.0), (beyond, 1.0), (-0.5, 1.0)):
            corners.append([c[0] + a * n[0] + b * t[0], c[1] + a * n[1] + b * t[1], z0 + dz])
    base = len(mesh.vertices)
    quads = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]]
    kinds = [SURFACE_GROUND, SURFACE_ROOF] + [SURFACE_WALL] * 4
    tris, types, polys = [], [], []
    first_poly = int(mesh.face_poly.max()) + 1 if len(mesh.face_poly) else 0
    for k, (q, kind) in enumerate(zip(quads, kinds, strict=True)):
        tris += [[q[0], q[1], q[2]], [q[0], q[2], q[3]]]
        types += [kind, kind]
        polys += [first_poly + k] * 2
    # box corners are ordered so that the quads above face outwards when n×t = +z
    tri = np.asarray(tris) + base
    if np.cross(n, t)[2] < 0:
        tri = tri[:, [0, 2, 1]]
    return _copy(mesh, vertices=np.vstack([mesh.vertices, np.asarray(corners)]),
                 faces=np.vstack([mesh.faces, tri]),
                 face_type=np.concatenate([mesh.face_type, np.asarray(types, np.int8)]),
                 face_poly=np.concatenate([mesh.face_poly, np.asarray(polys, np.int64)]))


def delete_roof_face(mesh: BuildingMesh, fp: BaseGeometry | None = None) -> BuildingMesh:
    """Remove the largest roof surface lying over the footprint (all its triangles).

    A roof surface that overhangs the footprint is not chosen: deleting it would also delete a
    protrusion, mixing two defects.
    """
    fp = footprint(mesh) if fp is None else fp
    poly = None
    sel = mesh.face_type == SURFACE_ROOF
    if sel.any() and not fp.is_empty:
        area = np.bincount(mesh.face_poly[sel], weights=mesh.face_areas[sel])
        shapely.prepare(fp)
        for cand in np.argsort(-area).tolist():
            if area[cand] <= 0:
                break
            xy = mesh.vertices[sorted_unique(mesh.faces[mesh.face_poly == cand])][:, :2]
            if shapely.intersects_xy(fp.buffer(0.01), xy[:, 0], xy[:, 1]).all():
                poly = cand
                break
    if poly is None:
        poly = largest_polygon(mesh, SURFACE_ROOF)
    if poly is None:
        return _copy(mesh)
    keep = mesh.face_poly != poly
    return _copy(mesh, faces=mesh.faces[keep], face_type=mesh.face_type[keep],
                 face_poly=mesh.face_poly[keep])


def vertex_noise(mesh: BuildingMesh, sigma: float = 0.5, seed: int = 0) -> BuildingMesh:
    """Gaussian noise of ``sigma`` metres on every vertex coordinate."""
    rng = np.random.default_rng(seed)
    return _copy(mesh, vertices=mesh.vertices + rng.normal(0.0, sigma, mesh.vertices.shape))


def collapse_roof(mesh: BuildingMesh) -> BuildingMesh:
    """The roof collapsed onto its ridge line: every roof vertex is moved onto the horizontal
    line through the roof's centroid along its main direction, so every roof face has zero area
    while the mesh stays connected (the walls follow)."""
    roof = mesh.face_type == SURFACE_ROOF
    if not roof.any():
        return _copy(mesh)
    ids = sorted_unique(mesh.faces[roof])
    v = mesh.vertices.copy()
    p = v[ids]
    c = p.mean(axis=0)
    xy = p[:, :2] - c[:2]
    d = np.linalg.svd(xy, full_matrices=False)[2][0] if len(ids) > 1 else np.array([1.0, 0.0])
    t = xy @ d
    v[ids] = np.c_[c[0] + t * d[0], c[1] + t * d[1], np.full(len(ids), c[2])]
    return _copy(mesh, vertices=v)


BREAKAGES: dict[str, Callable[..., BuildingMesh]] = {
    "tilt_wall_5deg": lambda m, fp=None: tilt_wall(m, 5.0),
    "box_out_2m": lambda m, fp=None: box_out(m, 2.0, fp),
    "delete_roof_face": lambda m, fp=None: delete_roof_face(m, fp),
    "vertex_noise_0.5m": lambda m, fp=None: vertex_noise(m, 0.5),
    "collapse_roof": lambda m, fp=None: collapse_roof(m),
}
