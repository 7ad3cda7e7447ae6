"""val3dity-style geometric checks of one CityJSON geometry, vectorised over its polygons.

Codes, names and meaning follow val3dity (https://val3dity.readthedocs.io, "Errors"), at its
default tolerances: snap 0.001, planarity 0.01 m to the fitted plane, 20° normal deviation.
As in val3dity, checks are hierarchical: a polygon gets the first test it fails (see
:func:`cityweaver.quality.polygons.polygon_checks`), 204 is tested only in shells whose every
polygon passed the others, and a shell with polygon errors is not tested as a shell (3xx).
Points merge, polygons triangulate (constrained Delaunay) and shells are judged as val3dity
2.6.0's code does; the README lists where this module differs on purpose.

Implemented: 101 102 104 201 202 203 204 205 206 207 208 301 302 303 305 306 307 405 902 (601 is
per building, in quality.overlap). 103 RING_NOT_CLOSED is a GML notion: CityJSON rings are
closed implicitly and the CityGML importer drops the repeated closing point, so an unclosed
GML ring cannot be told apart after reading; it is reported as not checked. Not implemented
(reported as such, never as "valid"): see NOT_IMPLEMENTED.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cityweaver.geometry.mesh import SNAP_TOLERANCE
from cityweaver.geometry.snapping import snap_first
from cityweaver.geometry.surfaces import MULTISOLID_TYPES, SOLID_TYPES, SurfaceSet, flatten_each
from cityweaver.quality.polygons import polygon_checks
from cityweaver.quality.records import (
    BUILDING_CODES,
    DESCRIPTIONS,
    IMPLEMENTED,
    NOT_IMPLEMENTED,
    PLANARITY_D2P_TOL,
    PLANARITY_N_TOL,
    CheckBatch,
    GeometryCheck,
    surface_path,
)
from cityweaver.quality.shells import check_shells


def check_geometry(geometry: dict[str, Any], vertices: np.ndarray,
                   snap: float = SNAP_TOLERANCE, d2p_tol: float = PLANARITY_D2P_TOL,
                   n_tol: float = PLANARITY_N_TOL) -> GeometryCheck:
    """All implemented val3dity checks of one geometry (boundaries index ``vertices``)."""
    return check_geometries([(geometry, vertices)], snap, d2p_tol, n_tol)[0]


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
    flat = flatten_each([g for g, _ in items])
    for i, ((_, vertices), ss) in enumerate(zip(items, flat, strict=True)):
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
        bad = polygon_checks(b, d2p_tol, n_tol)
        shells = _distribute(b, primary, bad)
    for i, j in dups:
        shells[i] = (shells[j][0], shells[j][1], _reuse(outs[i], outs[j], outs[i].surfaces,
                                                        items[i][0].get("type", "")))
    entries = [(i, *shells[i]) for i in sorted(shells)
               if items[i][0].get("type", "") in SOLID_TYPES + MULTISOLID_TYPES
               + ("CompositeSurface",)]
    if entries:
        check_shells(entries, outs, [items[i][0].get("type", "") for i in range(len(items))],
                      b.pts)
    return outs


def _batch(items: list[tuple[dict[str, Any], np.ndarray]], outs: list[GeometryCheck],
           primary: list[int], snap: float) -> CheckBatch:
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
    used, first, inv = np.unique(gv * (len(verts) + 1) + rv_in, return_index=True,
                                 return_inverse=True)
    # val3dity adds a shell's points in ring order, each merged into the first point kept
    # before it within the snap tolerance: the same here, geometry by geometry
    order = np.argsort(first, kind="stable")
    used_g = used // (len(verts) + 1)
    pts, snapped_o = snap_first(verts[used[order] % (len(verts) + 1)], used_g[order], snap)
    snapped = np.empty(len(used), np.int64)
    snapped[order] = snapped_o
    pts_g = np.empty(len(pts), np.int64)
    pts_g[snapped] = used_g
    def cat(name):
        return np.concatenate([getattr(s, name) for s in sss])
    ss = SurfaceSet(snapped[inv.reshape(-1)], cat("ring_len"), cat("ring_poly") + ring_off,
                    cat("poly_solid"), cat("poly_shell"), cat("poly_face"), cat("poly_sem"),
                    cat("poly_type"), np.repeat(np.arange(len(sss)), npo))
    return CheckBatch(ss, pts, [outs[i] for i in primary],
                  [items[i][0].get("type", "") for i in primary], poly_start,
                  np.searchsorted(pts_g, np.arange(len(sss) + 1)))


def _distribute(b: CheckBatch, primary: list[int], bad: np.ndarray
                ) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per-geometry normals, masks and mesh parts out of the batch; returns, per item, the
    (faces in batch point indices, face → local polygon, bad-polygon mask) for the shells."""
    mp, normals = b.mesh_parts, b.normals
    assert mp is not None and normals is not None  # made by polygon_checks
    faces, fpoly, rings = mp["faces"], mp["face_poly"], mp["rings"]
    fb = np.searchsorted(fpoly, b.poly_start)
    rb = np.searchsorted(rings.ring_poly, b.poly_start)
    cvb = np.concatenate([[0], np.cumsum(rings.ring_len)])[rb]
    out: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    for k, i in enumerate(primary):
        o, ss = b.outs[k], b.outs[k].surfaces
        p0, p1, v0 = int(b.poly_start[k]), int(b.poly_start[k + 1]), int(b.vert_start[k])
        o.normals, o.poly_ok = normals[p0:p1], ~bad[p0:p1]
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
        where, path = surface_path(ss, p, gtype)
        out.errors.append({**done.errors[i], "id": where, "surface": path})
        out.poly_errors.append((len(out.errors) - 1, p))
    out.normals, out.poly_ok = done.normals, done.poly_ok
    mp, ok = done.mesh_parts, done.poly_ok
    assert mp is not None and ok is not None  # a checked geometry's (see _distribute)
    r = mp["rings"]
    out.mesh_parts = {**mp, "rings": SurfaceSet(r.ring_verts, r.ring_len, r.ring_poly,
                                                ss.poly_solid, ss.poly_shell, ss.poly_face,
                                                ss.poly_sem, ss.poly_type, ss.poly_geom)}
    return ~ok


__all__ = ["BUILDING_CODES", "DESCRIPTIONS", "IMPLEMENTED", "NOT_IMPLEMENTED",
           "PLANARITY_D2P_TOL", "PLANARITY_N_TOL", "GeometryCheck", "check_geometries",
           "check_geometry"]
