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
from functools import cached_property
from typing import Any

import numpy as np
import shapely

from cityweaver.geometry.mesh import SNAP_TOLERANCE, snap_groups, vertex_components
from cityweaver.geometry.surfaces import MULTISOLID_TYPES, SOLID_TYPES, SurfaceSet, flatten_each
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
                   n_tol: float = PLANARITY_N_TOL) -> GeometryCheck:
    """All implemented val3dity checks of one geometry (boundaries index ``vertices``)."""
    return check_geometries([(geometry, vertices)], snap, d2p_tol, n_tol)[0]


@dataclass
class _Batch:
    """The polygons of several geometries as one SurfaceSet over one snapped point array.

    Every geometry has its own snapped points (geometries never share a point index), so the
    per-ring and per-polygon checks run once for the whole batch and give, polygon by polygon,
    what they give geometry by geometry. Errors are routed back to each geometry's
    :class:`GeometryCheck` in the order they are found, which is the single-geometry order.
    """

    ss: SurfaceSet                # ring_verts index ``pts`` (snapped); poly_geom = batch geometry
    pts: np.ndarray               # snapped points of all geometries, geometry by geometry
    outs: list[GeometryCheck]
    gtypes: list[str]
    poly_start: np.ndarray        # (G + 1,) first polygon of each batch geometry
    vert_start: np.ndarray        # (G + 1,) first snapped point of each batch geometry
    normals: np.ndarray | None = None
    xy: np.ndarray | None = None  # in-plane coordinates of every ring point, once computed
    has_xy: np.ndarray | None = None  # per geometry: it had 104 candidates (see _cdt_deviation)
    mesh_parts: dict[str, Any] | None = None  # faces, face → polygon, cleaned rings (batch)

    @cached_property
    def ring_start(self) -> np.ndarray:
        return self.ss.ring_start

    def geom_of(self, p: int) -> int:
        return int(np.searchsorted(self.poly_start, p, side="right")) - 1

    def add_at(self, p: int, code: int, info: str, value: float | None = None) -> None:
        g = self.geom_of(p)
        where, path = _where(self.ss, p, self.gtypes[g])
        self.outs[g].add_at(p - int(self.poly_start[g]), code, where, info, path, value)


def check_geometries(items: list[tuple[dict[str, Any], np.ndarray]],
                     snap: float = SNAP_TOLERANCE, d2p_tol: float = PLANARITY_D2P_TOL,
                     n_tol: float = PLANARITY_N_TOL) -> list[GeometryCheck]:
    """:func:`check_geometry` of many (geometry, vertices) pairs at once, same results.

    Batching is what makes validation fast: the numpy work per building is small, so the cost
    was the fixed price of a few hundred numpy calls per geometry; here they are paid once per
    batch. Geometries with the very same rings over the very same vertex array (a MultiSurface
    and a Solid of the same LoD, as in Vienna) share the ring and polygon stage (1xx, 2xx,
    normals, triangles); only the labels and the shell checks are redone.
    """
    outs = [GeometryCheck() for _ in items]
    primary: list[int] = []
    dups: list[tuple[int, int]] = []
    seen: dict[tuple, int] = {}
    for i, ((_, vertices), ss) in enumerate(zip(items, flatten_each([g for g, _ in items]))):
        outs[i].surfaces = ss
        if ss.n_polys == 0 or len(ss.ring_verts) == 0:
            outs[i].add(902, "", "geometry has no surface")
            continue
        key = (id(vertices), ss.ring_verts.tobytes(), ss.ring_len.tobytes(),
               ss.ring_poly.tobytes(), ss.n_polys)
        if key in seen:
            dups.append((i, seen[key]))
        else:
            seen[key] = i
            primary.append(i)
    shells: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    if primary:
        b = _batch(items, outs, primary, snap)
        bad = _polygon_checks(b, d2p_tol, n_tol)
        shells = _distribute(b, primary, bad)
    for i, j in dups:
        shells[i] = (shells[j][0], shells[j][1], _reuse(outs[i], outs[j], outs[i].surfaces,
                                                        items[i][0].get("type", "")))
    entries = [(i, *shells[i]) for i in sorted(shells)
               if items[i][0].get("type", "") in SOLID_TYPES + MULTISOLID_TYPES
               + ("CompositeSurface",)]
    if entries:
        _check_shells(entries, outs, [items[i][0].get("type", "") for i in range(len(items))],
                      b.pts)
    return outs


def _batch(items: list[tuple[dict[str, Any], np.ndarray]], outs: list[GeometryCheck],
           primary: list[int], snap: float) -> _Batch:
    """Concatenate the primary geometries' polygons and snap each geometry's points."""
    arrays: dict[int, int] = {}
    vlist: list[np.ndarray] = []
    voff = [0]
    for i in primary:
        v = items[i][1]
        if id(v) not in arrays:
            arrays[id(v)] = len(vlist)
            vlist.append(np.asarray(v, dtype=np.float64).reshape(-1, 3))
            voff.append(voff[-1] + len(vlist[-1]))
    verts = np.concatenate(vlist)
    sss = [outs[i].surfaces for i in primary]
    nrv = np.array([len(s.ring_verts) for s in sss])
    npo = np.array([s.n_polys for s in sss])
    poly_start = np.concatenate([[0], np.cumsum(npo)])
    ring_off = np.repeat(poly_start[:-1], [len(s.ring_len) for s in sss])
    gv = np.repeat(np.arange(len(sss)), nrv)
    rv_in = np.concatenate([s.ring_verts for s in sss]) \
        + np.repeat([voff[arrays[id(items[i][1])]] for i in primary], nrv)
    used, inv = np.unique(gv * (len(verts) + 1) + rv_in, return_inverse=True)
    used_g = used // (len(verts) + 1)
    pts, snapped = snap_groups(verts[used % (len(verts) + 1)], used_g, snap)
    pts_g = np.empty(len(pts), np.int64)
    pts_g[snapped] = used_g
    cat = lambda name: np.concatenate([getattr(s, name) for s in sss])
    ss = SurfaceSet(snapped[inv.reshape(-1)], cat("ring_len"), cat("ring_poly") + ring_off,
                    cat("poly_solid"), cat("poly_shell"), cat("poly_face"), cat("poly_sem"),
                    cat("poly_type"), np.repeat(np.arange(len(sss)), npo))
    return _Batch(ss, pts, [outs[i] for i in primary],
                  [items[i][0].get("type", "") for i in primary], poly_start,
                  np.searchsorted(pts_g, np.arange(len(sss) + 1)))


def _distribute(b: _Batch, primary: list[int], bad: np.ndarray
                ) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per-geometry normals, masks and mesh parts out of the batch; returns, per item, the
    (faces in batch point indices, face → local polygon, bad-polygon mask) for the shells."""
    mp = b.mesh_parts
    faces, fpoly, rings = mp["faces"], mp["face_poly"], mp["rings"]
    fb = np.searchsorted(fpoly, b.poly_start)
    rb = np.searchsorted(rings.ring_poly, b.poly_start)
    cvb = np.concatenate([[0], np.cumsum(rings.ring_len)])[rb]
    out: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    for k, i in enumerate(primary):
        o, ss = b.outs[k], b.outs[k].surfaces
        p0, p1, v0 = int(b.poly_start[k]), int(b.poly_start[k + 1]), int(b.vert_start[k])
        o.normals, o.poly_ok = b.normals[p0:p1], ~bad[p0:p1]
        f, fp = faces[fb[k]:fb[k + 1]], fpoly[fb[k]:fb[k + 1]] - p0
        o.mesh_parts = {"vertices": b.pts[v0:int(b.vert_start[k + 1])], "faces": f - v0,
                        "face_poly": fp,
                        "rings": SurfaceSet(rings.ring_verts[cvb[k]:cvb[k + 1]] - v0,
                                            rings.ring_len[rb[k]:rb[k + 1]],
                                            rings.ring_poly[rb[k]:rb[k + 1]] - p0,
                                            ss.poly_solid, ss.poly_shell, ss.poly_face,
                                            ss.poly_sem, ss.poly_type, ss.poly_geom)}
        out[i] = (f, fp, bad[p0:p1].copy())
    return out


def _reuse(out: GeometryCheck, done: GeometryCheck, ss: SurfaceSet, gtype: str) -> np.ndarray:
    """The ring/polygon stage of ``done`` (same rings) relabelled for this geometry."""
    for i, p in done.poly_errors:
        where, path = _where(ss, p, gtype)
        out.errors.append({**done.errors[i], "id": where, "surface": path})
        out.poly_errors.append((len(out.errors) - 1, p))
    out.normals, out.poly_ok = done.normals, done.poly_ok
    mp = done.mesh_parts
    r = mp["rings"]
    out.mesh_parts = {**mp, "rings": SurfaceSet(r.ring_verts, r.ring_len, r.ring_poly,
                                                ss.poly_solid, ss.poly_shell, ss.poly_face,
                                                ss.poly_sem, ss.poly_type, ss.poly_geom)}
    return ~done.poly_ok


def _polygon_checks(b: _Batch, d2p_tol: float, n_tol: float) -> np.ndarray:
    """101-104, 2xx, fitted normals and the triangulation; returns the bad-polygon mask."""
    ss, pts_unique = b.ss, b.pts
    rv = ss.ring_verts
    start, ring_of, nxt = _ring_index(ss)
    n_polys = ss.n_polys
    bad = np.zeros(n_polys, bool)

    # 102: consecutive points the same after snapping (the ring is cyclic); then 101
    dup = rv == rv[nxt]
    dup_ring = np.bincount(ring_of[dup], minlength=len(ss.ring_len)) > 0
    keep = ~dup
    clean_len = np.bincount(ring_of[keep], minlength=len(ss.ring_len))
    first_ring = np.full(n_polys, -1)
    first_ring[ss.ring_poly[::-1]] = np.arange(len(ss.ring_poly))[::-1]
    for r in np.flatnonzero(dup_ring).tolist():
        p = int(ss.ring_poly[r])
        b.add_at(p, 102, f"ring {r - int(first_ring[p])}")
        bad[p] = True
    for r in np.flatnonzero(clean_len < 3).tolist():
        p = int(ss.ring_poly[r])
        b.add_at(p, 101, f"{int(clean_len[r])} distinct points")
        bad[p] = True

    pts = pts_unique[rv]
    _, normal, worst = _plane_fit(pts, ss.ring_poly[ring_of], n_polys)
    b.normals = _orient(normal, pts_unique, ss, rv, start)
    _check_simple(b, pts, ring_of, bad)
    _check_rings(b, pts, start, bad)
    # 203 planarity (distance to the fitted plane), then 204 (triangle normals)
    non_planar = ~bad & (worst > d2p_tol)
    for p in np.flatnonzero(non_planar).tolist():
        b.add_at(p, 203, f"distance to plane {worst[p]:.4f} m > {d2p_tol}", worst[p])
    bad |= non_planar
    long_enough = clean_len >= 3
    clean_rv = rv[keep][np.repeat(long_enough, clean_len)]
    faces, fpoly = triangulate_rings(pts_unique, clean_rv, clean_len[long_enough],
                                     ss.ring_poly[long_enough], n_polys)
    b.mesh_parts = {"faces": faces, "face_poly": fpoly,
                    "rings": SurfaceSet(clean_rv, clean_len[long_enough],
                                        ss.ring_poly[long_enough])}
    _check_normals(b, faces, fpoly, bad, n_tol)
    return bad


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


def _project(b: _Batch, pts: np.ndarray, ring_of: np.ndarray) -> np.ndarray:
    """2-D coordinates of every ring point in its polygon's fitted plane."""
    ss = b.ss
    u, v, _ = plane_frames(b.normals)
    pp = ss.ring_poly[ring_of]
    # bincount sums in input order like np.add.at (same values), at a fraction of its cost
    ctr = np.stack([np.bincount(pp, pts[:, k], ss.n_polys) for k in range(3)], axis=1)
    ctr /= np.maximum(np.bincount(pp, minlength=ss.n_polys), 1)[:, None]
    d = pts - ctr[pp]
    return np.stack([np.einsum("ij,ij->i", d, u[pp]), np.einsum("ij,ij->i", d, v[pp])], axis=1)


def _check_simple(b: _Batch, pts: np.ndarray, ring_of: np.ndarray, bad: np.ndarray) -> None:
    """104: a ring (projected in its plane) that intersects or touches itself."""
    ss = b.ss
    cand = np.flatnonzero((ss.ring_len >= 4) & ~bad[ss.ring_poly])
    b.has_xy = np.bincount(ss.poly_geom[ss.ring_poly[cand]], minlength=len(b.outs)) > 0
    if len(cand) == 0:
        return
    xy = _project(b, pts, ring_of)
    b.xy = xy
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
        b.add_at(p, 104, "ring intersects itself")
        bad[p] = True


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


def _check_rings(b: _Batch, pts: np.ndarray, start: np.ndarray, bad: np.ndarray) -> None:
    """201/202/206/207/208 for polygons with interior rings (shapely, in the polygon's plane)."""
    ss = b.ss
    nr = np.bincount(ss.ring_poly, minlength=ss.n_polys)
    multi = np.flatnonzero((nr > 1) & ~bad)
    if len(multi) == 0:
        return
    xy = b.xy
    if xy is None:
        xy = _project(b, pts, np.repeat(np.arange(len(ss.ring_len)), ss.ring_len))
    first = np.searchsorted(ss.ring_poly, multi)
    for p, r0 in zip(multi.tolist(), first.tolist()):
        geo = [xy[start[r]:start[r] + ss.ring_len[r]] for r in range(r0, r0 + int(nr[p]))]
        code, info = _ring_relations(geo)
        if code:
            b.add_at(p, code, info)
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


def _check_normals(b: _Batch, faces: np.ndarray, fpoly: np.ndarray, bad: np.ndarray,
                   n_tol: float) -> None:
    """204: a triangle of the polygon's triangulation deviates > n_tol from its normal."""
    if len(faces) == 0:
        return
    pts = b.pts
    a, bb, c = pts[faces[:, 0]], pts[faces[:, 1]], pts[faces[:, 2]]
    cr = cross(bb - a, c - a)
    ln = np.linalg.norm(cr, axis=1)
    ok = ln > 2e-12 * np.maximum(np.einsum("ij,ij->i", bb - a, bb - a), 1e-300) + 1e-12
    cosang = np.einsum("ij,ij->i", cr, b.normals[fpoly]) / np.where(ln > 0, ln, 1)
    dev = ok & (cosang < np.cos(np.radians(n_tol)))
    worst = np.zeros(b.ss.n_polys)
    np.maximum.at(worst, fpoly[dev], np.degrees(np.arccos(np.clip(cosang[dev], -1, 1))))
    for p in np.flatnonzero((worst > 0) & ~bad).tolist():
        worst[p] = _cdt_deviation(b, p)
        if worst[p] <= n_tol:
            continue
        b.add_at(p, 204, f"triangle normal deviates {worst[p]:.1f}° > {n_tol}°", worst[p])
        bad[p] = True


def _cdt_deviation(b: _Batch, p: int) -> float:
    """Largest triangle-normal deviation (degrees) of a constrained Delaunay triangulation.

    Earcut may cut a long thin polygon into needle triangles whose normals swing with
    millimetre noise; val3dity triangulates with a CDT, which avoids them, so a polygon flagged
    on the earcut triangles is re-checked on its CDT before it is reported. (A geometry whose
    rings had no 104 candidate has no plane coordinates: reported as before, 180°.)
    """
    ss = b.ss
    xy = b.xy if b.has_xy is not None and b.has_xy[b.geom_of(p)] else None
    rings = range(*np.searchsorted(ss.ring_poly, [p, p + 1]).tolist())
    start = b.ring_start
    rv = ss.ring_verts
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
    return 0.0 if len(f) == 0 else _max_deviation(b.pts, f, b.normals[p])


def _max_deviation(pts: np.ndarray, f: np.ndarray, normal: np.ndarray) -> float:
    a, b, c = pts[f[:, 0]], pts[f[:, 1]], pts[f[:, 2]]
    cr = cross(b - a, c - a)
    ln = np.linalg.norm(cr, axis=1)
    ok = ln > 1e-12
    cosang = np.abs(cr[ok] @ normal) / ln[ok]
    return float(np.degrees(np.arccos(np.clip(cosang, -1, 1))).max()) if ok.any() else 0.0


_SHELL_KEY = 1 << 40  # batch entry * _SHELL_KEY + solid * 100000 + shell: one key per shell


def _check_shells(entries: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]],
                  outs: list[GeometryCheck], gtypes: list[str], pts: np.ndarray) -> None:
    """301, 305, 302, 303, 307, 405 per shell whose polygons are all valid, for every shell of
    every (item, faces in batch point indices, face → local polygon, bad mask) entry at once."""
    sss = [outs[i].surfaces for i, *_ in entries]
    npo = np.array([s.n_polys for s in sss])
    p_off = np.concatenate([[0], np.cumsum(npo)])
    cat = lambda name: np.concatenate([getattr(s, name) for s in sss])
    psolid, pshell = cat("poly_solid"), cat("poly_shell")
    key = np.repeat(np.arange(len(sss)), npo) * _SHELL_KEY + psolid * 100000 + pshell
    keys, p0, shell_of_poly = np.unique(key, return_index=True, return_inverse=True)
    shell_of_poly = shell_of_poly.reshape(-1)
    n_sh = len(keys)
    entry = keys // _SHELL_KEY
    gt = [gtypes[entries[k][0]] for k in entry.tolist()]
    is_solid = np.array([g in SOLID_TYPES + MULTISOLID_TYPES for g in gt], bool)
    bad = np.concatenate([e[3] for e in entries])
    shell_bad = np.bincount(shell_of_poly[bad], minlength=n_sh) > 0
    n_poly_sh = np.bincount(shell_of_poly, minlength=n_sh)
    few = ~shell_bad & is_solid & (n_poly_sh < 4)
    active = ~shell_bad & ~few
    f = np.concatenate([e[1] for e in entries])
    fs = shell_of_poly[np.concatenate([e[2] + o for e, o in zip(entries, p_off)])]
    keep = active[fs]
    t = _topology(pts, f[keep], fs[keep], n_sh)
    # exterior shells (index 0) must enclose a positive volume, interior ones a negative one
    t["wrong"] = np.where(pshell[p0] == 0, t["vol"] < 0, t["vol"] > 0)
    n_faces = np.bincount(fs[keep], minlength=n_sh)
    report = few | (active & ((n_faces == 0) | (t["n_comp"] > 1) | (is_solid & (t["open"] > 0))
                              | t["nm"] | (t["n307"] > 0) | t["wrong"]))
    for s in np.flatnonzero(report).tolist():
        out, q = outs[entries[int(entry[s])][0]], int(p0[s])
        label = (f"solid={int(psolid[q])}|shell={int(pshell[q])}" if gt[s] in MULTISOLID_TYPES
                 else f"shell={int(pshell[q])}")
        if few[s]:
            out.add(301, label, f"{int(n_poly_sh[s])} polygons")
        elif n_faces[s] == 0:
            out.add(902, label, "shell without usable polygons")
        elif t["n_comp"][s] > 1:
            out.add(305, label, f"{int(t['n_comp'][s])} connected components")
        else:
            _shell_errors(out, label, {k: v[s] for k, v in t.items()}, bool(is_solid[s]),
                          int(pshell[q]))


def _shell_errors(out: GeometryCheck, label: str, t: dict[str, Any], is_solid: bool,
                  shell_index: int) -> None:
    """302, then 303 or 307 or 405 of one connected shell, from its :func:`_topology` row."""
    if is_solid and t["open"] > 0:
        out.add(302, label, f"{int(t['open'])} edges with one face")
    if t["nm"]:
        out.add(303, label, f"{int(t['many'])} edges with > 2 faces or a vertex "
                "where separate fans meet")
    elif t["n307"] > 0:
        out.add(307, label, f"{int(t['n307'])} edges used twice in the same direction")
    elif is_solid and t["open"] == 0 and t["wrong"]:
        vol = float(t["vol"])
        out.add(405, label, f"signed volume {vol:.3f}: normals point "
                f"{'inwards' if shell_index == 0 else 'outwards'}")


def _topology(pts: np.ndarray, f: np.ndarray, fs: np.ndarray, n_sh: int) -> dict[str, Any]:
    """Per shell: connected components, open / over-used edges, non-manifold vertices, edges
    used twice in one direction, signed volume (405 when its sign is wrong).

    Each shell gets its own vertex nodes (a point shared by two shells is two nodes), so all
    shells are one graph whose components and edge counts never mix shells.
    """
    if len(f) == 0:
        z = np.zeros(n_sh, np.int64)
        return {"n_comp": z, "open": z, "many": z, "nm": z > 0, "n307": z, "vol": z * 0.0}
    n = len(pts) + 1
    nodes, node_of = np.unique(fs[:, None] * n + f, return_inverse=True)
    node_shell = nodes // n
    fn = node_of.reshape(-1, 3)
    nn = len(nodes) + 1
    e = np.stack([fn[:, [0, 1]], fn[:, [1, 2]], fn[:, [2, 0]]], axis=1).reshape(-1, 2)
    lo, hi = np.minimum(e[:, 0], e[:, 1]), np.maximum(e[:, 0], e[:, 1])
    uniq, inv, cnt = np.unique(lo * nn + hi, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    edges = np.stack([uniq // nn, uniq % nn], axis=1)
    edge_shell = node_shell[edges[:, 0]]
    comp = vertex_components(len(nodes), edges)
    n_comp = np.bincount(node_shell[comp == np.arange(len(nodes))], minlength=n_sh)
    n_open = np.bincount(edge_shell, cnt == 1, n_sh).astype(np.int64)
    many = np.bincount(edge_shell, cnt > 2, n_sh).astype(np.int64)
    nm = (many > 0) | _non_manifold_shells(fn, edges, inv, node_shell, n_sh)
    fwd = np.bincount(inv, weights=(e[:, 0] == lo).astype(np.int64), minlength=len(uniq))
    n307 = np.bincount(edge_shell, (cnt == 2) & (fwd != 1), n_sh).astype(np.int64)
    vol = _signed_volumes(pts, f, fs, n_sh)
    return {"n_comp": n_comp, "open": n_open, "many": many, "nm": nm, "n307": n307,
            "vol": vol}


def _signed_volumes(pts: np.ndarray, f: np.ndarray, fs: np.ndarray, n_sh: int) -> np.ndarray:
    """Signed volume of every shell (divergence theorem about the mean of its first corners)."""
    a, b, c = pts[f[:, 0]], pts[f[:, 1]], pts[f[:, 2]]
    cnt = np.maximum(np.bincount(fs, minlength=n_sh), 1)
    m = np.stack([np.bincount(fs, a[:, k], n_sh) for k in range(3)], axis=1) / cnt[:, None]
    mf = m[fs]
    return np.bincount(fs, np.einsum("ij,ij->i", a - mf, cross(b - mf, c - mf)), n_sh) / 6


def _non_manifold_shells(f: np.ndarray, edges: np.ndarray, inv: np.ndarray,
                         node_shell: np.ndarray, n_sh: int) -> np.ndarray:
    """Per shell, whether some vertex has incident faces forming more than one fan.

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
    multi = np.flatnonzero(np.bincount(owner, minlength=len(node_shell)) > 1)
    return np.bincount(node_shell[multi], minlength=n_sh) > 0
