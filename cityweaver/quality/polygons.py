"""val3dity's ring and polygon checks (1xx, 2xx) of a batch of geometries, vectorised.

As in val3dity, checks are hierarchical: a polygon gets the first test it fails, in val3dity
2.6.0's order (see :func:`polygon_checks`), and 204 is tested only in shells whose every
polygon passed the others. Every valid polygon is triangulated by a constrained Delaunay
triangulation in its plane (val3dity's); the fitted normals and those triangles are kept in
the batch for the shell checks, 601, the LoD2.0 findings and the BMQI mesh.
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import shapely

from cityweaver.geometry.mesh import SNAP_TOLERANCE
from cityweaver.geometry.surfaces import SurfaceSet
from cityweaver.geometry.triangulate import (
    cdt_rings,
    cross,
    newell_normals,
    plane_frames,
    signed_area,
    triangulate_rings,
)
from cityweaver.quality.records import CheckBatch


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


def polygon_checks(b: CheckBatch, d2p_tol: float, n_tol: float) -> np.ndarray:
    """101-104, 2xx, fitted normals and the triangulation; returns the bad-polygon mask.

    Polygon by polygon in val3dity's order, the first failing test wins: 101 (a ring of fewer
    than 3 points), 102 (consecutive points the same after snapping), 104 for a triangle whose
    points are collinear, 203 (distance to the fitted plane), 104 (a projected ring not
    simple), 208, then GEOS's validity of the projected polygon (201, 202, 205, 206, 207).
    Every polygon that passes is triangulated by a constrained Delaunay triangulation in its
    plane, as val3dity does; those triangles are the ones 204 and the shell checks use.
    """
    ss, pts_unique = b.ss, b.pts
    rv = ss.ring_verts
    start, ring_of, nxt = _ring_index(ss)
    n_polys, n_rings = ss.n_polys, len(ss.ring_len)
    bad = np.zeros(n_polys, bool)
    first_ring = np.full(n_polys, -1)
    first_ring[ss.ring_poly[::-1]] = np.arange(n_rings)[::-1]
    nr = np.bincount(ss.ring_poly, minlength=n_polys)

    # 101 (a ring of fewer than 3 points as read), else 102 (consecutive points the same)
    dup = rv == rv[nxt]
    dup_ring = np.bincount(ring_of[dup], minlength=n_rings) > 0
    for code, rings in ((101, ss.ring_len < 3), (102, dup_ring)):
        for r in np.flatnonzero(rings).tolist():
            p = int(ss.ring_poly[r])
            if not bad[p]:
                info = (f"ring {r - int(first_ring[p])}" + (
                    f": {int(ss.ring_len[r])} points" if code == 101 else ""))
                b.add_at(p, code, info)
                bad[p] = True
    keep = ~dup
    clean_len = np.bincount(ring_of[keep], minlength=n_rings)

    pts = pts_unique[rv]
    _, normal, worst = _plane_fit(pts, ss.ring_poly[ring_of], n_polys)
    b.normals = _orient(normal, pts_unique, ss, rv, start)
    ext_len = np.where(first_ring >= 0, ss.ring_len[np.maximum(first_ring, 0)], 0)
    tri = (nr == 1) & (ext_len == 3)
    t = np.flatnonzero(tri & ~bad)
    if len(t):
        s0 = start[first_ring[t]]
        col = _collinear(pts[s0], pts[s0 + 1], pts[s0 + 2])
        for p in t[col].tolist():
            b.add_at(p, 104, "outer ring (a triangle) is collapsed to a line")
            bad[p] = True
    # 203 planarity (distance to the fitted plane of all the polygon's points)
    non_planar = ~bad & ~tri & (worst > d2p_tol)
    for p in np.flatnonzero(non_planar).tolist():
        b.add_at(p, 203, f"distance to plane {worst[p]:.4f} m > {d2p_tol}", worst[p])
    bad |= non_planar
    b.xy = _project(b, pts, ring_of)
    _check_simple(b, ring_of, bad, tri)
    _check_rings(b, start, bad)

    faces, fpoly = _triangulate(b, rv, keep, clean_len, first_ring, nr, ring_of, bad)
    assert b.mesh_parts is not None  # the cleaned rings, set by _triangulate
    b.mesh_parts["faces"], b.mesh_parts["face_poly"] = faces, fpoly
    _check_normals(b, faces, fpoly, bad, n_tol)
    return bad


def _collinear(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Whether each triple of 3-D points is exactly collinear (float filter, exact fallback)."""
    u, v = b - a, c - a
    cr = cross(u, v)
    scale = np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1)
    sure_not = np.abs(cr).max(axis=1) > 1e-12 * scale
    out = np.zeros(len(a), bool)
    for i in np.flatnonzero(~sure_not).tolist():
        pa, pb, pc = ([Fraction(x) for x in q[i]] for q in (a, b, c))
        uu = [pb[k] - pa[k] for k in range(3)]
        vv = [pc[k] - pa[k] for k in range(3)]
        out[i] = (uu[1] * vv[2] == uu[2] * vv[1] and uu[2] * vv[0] == uu[0] * vv[2]
                  and uu[0] * vv[1] == uu[1] * vv[0])
    return out


def _triangulate(b: CheckBatch, rv: np.ndarray, keep: np.ndarray, clean_len: np.ndarray,
                 first_ring: np.ndarray, nr: np.ndarray, ring_of: np.ndarray,
                 bad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Triangles of every polygon, oriented like it: a constrained Delaunay triangulation in
    the plane fitted to its exterior ring (val3dity's) for the polygons without errors, earcut
    for the others (only BMQI uses those). Sets ``b.mesh_parts`` (cleaned rings)."""
    ss, pts_unique = b.ss, b.pts
    n_polys = ss.n_polys
    long_enough = clean_len >= 3
    clean_rv = rv[keep][np.repeat(long_enough, clean_len)]
    b.mesh_parts = {"rings": SurfaceSet(clean_rv, clean_len[long_enough],
                                        ss.ring_poly[long_enough])}
    good = np.flatnonzero(~bad & (first_ring >= 0))
    xy, normals = b.xy, b.normals
    assert xy is not None and normals is not None  # projected and fitted in polygon_checks
    holed = good[nr[good] > 1]
    if len(holed):  # CGAL projects a polygon with holes on the plane of its exterior ring
        xy = xy.copy()
        pp = ss.ring_poly[ring_of]
        ext = (ring_of == first_ring[pp]) & np.isin(pp, holed)
        _, n_ext, _ = _plane_fit(pts_unique[rv[ext]], pp[ext], n_polys)
        u, v, _ = plane_frames(n_ext)
        sel = np.isin(pp, holed)
        d = pts_unique[rv[sel]] - pts_unique[rv[ss.ring_start[first_ring[pp[sel]]]]]
        xy[sel] = np.stack([np.einsum("ij,ij->i", d, u[pp[sel]]),
                            np.einsum("ij,ij->i", d, v[pp[sel]])], axis=1)
    f1, p1, failed = cdt_rings(xy, rv, ss.ring_len, ss.ring_poly, good)
    other = np.zeros(n_polys, bool)
    other[bad] = True
    other[failed] = True
    rsel = long_enough & other[ss.ring_poly]
    if rsel.any():
        sub_rv = rv[keep][np.repeat(rsel, clean_len)]
        f2, p2 = triangulate_rings(pts_unique, sub_rv, clean_len[rsel], ss.ring_poly[rsel],
                                   n_polys)
        f1, p1 = np.concatenate([f1, f2]), np.concatenate([p1, p2])
    order = np.argsort(p1, kind="stable")
    faces, fpoly = f1[order], p1[order]
    if len(faces):
        a, bb, c = pts_unique[faces[:, 0]], pts_unique[faces[:, 1]], pts_unique[faces[:, 2]]
        flip = np.einsum("ij,ij->i", cross(bb - a, c - a), normals[fpoly]) < 0
        faces[flip] = faces[flip][:, [0, 2, 1]]
    return faces.astype(np.int64), fpoly.astype(np.int64)


def _orient(normal: np.ndarray, pts: np.ndarray, ss: SurfaceSet, rv: np.ndarray,
            start: np.ndarray) -> np.ndarray:
    """Flip fitted normals to agree with each polygon's exterior ring orientation (Newell)."""
    first = np.full(ss.n_polys, -1)
    first[ss.ring_poly[::-1]] = np.arange(len(ss.ring_poly))[::-1]
    has = first >= 0
    ext_rings = first[has]  # only the exterior rings' Newell normals are needed
    rl = ss.ring_len[ext_rings]
    sel = np.repeat(start[ext_rings] - np.cumsum(rl) + rl, rl) + np.arange(rl.sum())
    ext = np.zeros((ss.n_polys, 3))
    ext[has] = newell_normals(pts, rv[sel], rl)
    sign = np.where(np.einsum("ij,ij->i", ext, normal) < 0, -1.0, 1.0)
    return normal * sign[:, None]


def _project(b: CheckBatch, pts: np.ndarray, ring_of: np.ndarray) -> np.ndarray:
    """2-D coordinates of every ring point in its polygon's fitted plane."""
    ss, normals = b.ss, b.normals
    assert normals is not None  # fitted first, in polygon_checks
    u, v, _ = plane_frames(normals)
    pp = ss.ring_poly[ring_of]
    # bincount sums in input order like np.add.at (same values), at a fraction of its cost
    ctr: np.ndarray = np.stack([np.bincount(pp, pts[:, k], ss.n_polys) for k in range(3)],
                               axis=1)
    ctr /= np.maximum(np.bincount(pp, minlength=ss.n_polys), 1)[:, None]
    d = pts - ctr[pp]
    return np.stack([np.einsum("ij,ij->i", d, u[pp]), np.einsum("ij,ij->i", d, v[pp])], axis=1)


def _check_simple(b: CheckBatch, ring_of: np.ndarray, bad: np.ndarray, tri: np.ndarray) -> None:
    """104: a ring (projected in its polygon's fitted plane) that intersects or touches
    itself (triangles were tested for collinearity already)."""
    ss = b.ss
    cand = np.flatnonzero(~bad[ss.ring_poly] & ~tri[ss.ring_poly])
    if len(cand) == 0:
        return
    xy = b.xy
    assert xy is not None  # projected in polygon_checks
    cand = cand[~_strictly_convex(xy, ss, ring_of)[cand]]  # convex rings are simple
    if len(cand) == 0:
        return
    sel = np.isin(ring_of, cand)
    rings = shapely.linearrings(xy[sel], indices=np.unique(ring_of[sel], return_inverse=True)[1])
    simple = shapely.is_simple(rings)
    # consecutive points distinct in 3-D that the projection makes equal (to rounding): the
    # ring folds onto itself, which val3dity's exact is_simple() sees
    start = ss.ring_start
    pos = np.arange(len(ring_of)) - start[ring_of]
    nxt = start[ring_of] + (pos + 1) % ss.ring_len[ring_of]
    close = np.linalg.norm(xy - xy[nxt], axis=1) < 1e-9
    folded = np.bincount(ring_of[close & sel], minlength=len(ss.ring_len)) > 0
    simple &= ~folded[cand]
    for r in cand[~simple].tolist():
        p = int(ss.ring_poly[r])
        if bad[p]:
            continue
        b.add_at(p, 104, "ring self-intersects or is collapsed to a line")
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


# GEOS's validity reasons and val3dity's codes for them
_GEOS_CODES = (("Self-intersection", 201), ("Duplicate Rings", 202),
               ("Interior is disconnected", 205), ("Hole lies outside shell", 206),
               ("Holes are nested", 207), ("Nested holes", 207))


def _check_rings(b: CheckBatch, start: np.ndarray, bad: np.ndarray) -> None:
    """201/202/205/206/207, then 208, for polygons with interior rings: GEOS's validity of
    the polygon projected in its plane, read as val3dity reads it (see _ring_relations)."""
    ss = b.ss
    nr = np.bincount(ss.ring_poly, minlength=ss.n_polys)
    multi = np.flatnonzero((nr > 1) & ~bad)
    if len(multi) == 0:
        return
    xy = b.xy
    assert xy is not None  # projected in polygon_checks
    # GEOS's validity of all those polygons in one call; the rest of _ring_relations' tests
    # (a duplicated ring, which GEOS calls invalid too, then 208) only where they can apply
    rings = np.flatnonzero(np.isin(ss.ring_poly, multi))
    rl = ss.ring_len[rings]
    pt = np.repeat(start[rings] - np.cumsum(rl) + rl, rl) + np.arange(rl.sum())
    lr = shapely.linearrings(xy[pt], indices=np.repeat(np.arange(len(rings)), rl))
    polys = shapely.polygons(lr, indices=np.searchsorted(multi, ss.ring_poly[rings]))
    valid = shapely.is_valid(polys)
    # ring orientation: the sign of each ring's area (shoelace per ring)
    nxt = np.arange(len(pt)) + 1
    ends = np.cumsum(rl) - 1
    nxt[ends] = ends - rl + 1
    x, y = xy[pt, 0], xy[pt, 1]
    area = np.bincount(np.repeat(np.arange(len(rings)), rl), x * y[nxt] - y * x[nxt],
                       len(rings))
    ext = np.searchsorted(ss.ring_poly[rings], ss.ring_poly[rings])  # first ring of its polygon
    same = (np.sign(area) == np.sign(area[ext])) & (np.arange(len(rings)) != ext)
    oriented = np.bincount(np.searchsorted(multi, ss.ring_poly[rings]), same, len(multi)) > 0
    first = np.searchsorted(ss.ring_poly, multi)
    for k in np.flatnonzero(~valid | oriented).tolist():
        p, r0 = int(multi[k]), int(first[k])
        geo = [xy[start[r]:start[r] + ss.ring_len[r]] for r in range(r0, r0 + int(nr[p]))]
        code, info = _ring_relations(geo)
        if code:
            b.add_at(p, code, info)
            bad[p] = True


def _ring_relations(rings: list[np.ndarray]) -> tuple[int, str]:
    """The first ring error of a polygon with holes (0 when there is none): an interior ring
    equal to another ring (202), GEOS's reason for an invalid polygon (201, 205, 206, 207),
    then 208. val3dity tests 208 first; a hole that crosses the exterior is reported here by
    the crossing, the graver fault, whatever its orientation."""
    keys = [frozenset(map(tuple, r.tolist())) for r in rings]
    for i in range(1, len(rings)):
        for j in range(i):
            if keys[i] == keys[j]:
                what = "the exterior" if j == 0 else f"interior ring {j}"
                return 202, f"interior ring {i} duplicates {what}"
    reason = shapely.is_valid_reason(shapely.Polygon(rings[0], rings[1:]))
    if not reason.startswith("Valid Geometry"):
        return next((code for text, code in _GEOS_CODES if text in reason), 201), reason
    ea = signed_area(rings[0])
    for i in range(1, len(rings)):
        if np.sign(signed_area(rings[i])) == np.sign(ea):
            return 208, f"interior ring {i} oriented like the exterior"
    return 0, ""


def _check_normals(b: CheckBatch, faces: np.ndarray, fpoly: np.ndarray, bad: np.ndarray,
                   n_tol: float) -> None:
    """204: a triangle of a polygon's triangulation whose normal deviates more than ``n_tol``
    from the polygon's fitted normal; tested, as val3dity does, only in shells (or
    MultiSurfaces) whose every polygon passed the tests above. val3dity measures each
    triangle against the first one its CDT happens to list, which is almost always one lying
    in the polygon's plane (its values agree with these to 0.1° on the corpus); the fitted
    normal does not depend on that order. A polygon of two triangles gets the angle between
    them, which is val3dity's value whatever the order."""
    if len(faces) == 0:
        return
    ss = b.ss
    key = ss.poly_geom * (1 << 40) + ss.poly_solid * 100000 + ss.poly_shell
    _, shell = np.unique(key, return_inverse=True)
    shell = shell.reshape(-1)
    shell_bad = np.bincount(shell[bad], minlength=int(shell.max()) + 1) > 0
    pts = b.pts
    a, bb, c = pts[faces[:, 0]], pts[faces[:, 1]], pts[faces[:, 2]]
    cr = cross(bb - a, c - a)
    ln = np.linalg.norm(cr, axis=1)
    ok = ln > 1e-12 * np.maximum(np.einsum("ij,ij->i", bb - a, bb - a), 1e-300)
    normals = b.normals
    assert normals is not None  # fitted first, in polygon_checks
    cosang = np.einsum("ij,ij->i", cr, normals[fpoly]) / np.where(ln > 0, ln, 1)
    dev = np.where(ok, np.degrees(np.arccos(np.clip(cosang, -1, 1))), 0.0)
    worst = np.zeros(ss.n_polys)
    np.maximum.at(worst, fpoly, dev)
    # two triangles (a quad): val3dity's value is the angle between them, whichever is first
    n_tri = np.bincount(fpoly[ok], minlength=ss.n_polys)
    two = np.flatnonzero(n_tri[fpoly] == 2)
    two = two[ok[two]]
    if len(two):
        unit = cr[two] / ln[two][:, None]
        a0, a1 = unit[0::2], unit[1::2]
        ang = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", a0, a1), -1, 1)))
        worst[fpoly[two[0::2]]] = ang
    for p in np.flatnonzero((worst > n_tol) & ~bad & ~shell_bad[shell]).tolist():
        b.add_at(p, 204, f"triangle normal deviates {worst[p]:.1f}° > {n_tol}°", worst[p])
        bad[p] = True
