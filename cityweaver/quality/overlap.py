"""601 BUILDINGPARTS_OVERLAP: the volume two closed triangulated solids share, vectorised, and
the per-building check built on it (:func:`part_overlaps`).

val3dity tests, for the Solid / CompositeSolid geometries of one LoD of a Building and its
BuildingParts, whether the interiors of any two (as exact Nef polyhedra, no tolerance by
default) intersect. Here the shared volume itself is computed, exactly in real arithmetic and
in float64 in practice, from the triangles of both boundaries:

    vol(A ∩ B) = − Σ_{t ∈ ∂A} Σ_{s ∈ ∂B} σ_t σ_s ∫∫_{T ∩ S} (z_t − z_s)⁺ dx dy

where T and S are the triangles' projections on the xy-plane, σ = +1 for a triangle whose
outward normal points up and −1 for one pointing down, and z_t, z_s the heights of the two
planes over a point. Along any vertical line a closed solid's triangles alternate entry (σ = −1)
and exit (σ = +1), so Σ_t σ_t H(z_t − z) is the solid's indicator at height z, and the sum
above is ∫ 1_A 1_B dz integrated over the plane (the terms with t below s vanish, which is why
only pairs with t reaching above s are visited). Vertical triangles project to nothing and add
nothing; faces the two solids share (a common wall, a part standing on another's roof) add
exactly nothing, whatever their orientation: no tolerance and no special case is needed for
touching parts. Each pair's term is the integral of a linear function over a convex polygon
(T clipped by S's three edges and by the line z_t = z_s): area × value at its centroid.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cityweaver.quality.records import DESCRIPTIONS, GeometryCheck

# shared volumes at or below this (m³) are float64 noise of touching parts (a shared wall of
# 100 m² computes to ~1e-10 m³); a real overlap of 1 mm over 1 cm² is 1e-7 m³
OVERLAP_VOLUME_TOL = 1e-8


def _clip(px: np.ndarray, py: np.ndarray, n: np.ndarray, d: np.ndarray
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Clip convex polygons (rows of px, py with n vertices each) to where the per-vertex
    values ``d`` (of a linear function) are >= 0 (Sutherland–Hodgman, all rows at once)."""
    N, M = px.shape
    i = np.arange(M)
    valid = i[None, :] < n[:, None]
    j = (i[None, :] + 1) % np.maximum(n[:, None], 1)
    dj = np.take_along_axis(d, j, 1)
    xj, yj = np.take_along_axis(px, j, 1), np.take_along_axis(py, j, 1)
    keep = valid & (d >= 0)
    cross = valid & (((d >= 0) & (dj < 0)) | ((d < 0) & (dj >= 0)))
    t = np.where(cross, d / np.where(cross, d - dj, 1), 0)
    cx, cy = px + t * (xj - px), py + t * (yj - py)
    # output slots: vertex i (if kept) then the crossing after it (if any)
    ox = np.stack([px, cx], 2).reshape(N, 2 * M)
    oy = np.stack([py, cy], 2).reshape(N, 2 * M)
    om = np.stack([keep, cross], 2).reshape(N, 2 * M)
    cnt = om.sum(1)
    pos = np.cumsum(om, 1) - 1
    M2 = max(int(cnt.max()) if len(cnt) else 0, 1)
    qx, qy = np.zeros((N, M2)), np.zeros((N, M2))
    r, c = np.nonzero(om)
    qx[r, pos[r, c]] = ox[r, c]
    qy[r, pos[r, c]] = oy[r, c]
    return qx, qy, cnt


def _area_centroid(px: np.ndarray, py: np.ndarray, n: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    M = px.shape[1]
    i = np.arange(M)
    valid = i[None, :] < n[:, None]
    j = (i[None, :] + 1) % np.maximum(n[:, None], 1)
    x0, y0 = px[:, :1], py[:, :1]  # relative to the first vertex, for precision
    ax, ay = px - x0, py - y0
    bx, by = np.take_along_axis(ax, j, 1), np.take_along_axis(ay, j, 1)
    cr = np.where(valid, ax * by - bx * ay, 0.0)
    a2 = cr.sum(1)
    safe = np.where(np.abs(a2) > 0, a2, 1.0)
    cx = ((ax + bx) * cr).sum(1) / (3 * safe) + x0[:, 0]
    cy = ((ay + by) * cr).sum(1) / (3 * safe) + y0[:, 0]
    return a2 / 2, cx, cy


def _planes(tri: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """z = a x + b y + c of each triangle (m, 3, 3), and its signed xy area × 2."""
    p0, p1, p2 = tri[:, 0], tri[:, 1], tri[:, 2]
    u, v = p1 - p0, p2 - p0
    nx = u[:, 1] * v[:, 2] - u[:, 2] * v[:, 1]
    ny = u[:, 2] * v[:, 0] - u[:, 0] * v[:, 2]
    nz = u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]
    safe = np.where(nz != 0, nz, 1.0)
    a, b = -nx / safe, -ny / safe
    return a, b, p0[:, 2] - a * p0[:, 0] - b * p0[:, 1], nz


def overlap_volumes(solids: list[np.ndarray], pairs: list[tuple[int, int]]) -> np.ndarray:
    """Shared volume of each pair (i, j) of closed solids, each given as its oriented boundary
    triangles (m, 3, 3) (outward normals; interior shells inward)."""
    out = np.zeros(len(pairs))
    if not pairs:
        return out
    sizes = np.array([len(t) for t in solids])
    allt = np.concatenate([np.asarray(t, np.float64).reshape(-1, 3, 3) for t in solids])
    tmin, tmax = allt.min(axis=1), allt.max(axis=1)
    first = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    nonempty = sizes > 0
    smin = np.full((len(solids), 3), np.inf)
    smax = np.full((len(solids), 3), -np.inf)
    smin[nonempty] = np.minimum.reduceat(tmin, first[nonempty], axis=0)
    smax[nonempty] = np.maximum.reduceat(tmax, first[nonempty], axis=0)
    pi, pj = np.array(pairs).T
    lo = np.maximum(smin[pi], smin[pj])
    hi = np.minimum(smax[pi], smax[pj])
    live = np.flatnonzero(np.all(hi > lo, axis=1))  # else no common interior: nothing shared
    if len(live) == 0:
        return out
    pi, pj, lo = pi[live], pj[live], lo[live]
    ka = np.repeat(np.arange(len(live)), sizes[pi])
    kb = np.repeat(np.arange(len(live)), sizes[pj])
    idx_a = np.concatenate([np.arange(first[i], first[i] + sizes[i]) for i in pi])
    idx_b = np.concatenate([np.arange(first[j], first[j] + sizes[j]) for j in pj])
    ta = allt[idx_a] - lo[ka][:, None, :]  # about the pair's common corner, for precision
    tb = allt[idx_b] - lo[kb][:, None, :]
    chunks = live
    aa, ab, ac, sa = _planes(ta)
    ba, bb, bc, sb = _planes(tb)
    # candidate pairs: same solid pair, xy boxes overlap, t reaches above s
    sa_ok, sb_ok = np.abs(sa) > 0, np.abs(sb) > 0
    ia, ib = np.flatnonzero(sa_ok), np.flatnonzero(sb_ok)
    a_start = np.searchsorted(ka[ia], np.arange(len(chunks) + 1))
    b_start = np.searchsorted(kb[ib], np.arange(len(chunks) + 1))
    na, nb = np.diff(a_start), np.diff(b_start)
    tot = na * nb
    pair_k = np.repeat(np.arange(len(chunks)), tot)
    off = np.arange(tot.sum()) - np.repeat(np.cumsum(tot) - tot, tot)
    nbk = nb[pair_k]
    it = ia[a_start[pair_k] + off // np.maximum(nbk, 1)]
    is_ = ib[b_start[pair_k] + off % np.maximum(nbk, 1)]
    amin, amax = ta.min(axis=1), ta.max(axis=1)
    bmin, bmax = tb.min(axis=1), tb.max(axis=1)
    c = ((amax[it, 0] > bmin[is_, 0]) & (bmax[is_, 0] > amin[it, 0])
         & (amax[it, 1] > bmin[is_, 1]) & (bmax[is_, 1] > amin[it, 1])
         & (amax[it, 2] > bmin[is_, 2]))
    it, is_, pk = it[c], is_[c], pair_k[c]
    if len(it) == 0:
        return out
    # T (counter-clockwise) clipped by S's three edges
    def ccw(tri: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x, y = tri[:, :, 0].copy(), tri[:, :, 1].copy()
        neg = s < 0
        x[neg] = x[neg][:, ::-1]
        y[neg] = y[neg][:, ::-1]
        return x, y
    tx, ty = ccw(ta[it], sa[it])
    sx, sy = ccw(tb[is_], sb[is_])
    n = np.full(len(it), 3)
    px, py = tx, ty
    for e in range(3):
        x0, y0 = sx[:, e:e + 1], sy[:, e:e + 1]
        x1, y1 = sx[:, (e + 1) % 3:(e + 1) % 3 + 1], sy[:, (e + 1) % 3:(e + 1) % 3 + 1]
        d = (x1 - x0) * (py - y0) - (y1 - y0) * (px - x0)  # >= 0: left of the edge (inside)
        px, py, n = _clip(px, py, n, d)
    # ... and by the half-plane where t is above s: h = z_t - z_s > 0 (linear in x, y)
    ha, hb, hc = aa[it] - ba[is_], ab[it] - bb[is_], ac[it] - bc[is_]
    h = ha[:, None] * px + hb[:, None] * py + hc[:, None]
    px, py, n = _clip(px, py, n, h)
    area, cx, cy = _area_centroid(px, py, n)
    val = np.where(n >= 3, area * (ha * cx + hb * cy + hc), 0.0)
    w = -np.sign(sa[it]) * np.sign(sb[is_]) * val
    out[chunks] = np.bincount(pk, w, len(chunks))
    return out


def part_overlaps(geoms: list[list[tuple[str, int, dict]]],
                  checks: list[dict[tuple[str, int], GeometryCheck]]) -> list[list[dict[str, Any]]]:
    """601 errors of each building: two of its Solid / CompositeSolid geometries (the
    building's own and its BuildingParts') of the same LoD whose interiors overlap, tested —
    as val3dity tests them — when every validated geometry of the building is valid. The
    overlap is the shared volume of the two triangulated solids (:func:`overlap_volumes`),
    above ``OVERLAP_VOLUME_TOL``; all pairs of a batch are computed at once. ``geoms`` and
    ``checks`` are per building: its (object id, geometry index, geometry) and their checks."""
    solids: list[np.ndarray] = []
    pairs: list[tuple[int, int]] = []
    where: list[tuple[int, tuple[str, int, str], tuple[str, int, str]]] = []
    for k, (gs, chk) in enumerate(zip(geoms, checks, strict=True)):
        if any(e["code"] < 1000 for c in chk.values() for e in c.errors):
            continue  # (our LoD2.0 findings are no reason to skip: val3dity has none)
        by_lod: dict[str, list[tuple[str, int]]] = {}
        for oid, gi, g in gs:
            if g.get("type") in ("Solid", "CompositeSolid") and \
                    chk[(oid, gi)].mesh_parts is not None:
                by_lod.setdefault(str(g.get("lod")), []).append((oid, gi))
        for lod, members in by_lod.items():
            if len(members) < 2:
                continue
            first = len(solids)
            for oid, gi in members:
                mp = chk[(oid, gi)].mesh_parts
                assert mp is not None  # selected above
                solids.append(mp["vertices"][mp["faces"]])
            for a in range(len(members)):
                for b in range(a + 1, len(members)):
                    pairs.append((first + a, first + b))
                    where.append((k, (*members[a], lod), (*members[b], lod)))
    out: list[list[dict[str, Any]]] = [[] for _ in geoms]
    if not pairs:
        return out
    vols = overlap_volumes(solids, pairs)
    for v, (k, (oa, ga, lod), (ob, gb, _)) in zip(vols.tolist(), where, strict=True):
        if v > OVERLAP_VOLUME_TOL:
            out[k].append({"code": 601, "description": DESCRIPTIONS[601],
                           "id": f"{oa}|geom={ga}&&{ob}|geom={gb}",
                           "info": f"interiors overlap by {v:.6f} m³ (lod {lod})",
                           "value": round(v, 9), "object": oa, "geometry": ga,
                           "other": {"object": ob, "geometry": gb}})
    return out
