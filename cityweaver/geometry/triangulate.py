"""Triangulate planar polygons with holes in their own plane.

Each polygon gets an orthonormal frame (u, v, n) from its Newell normal n, its rings are
expressed in (u, v) around the exterior's centroid (so large projected coordinates lose no
precision) and earcut triangulates them. Two shapes are handled without earcut, vectorised,
because they are most of a LoD2 building: triangles (kept as they are) and hole-less quads
(split along the diagonal that keeps both halves' area positive and largest, which also avoids
zero-area halves where a quad has a collinear vertex). Every output triangle is oriented like its
source polygon (its normal points the way the polygon's Newell normal does).
"""

from __future__ import annotations

import mapbox_earcut
import numpy as np


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (n, 3) arrays; np.cross costs ~10x more on small arrays
    (it moves axes around on every call), and it is called on every building."""
    out = np.empty((max(len(a), len(b)), 3))
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    np.subtract(a1 * b2, a2 * b1, out=out[:, 0])
    np.subtract(a2 * b0, a0 * b2, out=out[:, 1])
    np.subtract(a0 * b1, a1 * b0, out=out[:, 2])
    return out


def newell_normals(points: np.ndarray, ring_verts: np.ndarray, ring_len: np.ndarray
                   ) -> np.ndarray:
    """Unnormalised Newell normal of every ring (length = twice the ring's area)."""
    if len(ring_len) == 0:
        return np.zeros((0, 3))
    start = np.concatenate([[0], np.cumsum(ring_len)[:-1]])
    ring_of = np.repeat(np.arange(len(ring_len)), ring_len)
    pos = np.arange(len(ring_verts)) - start[ring_of]
    nxt = start[ring_of] + (pos + 1) % ring_len[ring_of]
    # an empty ring (damaged input) has no vertex to use its centre: no division by zero
    centre = np.add.reduceat(points[ring_verts], start, axis=0) / np.maximum(ring_len, 1)[:, None]
    a = points[ring_verts] - centre[ring_of]
    b = points[ring_verts[nxt]] - centre[ring_of]
    return np.add.reduceat(cross(a, b), start, axis=0)


def plane_frames(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Right-handed orthonormal (u, v, n) per normal; zero normals get an arbitrary frame."""
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    n = np.where(length > 0, normals / np.where(length > 0, length, 1), [0.0, 0.0, 1.0])
    helper = np.where(np.abs(n[:, 2:3]) < 0.9, [0.0, 0.0, 1.0], [1.0, 0.0, 0.0])
    u = cross(n, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u, cross(n, u), n


def _earcut(xy: np.ndarray, ring_len: np.ndarray) -> np.ndarray:
    ends = np.cumsum(ring_len).astype(np.uint32)
    return np.asarray(mapbox_earcut.triangulate_float64(xy, ends), dtype=np.int64).reshape(-1, 3)


def triangulate_polygon(rings: list[np.ndarray] | np.ndarray) -> np.ndarray:
    """Triangles (t, 3) of one planar 3D polygon given as [exterior, hole, ...] point arrays.

    Indices refer to the rings' points concatenated in order. Rings must not repeat their first
    point at the end.
    """
    if isinstance(rings, np.ndarray):
        rings = [rings]
    pts = np.concatenate([np.asarray(r, dtype=np.float64).reshape(-1, 3) for r in rings])
    lens = np.array([len(r) for r in rings], dtype=np.int64)
    faces, _ = triangulate_rings(pts, np.arange(len(pts)), lens,
                                 np.zeros(len(lens), np.int64), 1)
    return faces


def signed_area(xy: np.ndarray) -> float:
    """The signed area of an open ring of 2-d points (k, 2): positive when anticlockwise
    (the shoelace formula; the validator's ring orientation and the roof kernel's faces)."""
    x, y = xy[:, 0], xy[:, 1]
    x1, y1 = np.concatenate([x[1:], x[:1]]), np.concatenate([y[1:], y[:1]])
    return 0.5 * float(np.sum(x * y1 - x1 * y))


def _signed_area2(points: np.ndarray, tri: np.ndarray, n: np.ndarray) -> np.ndarray:
    a, b, c = points[tri[:, 0]], points[tri[:, 1]], points[tri[:, 2]]
    return np.einsum("ij,ij->i", cross(b - a, c - a), n)


def _quads(points: np.ndarray, q: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split quads (k, 4) along the better diagonal; returns (2k, 3) triangles and an ok mask."""
    a1 = np.stack([q[:, [0, 1, 2]], q[:, [0, 2, 3]]], axis=1)
    b1 = np.stack([q[:, [0, 1, 3]], q[:, [1, 2, 3]]], axis=1)
    sa = np.minimum(_signed_area2(points, a1[:, 0], n), _signed_area2(points, a1[:, 1], n))
    sb = np.minimum(_signed_area2(points, b1[:, 0], n), _signed_area2(points, b1[:, 1], n))
    tris = np.where((sa >= sb)[:, None, None], a1, b1)
    return tris, np.maximum(sa, sb) > 0


def triangulate_rings(points: np.ndarray, ring_verts: np.ndarray, ring_len: np.ndarray,
                      ring_poly: np.ndarray, n_polys: int) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate every polygon; returns faces (m, 3) into ``points`` and face → polygon.

    Rings of one polygon must be contiguous, exterior first. Rings with < 3 points are skipped.
    """
    if len(ring_len) == 0:
        return np.zeros((0, 3), np.int64), np.zeros(0, np.int64)
    start = np.concatenate([[0], np.cumsum(ring_len)[:-1]])
    first_ring = np.full(n_polys, -1, np.int64)
    first_ring[ring_poly[::-1]] = np.arange(len(ring_poly))[::-1]
    nrings = np.bincount(ring_poly, minlength=n_polys)
    has = first_ring >= 0
    normal = np.zeros((n_polys, 3))
    ext = first_ring[has]
    normal[has] = newell_normals(points, ring_verts, ring_len)[ext]
    ext_len = np.zeros(n_polys, np.int64)
    ext_len[has] = ring_len[ext]

    out_f: list[np.ndarray] = []
    out_p: list[np.ndarray] = []
    tri = np.flatnonzero(has & (nrings == 1) & (ext_len == 3))
    if len(tri):
        s = start[first_ring[tri]]
        out_f.append(ring_verts[s[:, None] + np.arange(3)])
        out_p.append(tri)
    quad = np.flatnonzero(has & (nrings == 1) & (ext_len == 4))
    rest_mask = has & ~((nrings == 1) & ((ext_len == 3) | (ext_len == 4))) & (ext_len >= 3)
    if len(quad):
        s = start[first_ring[quad]]
        tris, ok = _quads(points, ring_verts[s[:, None] + np.arange(4)], normal[quad])
        out_f.append(tris[ok].reshape(-1, 3))
        out_p.append(np.repeat(quad[ok], 2))
        rest_mask[quad[~ok]] = True
    rest = np.flatnonzero(rest_mask)
    if len(rest):
        f, p = _earcut_polys(points, ring_verts, ring_len, ring_poly, start, normal, rest)
        out_f.append(f)
        out_p.append(p)
    faces = np.concatenate(out_f) if out_f else np.zeros((0, 3), np.int64)
    fpoly = np.concatenate(out_p) if out_p else np.zeros(0, np.int64)
    order = np.argsort(fpoly, kind="stable")
    faces, fpoly = faces[order], fpoly[order]
    flip = _signed_area2(points, faces, normal[fpoly]) < 0
    faces[flip] = faces[flip][:, [0, 2, 1]]
    return faces.astype(np.int64), fpoly.astype(np.int64)


def _earcut_polys(points: np.ndarray, ring_verts: np.ndarray, ring_len: np.ndarray,
                  ring_poly: np.ndarray, start: np.ndarray, normal: np.ndarray,
                  polys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Earcut the given polygons in their planes.

    The in-plane coordinates of all their rings are computed in one batch (centred on each
    polygon's first ring, as before); the per-polygon Python loop only slices and calls earcut.
    """
    sel_p = np.zeros(len(normal), bool)
    sel_p[polys] = True
    ring_sel = sel_p[ring_poly] & (ring_len >= 3)
    if not ring_sel.any():
        return np.zeros((0, 3), np.int64), np.zeros(0, np.int64)
    rings = np.flatnonzero(ring_sel)
    rl = ring_len[rings]
    rp = ring_poly[rings]
    idx = ring_verts[_ring_points(start[rings], rl)]
    # first selected ring of each polygon: its points centre the polygon's frame
    first = np.flatnonzero(np.r_[True, rp[1:] != rp[:-1]])
    polys_in = rp[first]
    vstart = np.concatenate([[0], np.cumsum(rl)[:-1]])
    pts = points[idx]
    ext_len = rl[first]
    centre = np.add.reduceat(pts[_ring_points(vstart[first], ext_len)],
                             np.concatenate([[0], np.cumsum(ext_len)[:-1]]), axis=0) \
        / ext_len[:, None]
    u, v, _ = plane_frames(normal[polys_in])
    poly_of_v = np.repeat(np.arange(len(first)), np.add.reduceat(rl, first))
    d = pts - centre[poly_of_v]
    xy = np.stack([np.einsum("ij,ij->i", d, u[poly_of_v]),
                   np.einsum("ij,ij->i", d, v[poly_of_v])], axis=1)
    bounds = np.concatenate([vstart[first], [len(idx)]])
    # ring ends relative to their polygon's first point, made once for all polygons
    ends = (np.cumsum(rl) - np.repeat(bounds[:-1], np.diff(np.append(first, len(rings))))
            ).astype(np.uint32)
    rb = np.append(first, len(rings)).tolist()
    vb = bounds.tolist()
    tris = [mapbox_earcut.triangulate_float64(xy[vb[k]:vb[k + 1]], ends[rb[k]:rb[k + 1]])
            for k in range(len(first))]
    n_idx = np.array([len(t) for t in tris], dtype=np.int64)
    if n_idx.sum() == 0:
        return np.zeros((0, 3), np.int64), np.zeros(0, np.int64)
    local = np.concatenate(tris).astype(np.int64) + np.repeat(bounds[:-1], n_idx)
    return idx[local].reshape(-1, 3), np.repeat(polys_in, n_idx // 3)


def _ring_points(start: np.ndarray, length: np.ndarray) -> np.ndarray:
    """Indices start[i] .. start[i] + length[i] - 1 of every ring, concatenated."""
    return np.repeat(start - np.cumsum(length) + length, length) + np.arange(length.sum())


def _orient2(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    return (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])


def _incircle(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray) -> np.ndarray:
    """> 0 when d is inside the circle through a, b, c (counter-clockwise), < 0 outside."""
    ad, bd, cd = a - d, b - d, c - d
    la, lb, lc = (ad * ad).sum(1), (bd * bd).sum(1), (cd * cd).sum(1)
    return (ad[:, 0] * (bd[:, 1] * lc - lb * cd[:, 1])
            - ad[:, 1] * (bd[:, 0] * lc - lb * cd[:, 0])
            + la * (bd[:, 0] * cd[:, 1] - bd[:, 1] * cd[:, 0]))


def cdt_rings(xy: np.ndarray, ring_verts: np.ndarray, ring_len: np.ndarray,
              ring_poly: np.ndarray, polys: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                 np.ndarray]:
    """Constrained Delaunay triangulation of the given polygons in their planes, as val3dity
    triangulates (CGAL's CDT of the projected rings, every ring vertex kept, even one lying
    exactly on the line between its neighbours).

    ``xy`` are the in-plane coordinates of every ring point (aligned with ``ring_verts``; any
    similarity of the plane gives the same triangulation). Returns (faces (m, 3) of
    ``ring_verts`` values, face → polygon, polygons that could not be triangulated). Triangles
    are kept as they are, quads get their Delaunay diagonal (vectorised), everything else goes
    through GEOS's constrained Delaunay triangulation in one vectorised call. Faces are not
    oriented yet (see :func:`triangulate_rings` for orienting them like their polygon).
    """
    n_polys = int(ring_poly.max()) + 1 if len(ring_poly) else 0
    empty = (np.zeros((0, 3), np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64))
    if len(polys) == 0 or n_polys == 0:
        return empty
    start = np.concatenate([[0], np.cumsum(ring_len)[:-1]]).astype(np.int64)
    nr = np.bincount(ring_poly, minlength=n_polys)
    first = np.full(n_polys, -1, np.int64)
    first[ring_poly[::-1]] = np.arange(len(ring_poly))[::-1]
    sel = np.zeros(n_polys, bool)
    sel[polys] = True
    single = sel & (nr == 1)
    ext_len = np.where(first >= 0, ring_len[np.maximum(first, 0)], 0)
    out_f, out_p, failed = [], [], []
    tri = np.flatnonzero(single & (ext_len == 3))
    if len(tri):
        out_f.append(ring_verts[start[first[tri]][:, None] + np.arange(3)])
        out_p.append(tri)
    quad = np.flatnonzero(single & (ext_len == 4))
    rest = sel & ~(single & ((ext_len == 3) | (ext_len == 4))) & (ext_len >= 3)
    if len(quad):
        s0 = start[first[quad]]
        a, b, c, d = (xy[s0 + k] for k in range(4))
        s = np.sign(_orient2(a, b, c) + _orient2(a, c, d))
        ac = (s * _orient2(a, b, c) > 0) & (s * _orient2(a, c, d) > 0)
        bd = (s * _orient2(a, b, d) > 0) & (s * _orient2(b, c, d) > 0)
        inside = s * _incircle(a, b, c, d) > 0  # d within abc's circle: flip to bd
        use_bd = bd & (~ac | inside)
        ok = ac | bd
        v = ring_verts[s0[:, None] + np.arange(4)]
        t1 = np.where(use_bd[:, None], v[:, [0, 1, 3]], v[:, [0, 1, 2]])
        t2 = np.where(use_bd[:, None], v[:, [1, 2, 3]], v[:, [0, 2, 3]])
        out_f += [t1[ok], t2[ok]]
        out_p += [quad[ok], quad[ok]]
        rest[quad[~ok]] = True
    rest_p = np.flatnonzero(rest)
    if len(rest_p):
        f, p, bad = _geos_cdt(xy, ring_verts, ring_len, ring_poly, start, rest_p, sel)
        out_f.append(f)
        out_p.append(p)
        failed.append(bad)
    if not out_f:
        return empty[0], empty[1], np.concatenate(failed) if failed else empty[2]
    faces = np.concatenate(out_f).astype(np.int64)
    fpoly = np.concatenate(out_p).astype(np.int64)
    order = np.argsort(fpoly, kind="stable")
    return faces[order], fpoly[order], (np.concatenate(failed) if failed else empty[2])


def _geos_cdt(xy: np.ndarray, ring_verts: np.ndarray, ring_len: np.ndarray,
              ring_poly: np.ndarray, start: np.ndarray, polys: np.ndarray, sel: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """GEOS constrained Delaunay triangles of ``polys`` (one vectorised call), matched back to
    ring vertices by their coordinates (GEOS copies them exactly)."""
    import shapely

    mask = np.zeros(len(sel), bool)
    mask[polys] = True
    rings = np.flatnonzero(mask[ring_poly])
    rl = ring_len[rings]
    pt = np.repeat(start[rings] - np.cumsum(rl) + rl, rl) + np.arange(rl.sum())
    local = np.searchsorted(polys, ring_poly[rings])       # 0..k-1 per polygon
    ring_id = np.repeat(np.arange(len(rings)), rl)
    try:
        lr = shapely.linearrings(xy[pt], indices=ring_id)
        geoms = shapely.polygons(lr, indices=local)
        tris = shapely.constrained_delaunay_triangles(geoms)
    except shapely.errors.GEOSException:
        tris = None
    if tris is None:  # one bad polygon spoils the vectorised call: one at a time
        tris = np.empty(len(polys), dtype=object)
        for k in range(len(polys)):
            sel_r = local == k
            r_xy = [xy[pt][ring_id == r] for r in np.flatnonzero(sel_r)]
            try:
                tris[k] = shapely.constrained_delaunay_triangles(
                    shapely.Polygon(r_xy[0], r_xy[1:]))
            except (shapely.errors.GEOSException, ValueError):
                tris[k] = shapely.GeometryCollection()
    coords, gi = shapely.get_coordinates(tris, return_index=True)
    corner = coords.reshape(-1, 4, 2)[:, :3].reshape(-1, 2)
    cpoly = gi[::4].repeat(3) if len(gi) else np.zeros(0, np.int64)
    # join corners to ring points on (polygon, x, y): a 64-bit hash of the three, sorted
    # once, then checked for equality (a collision or a miss fails that polygon)
    pxy, ppoly = xy[pt], local[np.repeat(np.arange(len(rings)), rl)]
    h_pt, h_co = _hash(ppoly, pxy), _hash(cpoly, corner)
    order = np.argsort(h_pt, kind="stable")
    pos = np.minimum(np.searchsorted(h_pt[order], h_co), len(order) - 1)
    src = order[pos]
    okj = ((h_pt[src] == h_co) & (ppoly[src] == cpoly) & (pxy[src, 0] == corner[:, 0])
           & (pxy[src, 1] == corner[:, 1]))
    vid = np.where(okj, ring_verts[pt][src], -1)
    f = vid.reshape(-1, 3)
    fp = cpoly[::3]
    n_tri = np.bincount(fp, minlength=len(polys))
    broken = np.bincount(fp[(f < 0).any(axis=1)], minlength=len(polys)) > 0
    failed = (n_tri == 0) | broken
    good = ~failed[fp]
    return f[good], polys[fp[good]], polys[failed]


def _hash(poly: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """A 64-bit hash of (polygon, x, y) with x and y taken bit for bit."""
    with np.errstate(over="ignore"):
        bits = np.ascontiguousarray(xy, np.float64).view(np.uint64).reshape(-1, 2)
        h = poly.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)
        h ^= bits[:, 0] * np.uint64(0xC2B2AE3D27D4EB4F)
        h = (h ^ (h >> np.uint64(29))) * np.uint64(0x165667B19E3779F9)
        h ^= bits[:, 1] * np.uint64(0x27D4EB2F165667C5)
        return h ^ (h >> np.uint64(32))
