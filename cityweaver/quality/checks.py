"""val3dity-style geometric checks of one CityJSON geometry, vectorised over its polygons.

Codes, names and meaning follow val3dity (https://val3dity.readthedocs.io, "Errors"), at its
default tolerances: snap 0.001, planarity 0.01 m to the fitted plane, 20° normal deviation.
As in val3dity, checks are hierarchical: a polygon with a ring error (1xx) is not tested for
planarity (2xx), and a shell with polygon errors is not tested as a shell (3xx).

Implemented: 101 102 104 201 202 203 204 206 207 208 301 302 303 305 307 405 902. 103
RING_NOT_CLOSED is a GML notion: CityJSON rings are closed implicitly and the CityGML importer
drops the repeated closing point, so an unclosed GML ring cannot be told apart after reading;
it is reported as not checked. Not implemented (reported as such, never as "valid"): see
NOT_IMPLEMENTED.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import shapely

from cityweaver.geometry.mesh import SNAP_TOLERANCE, _snap, vertex_components
from cityweaver.geometry.surfaces import MULTISOLID_TYPES, SOLID_TYPES, SurfaceSet, flatten_geometry
from cityweaver.geometry.triangulate import cross, plane_frames, triangulate_rings

PLANARITY_D2P_TOL = 0.01
PLANARITY_N_TOL = 20.0

DESCRIPTIONS = {
    101: "TOO_FEW_POINTS", 102: "CONSECUTIVE_POINTS_SAME", 103: "RING_NOT_CLOSED",
    104: "RING_SELF_INTERSECTION", 201: "INTERSECTION_RINGS", 202: "DUPLICATED_RINGS",
    203: "NON_PLANAR_POLYGON_DISTANCE_PLANE", 204: "NON_PLANAR_POLYGON_NORMALS_DEVIATION",
    205: "POLYGON_INTERIOR_DISCONNECTED", 206: "INNER_RING_OUTSIDE", 207: "INNER_RINGS_NESTED",
    208: "ORIENTATION_RINGS_SAME", 301: "TOO_FEW_POLYGONS", 302: "SHELL_NOT_CLOSED",
    303: "NON_MANIFOLD_CASE", 305: "MULTIPLE_CONNECTED_COMPONENTS",
    306: "SHELL_SELF_INTERSECTION", 307: "POLYGON_WRONGLY_ORIENTED",
    401: "INTERSECTION_SHELLS", 402: "DUPLICATED_SHELLS", 403: "INNER_SHELL_OUTSIDE",
    404: "SOLID_INTERIOR_DISCONNECTED", 405: "WRONG_ORIENTATION_SHELL",
    501: "INTERSECTION_SOLIDS", 502: "DUPLICATED_SOLIDS", 503: "DISCONNECTED_SOLIDS",
    601: "BUILDINGPARTS_OVERLAP", 902: "EMPTY_PRIMITIVE",
}
IMPLEMENTED = [101, 102, 104, 201, 202, 203, 204, 206, 207, 208, 301, 302, 303, 305, 307,
               405, 902]
NOT_IMPLEMENTED = [103, 205, 306, 401, 402, 403, 404, 501, 502, 503, 601]


@dataclass
class GeometryCheck:
    """Errors of one geometry plus per-polygon measurements reused by the LoD2 checks."""

    errors: list[dict[str, Any]] = field(default_factory=list)
    surfaces: SurfaceSet | None = None
    normals: np.ndarray | None = None     # (P, 3) fitted unit normal per polygon
    poly_ok: np.ndarray | None = None     # (P,) no 1xx/2xx error
    mesh_parts: dict[str, Any] | None = None  # snapped vertices, triangles: reused for BMQI
    poly_errors: list[tuple[int, int]] = field(default_factory=list)  # (error index, polygon)

    def add(self, code: int, where: str, info: str = "", surface: Any = None,
            value: float | None = None) -> None:
        e = {"code": code, "description": DESCRIPTIONS[code], "id": where, "info": info}
        if surface is not None:
            e["surface"] = surface
        if value is not None:
            e["value"] = round(float(value), 6)
        self.errors.append(e)

    def add_at(self, p: int, code: int, where: str, info: str = "", surface: Any = None,
               value: float | None = None) -> None:
        """:meth:`add` for an error of polygon ``p`` (remembered, see :func:`_reuse`)."""
        self.add(code, where, info, surface, value)
        self.poly_errors.append((len(self.errors) - 1, p))


def _where(ss: SurfaceSet, p: int, gtype: str) -> tuple[str, list[int]]:
    if gtype in MULTISOLID_TYPES:
        path = [int(ss.poly_solid[p]), int(ss.poly_shell[p]), int(ss.poly_face[p])]
        return f"solid={path[0]}|shell={path[1]}|face={path[2]}", path
    if gtype in SOLID_TYPES:
        path = [int(ss.poly_shell[p]), int(ss.poly_face[p])]
        return f"shell={path[0]}|face={path[1]}", path
    return f"face={int(ss.poly_face[p])}", [int(ss.poly_face[p])]


def _ring_index(ss: SurfaceSet) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = len(ss.ring_len)
    start = ss.ring_start
    ring_of = np.repeat(np.arange(n), ss.ring_len)
    pos = np.arange(len(ss.ring_verts)) - start[ring_of]
    nxt = start[ring_of] + (pos + 1) % np.maximum(ss.ring_len[ring_of], 1)
    return start, ring_of, nxt


def _plane_fit(pts: np.ndarray, ring_poly_of_vertex: np.ndarray, n_polys: int
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares plane per polygon: (centroid, unit normal, max point distance).

    The smallest-eigenvalue eigenvector of each polygon's point covariance (batched eigh);
    sums by bincount, which is much faster than ufunc.at.
    """
    idx = ring_poly_of_vertex
    cnt = np.maximum(np.bincount(idx, minlength=n_polys), 1).astype(np.float64)
    cen = np.stack([np.bincount(idx, pts[:, k], n_polys) for k in range(3)], axis=1) / cnt[:, None]
    d = pts - cen[idx]
    cov = np.empty((n_polys, 3, 3))
    for i in range(3):
        for j in range(i, 3):
            cov[:, i, j] = cov[:, j, i] = np.bincount(idx, d[:, i] * d[:, j], n_polys)
    _, vecs = np.linalg.eigh(cov)
    normal = vecs[:, :, 0]
    dist = np.abs(np.einsum("ij,ij->i", d, normal[idx]))
    worst = np.zeros(n_polys)
    np.maximum.at(worst, idx, dist)
    return cen, normal, worst


def check_geometry(geometry: dict[str, Any], vertices: np.ndarray,
                   snap: float = SNAP_TOLERANCE, d2p_tol: float = PLANARITY_D2P_TOL,
                   n_tol: float = PLANARITY_N_TOL, cache: dict | None = None) -> GeometryCheck:
    """All implemented val3dity checks of one geometry (boundaries index ``vertices``).

    ``cache`` (one dict per feature, same ``vertices``): geometries with the very same rings (a
    MultiSurface and a Solid of the same LoD, as in Vienna) share the ring and polygon stage
    (1xx, 2xx, normals, triangles); only the labels and the shell checks are redone.
    """
    out = GeometryCheck()
    gtype = geometry.get("type", "")
    ss = flatten_geometry(geometry)
    out.surfaces = ss
    if ss.n_polys == 0 or len(ss.ring_verts) == 0:
        out.add(902, "", "geometry has no surface")
        return out
    key = (ss.ring_verts.tobytes(), ss.ring_len.tobytes(), ss.ring_poly.tobytes(), ss.n_polys,
           snap, d2p_tol, n_tol)
    if cache is not None and key in cache:
        bad = _reuse(out, cache[key], ss, gtype)
    else:
        bad = _polygon_checks(out, ss, vertices, gtype, snap, d2p_tol, n_tol)
        if cache is not None:
            cache[key] = out
    pts_unique, faces, fpoly = (out.mesh_parts[k] for k in ("vertices", "faces", "face_poly"))
    if gtype in SOLID_TYPES + MULTISOLID_TYPES or gtype == "CompositeSurface":
        _check_shells(out, ss, pts_unique, faces, fpoly, gtype, bad)
    return out


def _reuse(out: GeometryCheck, done: GeometryCheck, ss: SurfaceSet, gtype: str) -> np.ndarray:
    """The ring/polygon stage of ``done`` (same rings) relabelled for this geometry."""
    for i, p in done.poly_errors:
        where, path = _where(ss, p, gtype)
        out.errors.append({**done.errors[i], "id": where, "surface": path})
        out.poly_errors.append((len(out.errors) - 1, p))
    out.normals, out.poly_ok = done.normals, done.poly_ok
    out._rv = done._rv  # type: ignore[attr-defined]
    mp = done.mesh_parts
    r = mp["rings"]
    out.mesh_parts = {**mp, "rings": SurfaceSet(r.ring_verts, r.ring_len, r.ring_poly,
                                                ss.poly_solid, ss.poly_shell, ss.poly_face,
                                                ss.poly_sem, ss.poly_type, ss.poly_geom)}
    return ~done.poly_ok


def _polygon_checks(out: GeometryCheck, ss: SurfaceSet, vertices: np.ndarray, gtype: str,
                    snap: float, d2p_tol: float, n_tol: float) -> np.ndarray:
    """101-104, 2xx, fitted normals and the triangulation; returns the bad-polygon mask."""
    vertices = np.asarray(vertices, dtype=np.float64)
    used = np.unique(ss.ring_verts)
    pts_unique, remap = _snap(vertices, used, snap)
    rv = remap[ss.ring_verts]
    out._rv = rv  # type: ignore[attr-defined]
    start, ring_of, nxt = _ring_index(ss)
    n_polys = ss.n_polys
    bad = np.zeros(n_polys, bool)

    # 102: consecutive points the same after snapping (the ring is cyclic); then 101
    dup = rv == rv[nxt]
    dup_ring = np.bincount(ring_of[dup], minlength=len(ss.ring_len)) > 0
    keep = ~dup
    clean_len = np.bincount(ring_of[keep], minlength=len(ss.ring_len))
    for r in np.flatnonzero(dup_ring).tolist():
        p = int(ss.ring_poly[r])
        where, path = _where(ss, p, gtype)
        out.add_at(p, 102, where, f"ring {r - int(np.flatnonzero(ss.ring_poly == p)[0])}", path)
        bad[p] = True
    for r in np.flatnonzero(clean_len < 3).tolist():
        p = int(ss.ring_poly[r])
        where, path = _where(ss, p, gtype)
        out.add_at(p, 101, where, f"{int(clean_len[r])} distinct points", path)
        bad[p] = True

    pts = pts_unique[rv]
    _, normal, worst = _plane_fit(pts, ss.ring_poly[ring_of], n_polys)
    out.normals = _orient(normal, pts_unique, ss, rv, start)
    _check_simple(out, ss, pts, rv, ring_of, start, gtype, bad)
    _check_rings(out, ss, pts, start, gtype, bad)
    # 203 planarity (distance to the fitted plane), then 204 (triangle normals)
    non_planar = ~bad & (worst > d2p_tol)
    for p in np.flatnonzero(non_planar).tolist():
        where, path = _where(ss, p, gtype)
        out.add_at(p, 203, where, f"distance to plane {worst[p]:.4f} m > {d2p_tol}", path, worst[p])
    bad |= non_planar
    long_enough = clean_len >= 3
    clean_rv = rv[keep][np.repeat(long_enough, clean_len)]
    faces, fpoly = triangulate_rings(pts_unique, clean_rv, clean_len[long_enough],
                                     ss.ring_poly[long_enough], n_polys)
    out.mesh_parts = {"vertices": pts_unique, "faces": faces, "face_poly": fpoly,
                      "rings": SurfaceSet(clean_rv, clean_len[long_enough],
                                          ss.ring_poly[long_enough], ss.poly_solid,
                                          ss.poly_shell, ss.poly_face, ss.poly_sem,
                                          ss.poly_type, ss.poly_geom)}
    _check_normals(out, ss, pts_unique, faces, fpoly, gtype, bad, n_tol)
    out.poly_ok = ~bad
    return bad.copy()


def _orient(normal: np.ndarray, pts: np.ndarray, ss: SurfaceSet, rv: np.ndarray,
            start: np.ndarray) -> np.ndarray:
    """Flip fitted normals to agree with each polygon's exterior ring orientation (Newell)."""
    from cityweaver.geometry.triangulate import newell_normals

    first = np.full(ss.n_polys, -1)
    first[ss.ring_poly[::-1]] = np.arange(len(ss.ring_poly))[::-1]
    nw = newell_normals(pts, rv, ss.ring_len)
    ext = nw[np.maximum(first, 0)]
    sign = np.where(np.einsum("ij,ij->i", ext, normal) < 0, -1.0, 1.0)
    return normal * sign[:, None]


def _project(out: GeometryCheck, ss: SurfaceSet, pts: np.ndarray, ring_of: np.ndarray
             ) -> np.ndarray:
    """2-D coordinates of every ring point in its polygon's fitted plane."""
    u, v, _ = plane_frames(out.normals)
    pp = ss.ring_poly[ring_of]
    # bincount sums in input order like np.add.at (same values), at a fraction of its cost
    ctr = np.stack([np.bincount(pp, pts[:, k], ss.n_polys) for k in range(3)], axis=1)
    ctr /= np.maximum(np.bincount(pp, minlength=ss.n_polys), 1)[:, None]
    d = pts - ctr[pp]
    return np.stack([np.einsum("ij,ij->i", d, u[pp]), np.einsum("ij,ij->i", d, v[pp])], axis=1)


def _check_simple(out: GeometryCheck, ss: SurfaceSet, pts: np.ndarray, rv: np.ndarray,
                  ring_of: np.ndarray, start: np.ndarray, gtype: str, bad: np.ndarray) -> None:
    """104: a ring (projected in its plane) that intersects or touches itself."""
    cand = np.flatnonzero((ss.ring_len >= 4) & ~bad[ss.ring_poly])
    if len(cand) == 0:
        return
    xy = _project(out, ss, pts, ring_of)
    out._xy = xy  # type: ignore[attr-defined]
    cand = cand[~_strictly_convex(xy, ss, ring_of)[cand]]  # convex rings are simple
    if len(cand) == 0:
        return
    sel = np.isin(ring_of, cand)
    rings = shapely.linearrings(xy[sel], indices=np.unique(ring_of[sel], return_inverse=True)[1])
    simple = shapely.is_simple(rings)
    # points distinct in 3-D but within the snap tolerance in the plane: the ring folds
    start = ss.ring_start
    pos = np.arange(len(ring_of)) - start[ring_of]
    nxt = start[ring_of] + (pos + 1) % ss.ring_len[ring_of]
    close = np.linalg.norm(xy - xy[nxt], axis=1) < SNAP_TOLERANCE
    folded = np.bincount(ring_of[close & sel], minlength=len(ss.ring_len)) > 0
    simple &= ~folded[cand]
    for r in cand[~simple].tolist():
        p = int(ss.ring_poly[r])
        if bad[p]:
            continue
        where, path = _where(ss, p, gtype)
        out.add_at(p, 104, where, "ring intersects itself", path)
        bad[p] = True
    out._xy = xy  # type: ignore[attr-defined]


def _strictly_convex(xy: np.ndarray, ss: SurfaceSet, ring_of: np.ndarray) -> np.ndarray:
    """Per ring: every turn has the same sign, well above noise, and the ring winds once."""
    start = ss.ring_start
    pos = np.arange(len(ring_of)) - start[ring_of]
    ln = ss.ring_len[ring_of]
    nxt = start[ring_of] + (pos + 1) % ln
    prv = start[ring_of] + (pos - 1) % ln
    e1, e2 = xy - xy[prv], xy[nxt] - xy
    turn = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    scale = np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1)
    n = len(ss.ring_len)
    pos_ok = np.bincount(ring_of, turn > 1e-9 * scale + 1e-12, n) == ss.ring_len
    neg_ok = np.bincount(ring_of, turn < -1e-9 * scale - 1e-12, n) == ss.ring_len
    ang = np.arctan2(turn, np.einsum("ij,ij->i", e1, e2))
    winding = np.abs(np.bincount(ring_of, ang, n)) < 2 * np.pi + 1e-6
    short = np.bincount(ring_of, np.linalg.norm(e2, axis=1) < SNAP_TOLERANCE, n) > 0
    return (pos_ok | neg_ok) & winding & ~short


def _check_rings(out: GeometryCheck, ss: SurfaceSet, pts: np.ndarray, start: np.ndarray,
                 gtype: str, bad: np.ndarray) -> None:
    """201/202/206/207/208 for polygons with interior rings (shapely, in the polygon's plane)."""
    nr = np.bincount(ss.ring_poly, minlength=ss.n_polys)
    multi = np.flatnonzero((nr > 1) & ~bad)
    if len(multi) == 0:
        return
    xy = getattr(out, "_xy", None)
    if xy is None:
        xy = _project(out, ss, pts, np.repeat(np.arange(len(ss.ring_len)), ss.ring_len))
    for p in multi.tolist():
        rings = np.flatnonzero(ss.ring_poly == p)
        geo = [xy[start[r]:start[r] + ss.ring_len[r]] for r in rings]
        code, info = _ring_relations(geo)
        if code:
            where, path = _where(ss, p, gtype)
            out.add_at(p, code, where, info, path)
            bad[p] = True


def _signed_area(xy: np.ndarray) -> float:
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _shares_line(a: shapely.Geometry, b: shapely.Geometry) -> bool:
    return a.intersection(b).length > 0


def _ring_relations(rings: list[np.ndarray]) -> tuple[int, str]:
    """The first ring-interaction error of a polygon with holes (0 when there is none)."""
    ext = shapely.Polygon(rings[0])
    holes = [shapely.Polygon(r) for r in rings[1:]]
    ea = _signed_area(rings[0])
    for i, h in enumerate(holes, start=1):
        if ext.exterior.equals(h.exterior):
            return 202, f"interior ring {i} duplicates the exterior"
        if not h.within(ext):
            if ext.intersection(h).area > 0 or _shares_line(ext.exterior, h.exterior):
                return 201, f"interior ring {i} crosses the exterior"
            return 206, f"interior ring {i} lies outside the exterior"
        if _shares_line(ext.exterior, h.exterior):
            return 201, f"interior ring {i} overlaps the exterior along a line"
        if np.sign(_signed_area(rings[i])) == np.sign(ea):
            return 208, f"interior ring {i} oriented like the exterior"
    for i in range(len(holes)):
        for j in range(i + 1, len(holes)):
            a, b = holes[i], holes[j]
            if a.exterior.equals(b.exterior):
                return 202, f"interior rings {i + 1} and {j + 1} are the same"
            if a.within(b) or b.within(a):
                return 207, f"interior rings {i + 1} and {j + 1} are nested"
            if a.intersection(b).area > 0 or _shares_line(a.exterior, b.exterior):
                return 201, f"interior rings {i + 1} and {j + 1} intersect"
    return 0, ""


def _check_normals(out: GeometryCheck, ss: SurfaceSet, pts: np.ndarray, faces: np.ndarray,
                   fpoly: np.ndarray, gtype: str, bad: np.ndarray, n_tol: float) -> None:
    """204: a triangle of the polygon's triangulation deviates > n_tol from its normal."""
    if len(faces) == 0:
        return
    a, b, c = pts[faces[:, 0]], pts[faces[:, 1]], pts[faces[:, 2]]
    cr = cross(b - a, c - a)
    ln = np.linalg.norm(cr, axis=1)
    ok = ln > 2e-12 * np.maximum(np.einsum("ij,ij->i", b - a, b - a), 1e-300) + 1e-12
    cosang = np.einsum("ij,ij->i", cr, out.normals[fpoly]) / np.where(ln > 0, ln, 1)
    dev = ok & (cosang < np.cos(np.radians(n_tol)))
    worst = np.zeros(ss.n_polys)
    np.maximum.at(worst, fpoly[dev], np.degrees(np.arccos(np.clip(cosang[dev], -1, 1))))
    for p in np.flatnonzero((worst > 0) & ~bad).tolist():
        worst[p] = _cdt_deviation(out, ss, pts, p)
        if worst[p] <= n_tol:
            continue
        where, path = _where(ss, p, gtype)
        out.add_at(p, 204, where, f"triangle normal deviates {worst[p]:.1f}° > {n_tol}°", path,
                worst[p])
        bad[p] = True


def _cdt_deviation(out: GeometryCheck, ss: SurfaceSet, pts: np.ndarray, p: int) -> float:
    """Largest triangle-normal deviation (degrees) of a constrained Delaunay triangulation.

    Earcut may cut a long thin polygon into needle triangles whose normals swing with
    millimetre noise; val3dity triangulates with a CDT, which avoids them, so a polygon flagged
    on the earcut triangles is re-checked on its CDT before it is reported.
    """
    xy = getattr(out, "_xy", None)
    rings = np.flatnonzero(ss.ring_poly == p)
    start = ss.ring_start
    rv = out._rv  # type: ignore[attr-defined]
    idx = [rv[start[r]:start[r] + ss.ring_len[r]] for r in rings]
    if xy is None:
        return 180.0
    ring_xy = [xy[start[r]:start[r] + ss.ring_len[r]] for r in rings]
    try:
        tri = shapely.constrained_delaunay_triangles(shapely.Polygon(ring_xy[0], ring_xy[1:]))
    except shapely.errors.GEOSException:
        return 180.0
    # GEOS keeps the input coordinates exactly: match triangle corners back by value
    lookup = dict(zip(map(tuple, np.concatenate(ring_xy).tolist()),
                      np.concatenate(idx).tolist()))
    coords = shapely.get_coordinates(tri.geoms if hasattr(tri, "geoms") else [tri])
    n_tri = len(coords) // 4
    ids = [lookup.get(c) for c in map(tuple, coords.reshape(-1, 4, 2)[:, :3].reshape(-1, 2)
                                      .tolist())]
    if n_tri == 0 or any(i is None for i in ids):
        return 180.0
    f = np.asarray(ids, dtype=np.int64).reshape(-1, 3)
    return 0.0 if len(f) == 0 else _max_deviation(pts, f, out.normals[p])


def _max_deviation(pts: np.ndarray, f: np.ndarray, normal: np.ndarray) -> float:
    a, b, c = pts[f[:, 0]], pts[f[:, 1]], pts[f[:, 2]]
    cr = cross(b - a, c - a)
    ln = np.linalg.norm(cr, axis=1)
    ok = ln > 1e-12
    cosang = np.abs(cr[ok] @ normal) / ln[ok]
    return float(np.degrees(np.arccos(np.clip(cosang, -1, 1))).max()) if ok.any() else 0.0


def _check_shells(out: GeometryCheck, ss: SurfaceSet, pts: np.ndarray, faces: np.ndarray,
                  fpoly: np.ndarray, gtype: str, bad: np.ndarray) -> None:
    """301, 305, 302, 303, 307, 405 per shell whose polygons are all valid."""
    shell_key = ss.poly_solid * 100000 + ss.poly_shell
    keys, shell_of_poly = np.unique(shell_key, return_inverse=True)
    shell_of_poly = shell_of_poly.reshape(-1)
    n_sh = len(keys)
    shell_bad = np.bincount(shell_of_poly[bad], minlength=n_sh) > 0
    n_poly_sh = np.bincount(shell_of_poly, minlength=n_sh)
    is_solid = gtype in SOLID_TYPES + MULTISOLID_TYPES
    for s in range(n_sh):
        if shell_bad[s]:
            continue
        p0 = int(np.flatnonzero(shell_of_poly == s)[0])
        label = (f"solid={int(ss.poly_solid[p0])}|shell={int(ss.poly_shell[p0])}"
                 if gtype in MULTISOLID_TYPES else f"shell={int(ss.poly_shell[p0])}")
        if is_solid and n_poly_sh[s] < 4:
            out.add(301, label, f"{int(n_poly_sh[s])} polygons")
            continue
        sel = shell_of_poly[fpoly] == s
        _shell_topology(out, pts, faces[sel], label, is_solid, int(ss.poly_shell[p0]))


def _shell_topology(out: GeometryCheck, pts: np.ndarray, f: np.ndarray, label: str,
                    is_solid: bool, shell_index: int) -> None:
    if len(f) == 0:
        out.add(902, label, "shell without usable polygons")
        return
    n = len(pts)
    e = np.stack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=1).reshape(-1, 2)
    lo, hi = np.minimum(e[:, 0], e[:, 1]), np.maximum(e[:, 0], e[:, 1])
    key = lo * (n + 1) + hi
    uniq, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    edges = np.stack([uniq // (n + 1), uniq % (n + 1)], axis=1)
    comp = vertex_components(n, edges)
    used = np.unique(f)
    n_comp = len(np.unique(comp[used]))
    if n_comp > 1:
        out.add(305, label, f"{n_comp} connected components")
        return
    if is_solid and (cnt == 1).any():
        out.add(302, label, f"{int((cnt == 1).sum())} edges with one face")
    if (cnt > 2).any() or _non_manifold_vertices(f, edges, inv):
        out.add(303, label, f"{int((cnt > 2).sum())} edges with > 2 faces or a vertex "
                "where separate fans meet")
        return
    forward = (e[:, 0] == lo).astype(np.int64)
    fwd = np.bincount(inv, weights=forward, minlength=len(uniq))
    two = cnt == 2
    if (two & (fwd != 1)).any():
        out.add(307, label, f"{int((two & (fwd != 1)).sum())} edges used twice in the same "
                "direction")
        return
    if is_solid and not (cnt == 1).any():
        a, b, c = pts[f[:, 0]], pts[f[:, 1]], pts[f[:, 2]]
        vol = float(np.einsum("ij,ij->i", a - a.mean(0), cross(b - a.mean(0),
                                                              c - a.mean(0))).sum()) / 6
        if (vol < 0) if shell_index == 0 else (vol > 0):
            out.add(405, label, f"signed volume {vol:.3f}: normals point "
                    f"{'inwards' if shell_index == 0 else 'outwards'}")


def _non_manifold_vertices(f: np.ndarray, edges: np.ndarray, inv: np.ndarray) -> bool:
    """Whether some vertex has incident faces forming more than one fan (touching cubes).

    The link of vertex v in face (v, a, b) is the edge (v,a)-(v,b); fans are the components of
    that link graph. A node (v, a) is the undirected mesh edge v-a seen from v, so it is
    numbered 2 * edge + (v is the edge's larger end) without another np.unique; every link
    component has exactly one root (label == own index), so fans per vertex = roots per owner.
    """
    inv3 = inv.reshape(-1, 3)
    nxt, prv = f[:, [1, 2, 0]], f[:, [2, 0, 1]]
    node_a = (2 * inv3 + (f > nxt)).reshape(-1)
    node_b = (2 * inv3[:, [2, 0, 1]] + (f > prv)).reshape(-1)
    lab = vertex_components(2 * len(edges), np.stack([node_a, node_b], axis=1))
    used = np.zeros(2 * len(edges), bool)
    used[node_a] = used[node_b] = True
    roots = np.flatnonzero(used & (lab == np.arange(len(lab))))
    owner = edges.reshape(-1)[roots]
    return bool((np.bincount(owner) > 1).any())
