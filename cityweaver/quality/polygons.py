"""val3dity's ring and polygon checks (1xx, 2xx) of a batch of geometries, vectorised.

As in val3dity, checks are hierarchical: a polygon with a ring error (1xx) is not tested for
planarity (2xx). The fitted normals and the in-plane triangulation computed on the way are kept
in the batch for the LoD2.0 findings and the BMQI mesh.
"""

from __future__ import annotations

import numpy as np
import shapely

from cityweaver.geometry.mesh import SNAP_TOLERANCE
from cityweaver.geometry.surfaces import SurfaceSet
from cityweaver.geometry.triangulate import cross, newell_normals, plane_frames, triangulate_rings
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
    first = np.full(ss.n_polys, -1)
    first[ss.ring_poly[::-1]] = np.arange(len(ss.ring_poly))[::-1]
    nw = newell_normals(pts, rv, ss.ring_len)
    ext = nw[np.maximum(first, 0)]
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


def _check_simple(b: CheckBatch, pts: np.ndarray, ring_of: np.ndarray, bad: np.ndarray) -> None:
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


def _check_rings(b: CheckBatch, pts: np.ndarray, start: np.ndarray, bad: np.ndarray) -> None:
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
    for p, r0 in zip(multi.tolist(), first.tolist(), strict=True):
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


def _check_normals(b: CheckBatch, faces: np.ndarray, fpoly: np.ndarray, bad: np.ndarray,
                   n_tol: float) -> None:
    """204: a triangle of the polygon's triangulation deviates > n_tol from its normal."""
    if len(faces) == 0:
        return
    pts = b.pts
    a, bb, c = pts[faces[:, 0]], pts[faces[:, 1]], pts[faces[:, 2]]
    cr = cross(bb - a, c - a)
    ln = np.linalg.norm(cr, axis=1)
    ok = ln > 2e-12 * np.maximum(np.einsum("ij,ij->i", bb - a, bb - a), 1e-300) + 1e-12
    normals = b.normals
    assert normals is not None
    cosang = np.einsum("ij,ij->i", cr, normals[fpoly]) / np.where(ln > 0, ln, 1)
    dev = ok & (cosang < np.cos(np.radians(n_tol)))
    worst = np.zeros(b.ss.n_polys)
    np.maximum.at(worst, fpoly[dev], np.degrees(np.arccos(np.clip(cosang[dev], -1, 1))))
    for p in np.flatnonzero((worst > 0) & ~bad).tolist():
        worst[p] = _cdt_deviation(b, p)
        if worst[p] <= n_tol:
            continue
        b.add_at(p, 204, f"triangle normal deviates {worst[p]:.1f}° > {n_tol}°", worst[p])
        bad[p] = True


def _cdt_deviation(b: CheckBatch, p: int) -> float:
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
                      np.concatenate(idx).tolist(), strict=True))
    coords = shapely.get_coordinates(tri.geoms if hasattr(tri, "geoms") else [tri])
    n_tri = len(coords) // 4
    ids = [lookup.get(c) for c in map(tuple, coords.reshape(-1, 4, 2)[:, :3].reshape(-1, 2)
                                      .tolist())]
    if n_tri == 0 or any(i is None for i in ids):
        return 180.0
    f = np.asarray(ids, dtype=np.int64).reshape(-1, 3)
    normals = b.normals
    assert normals is not None
    return 0.0 if len(f) == 0 else _max_deviation(b.pts, f, normals[p])


def _max_deviation(pts: np.ndarray, f: np.ndarray, normal: np.ndarray) -> float:
    a, b, c = pts[f[:, 0]], pts[f[:, 1]], pts[f[:, 2]]
    cr = cross(b - a, c - a)
    ln = np.linalg.norm(cr, axis=1)
    ok = ln > 1e-12
    cosang = np.abs(cr[ok] @ normal) / ln[ok]
    return float(np.degrees(np.arccos(np.clip(cosang, -1, 1))).max()) if ok.any() else 0.0
