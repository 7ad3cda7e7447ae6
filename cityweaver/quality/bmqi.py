"""BMQI, the Building Mesh Quality Index (paper §3.1), on a :class:`BuildingMesh`.

BMQI = geometric mean of r_AA, r_FV and r_OE, each in [0, 1]:

- r_AA, roof adjacency and abundance = geometric mean of
  - S_adj: share of edges with exactly two adjacent faces. Edges are first split where another
    face's vertex lies on them (T-junctions, within the snap tolerance), so a wall that meets a
    roof edge at an extra vertex is not mistaken for a hole.
  - S_smo: 1 − share of roof faces whose area is ≤ ε · (mean roof face area); 0 when the mesh has
    no roof face or no roof area (a collapsed roof).
  - S_geom: α · H + β · (1 − h), H = entropy of the histogram of face normal directions
    (4 azimuth sectors × 3 elevation bands of 60°, horizontal faces in sector 0) divided by
    log(bin count), h = share of faces whose normal is parallel to z (within 1°).
- r_FV: share of facade faces (SURFACE_WALL) whose normal is perpendicular to z within
  ``fv_tol_deg``; 1 when there is no facade.
- r_OE: share of connected mesh components whose vertices all lie within ``oe_tol_m`` of the
  footprint (horizontal projection), additively smoothed: (T_in + δ) / (T_bldg + δ), so that a
  building with one protruding part still ranks above the same with two.

S_geom counts faces (triangles of non-zero area) as the paper does: with area weights, deleting a
large flat roof face lowers the flat share enough to hide the hole it leaves. r_FV weights faces
by area: millimetre quantisation tilts tiny wall triangles (slivers at roof lines) by degrees,
and a count would let them outweigh whole facades.

Choices not fixed by the paper, all in :data:`CONSTANTS` (written into output metadata as
``cw_bmqi_definition``): the combination (geometric mean, as r_AA's own rule), the bins, α, β,
the tolerances, the smoothing δ, a floor on each factor inside the geometric means (a single 0
would otherwise hide every other defect), and the face classification used when a mesh has no
semantics (``cityweaver.geometry.CLASSIFY``). The footprint defaults to the mesh's own ground
faces. Calibration: ``bench/bmqi_calibration.py``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry

from cityweaver.geometry import CLASSIFY, SNAP_TOLERANCE, BuildingMesh
from cityweaver.geometry.footprint import footprints as _footprints
from cityweaver.geometry.mesh import FaceGeometry, vertex_components
from cityweaver.geometry.surfaces import SURFACE_ROOF, SURFACE_WALL
from cityweaver.geometry.tjunctions import T_JUNCTION_TOL, on_edge
from cityweaver.io.arrays import sorted_unique

CONSTANTS: dict[str, Any] = {
    "combination": "geometric mean of r_aa, r_fv, r_oe",
    "r_aa": "geometric mean of s_adj, s_smo, s_geom",
    "epsilon": 1e-6,
    "alpha": 0.5,
    "beta": 0.5,
    "normal_bins": {"azimuth": 4, "elevation": 3},  # 60° bands; flat faces: azimuth sector 0
    # how faces are counted in the shares: "count" (the paper) or "area" (weighted by area)
    "weighting": {"s_geom": "count", "r_fv": "area"},
    "parallel_tol_deg": 1.0,
    "fv_tol_deg": 1.0,
    "oe_tol_m": 0.1,
    "oe_smoothing": 0.01,  # r_oe = (T_in + δ) / (T_bldg + δ): more protruding parts rank lower
    "factor_floor": 1e-3,  # factors floored in the geometric means: one 0 does not hide the rest
    "snap_m": SNAP_TOLERANCE,
    "tjunction_tol_m": T_JUNCTION_TOL,
    "classification": {**CLASSIFY, "rule": "semantics; else ground = downward faces at the lowest "
                       "level, facade = other faces touching the ground ring, roof = upward "
                       "faces above it (cityweaver.geometry.mesh)"},
    "footprint": "union of ground faces, else outline of the horizontal projection",
}


@dataclass
class BMQIResult:
    """BMQI and every component (all in [0, 1])."""

    bmqi: float
    r_aa: float
    r_fv: float
    r_oe: float
    s_adj: float
    s_smo: float
    s_geom: float

    def as_dict(self) -> dict[str, float]:
        # what dataclasses.asdict gives, without its deep copy (a report has one per building)
        return {"bmqi": self.bmqi, "r_aa": self.r_aa, "r_fv": self.r_fv, "r_oe": self.r_oe,
                "s_adj": self.s_adj, "s_smo": self.s_smo, "s_geom": self.s_geom}


@dataclass
class _Meshes(FaceGeometry):
    """Several meshes as one: vertices and faces concatenated (index spaces kept apart), so
    every term is a few segmented numpy calls for the whole batch (``mesh_of_*`` = batch index).
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_type: np.ndarray
    mesh_of_face: np.ndarray
    mesh_of_vertex: np.ndarray
    n: int

    @classmethod
    def of(cls, meshes: list[BuildingMesh]) -> _Meshes:
        v_off = np.cumsum([0] + [len(m.vertices) for m in meshes])
        nf = [len(m.faces) for m in meshes]
        return cls(np.concatenate([m.vertices for m in meshes]).reshape(-1, 3),
                   np.concatenate([m.faces + o for m, o in zip(meshes, v_off, strict=False)]
                                  ).reshape(-1, 3),
                   np.concatenate([m.face_type for m in meshes]),
                   np.repeat(np.arange(len(meshes)), nf),
                   np.repeat(np.arange(len(meshes)), np.diff(v_off)), len(meshes))

    @cached_property
    def edges(self) -> tuple[np.ndarray, np.ndarray]:
        """Unique undirected edges (k, 2) and the number of faces of each."""
        e = np.sort(self.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        key = e[:, 0] * (len(self.vertices) + 1) + e[:, 1]
        _, first, counts = np.unique(key, return_index=True, return_counts=True)
        return e[first], counts

    def per_mesh(self, mesh_of: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
        return np.bincount(mesh_of, weights, self.n)


def _split_open_edges(m: _Meshes, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Per mesh (edges with exactly two faces, number of edges) after splitting open edges
    where another vertex of the same mesh lies on them (T-junctions)."""
    edges, counts = m.edges
    mesh_of_edge = m.mesh_of_vertex[edges[:, 0]]
    total = m.per_mesh(mesh_of_edge)
    good = m.per_mesh(mesh_of_edge, (counts == 2).astype(np.float64))
    open_e = edges[counts == 1]
    if len(open_e) == 0:
        return good, total
    v = m.vertices
    mo = mesh_of_edge[counts == 1]
    pe, pc = _near_pairs(v, open_e, mo, sorted_unique(open_e), m.mesh_of_vertex, tol)
    on, t = on_edge(v[open_e[pe, 0]], v[open_e[pe, 1]], v[pc], tol)
    hit_e, hit_v, hit_t = pe[on], pc[on], t[on]
    segs = open_e
    if len(hit_e):  # each split edge becomes the chain a, its vertices by t, b
        order = np.lexsort((hit_t, hit_e))
        hit_e, hit_v = hit_e[order], hit_v[order]
        first = np.r_[True, hit_e[1:] != hit_e[:-1]]
        last = np.r_[hit_e[1:] != hit_e[:-1], True]
        prev = np.where(first, open_e[hit_e, 0], np.r_[0, hit_v[:-1]])
        split = np.zeros(len(open_e), bool)
        split[hit_e] = True
        segs = np.concatenate([open_e[~split], np.stack([prev, hit_v], axis=1),
                               np.stack([hit_v[last], open_e[hit_e[last], 1]], axis=1)])
    segs = np.sort(segs, axis=1)
    key, c = np.unique(segs[:, 0] * (len(v) + 1) + segs[:, 1], return_counts=True)
    ms = m.mesh_of_vertex[key // (len(v) + 1)]
    n_open = m.per_mesh(mo)
    return good + m.per_mesh(ms, (c == 2).astype(np.float64)), total - n_open + m.per_mesh(ms)


def _near_pairs(v: np.ndarray, edges: np.ndarray, mesh_of_edge: np.ndarray, cand: np.ndarray,
                mesh_of_vertex: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """(edge, candidate vertex) pairs of the same mesh whose x lies within 2 tol of the edge's
    x range: a superset of the vertices within tol of the edge's interior, found by binary
    search in the candidates sorted by (mesh, x) instead of testing every pair of a mesh."""
    x0 = float(v[:, 0].min())
    span = float(v[:, 0].max()) - x0 + 1.0
    mc = mesh_of_vertex[cand]
    cand = cand[np.lexsort((v[cand, 0], mc))]
    key = mesh_of_vertex[cand] * span + (v[cand, 0] - x0)
    xa, xb = v[edges[:, 0], 0], v[edges[:, 1], 0]
    base = mesh_of_edge * span - x0
    lo = np.searchsorted(key, base + np.minimum(xa, xb) - 2 * tol, side="left")
    hi = np.searchsorted(key, base + np.maximum(xa, xb) + 2 * tol, side="right")
    k = hi - lo
    pe = np.repeat(np.arange(len(edges)), k)
    return pe, cand[np.repeat(lo - np.cumsum(k) + k, k) + np.arange(k.sum())]


def _s_adj(m: _Meshes) -> np.ndarray:
    good, total = _split_open_edges(m, CONSTANTS["tjunction_tol_m"])
    return np.where(total > 0, good / np.maximum(total, 1), 0.0)


def _s_smo(m: _Meshes) -> np.ndarray:
    roof = m.face_type == SURFACE_ROOF
    area, mo = m.face_areas[roof], m.mesh_of_face[roof]
    n, total = m.per_mesh(mo), m.per_mesh(mo, area)
    mean = total / np.maximum(n, 1)
    small = m.per_mesh(mo, (area <= CONSTANTS["epsilon"] * mean[mo]).astype(np.float64))
    return np.where((n > 0) & (total > 0), 1.0 - small / np.maximum(n, 1), 0.0)


def _normal_bins(normals: np.ndarray) -> np.ndarray:
    nb = CONSTANTS["normal_bins"]
    az = np.arctan2(normals[:, 1], normals[:, 0])
    ia = np.floor((az + np.pi) / (2 * np.pi) * nb["azimuth"]).astype(np.int64) % nb["azimuth"]
    ia[np.abs(normals[:, 2]) >= np.cos(np.radians(CONSTANTS["parallel_tol_deg"]))] = 0
    el = np.arcsin(np.clip(normals[:, 2], -1, 1))
    ie = np.minimum(np.floor((el + np.pi / 2) / np.pi * nb["elevation"]).astype(np.int64),
                    nb["elevation"] - 1)
    return ie * nb["azimuth"] + ia


def _weights(m: _Meshes, term: str) -> np.ndarray:
    """Per-face weight of a share: 1 (the paper's face counts) or the face area."""
    if CONSTANTS["weighting"][term] == "area":
        return m.face_areas
    return (m.face_areas > 0).astype(np.float64)


def _s_geom(m: _Meshes) -> np.ndarray:
    w = _weights(m, "s_geom")
    total = m.per_mesh(m.mesh_of_face, w)
    nb = CONSTANTS["normal_bins"]
    n_bins = nb["azimuth"] * nb["elevation"]
    hist = np.bincount(m.mesh_of_face * n_bins + _normal_bins(m.face_normals), w,
                       m.n * n_bins).reshape(m.n, n_bins)
    p = hist / np.where(total > 0, total, 1.0)[:, None]
    plogp = np.where(p > 0, p * np.log(np.where(p > 0, p, 1.0)), 0.0)
    entropy = -plogp.sum(axis=1) / np.log(n_bins)
    cos_par = np.cos(np.radians(CONSTANTS["parallel_tol_deg"]))
    flat = np.abs(m.face_normals[:, 2]) >= cos_par
    parallel = m.per_mesh(m.mesh_of_face[flat], w[flat]) / np.where(total > 0, total, 1.0)
    out = CONSTANTS["alpha"] * entropy + CONSTANTS["beta"] * (1.0 - parallel)
    return np.where(total > 0, out, 0.0)


def facade_tilt_deg(normals: np.ndarray) -> np.ndarray:
    """Angle of each face from vertical, in degrees (0 = a perfectly vertical facade)."""
    return np.degrees(np.arcsin(np.clip(np.abs(normals[:, 2]), 0.0, 1.0)))


def _r_fv(m: _Meshes) -> np.ndarray:
    wall = m.face_type == SURFACE_WALL
    area, mo = _weights(m, "r_fv")[wall], m.mesh_of_face[wall]
    total = m.per_mesh(mo, area)
    ok = facade_tilt_deg(m.face_normals[wall]) <= CONSTANTS["fv_tol_deg"]
    return np.where(total > 0, m.per_mesh(mo[ok], area[ok]) / np.where(total > 0, total, 1), 1.0)


def outside_distances(xy: np.ndarray, which: np.ndarray, fps: list[BaseGeometry | None]
                      ) -> np.ndarray:
    """Horizontal distance of each point outside its footprint ``fps[which]`` (0 inside, on the
    boundary, or where that footprint is None or empty), for many footprints at once."""
    out = np.zeros(len(xy))
    if len(xy) == 0 or not fps:
        return out
    geoms = np.array([fp if fp is not None else shapely.Polygon() for fp in fps] + [None],
                     dtype=object)[:-1]
    usable = ~shapely.is_empty(geoms)
    sel = np.flatnonzero(usable[which])
    if len(sel) == 0:
        return out
    shapely.prepare(geoms[usable])
    g = geoms[which[sel]]
    inside = shapely.intersects_xy(g, xy[sel, 0], xy[sel, 1])
    far = sel[~inside]
    if len(far):
        out[far] = _boundary_distances(xy[far], which[far], geoms)
    return out


def _boundary_distances(xy: np.ndarray, which: np.ndarray, geoms: np.ndarray) -> np.ndarray:
    """Distance of each point to the boundary of its footprint ``geoms[which]`` (for points
    outside it, its distance to the footprint), in numpy over (point, boundary segment)
    pairs of the same footprint: what shapely.distance gives, without a Point per point."""
    used = sorted_unique(which)
    # boundary(...) of a (Multi)Polygon is a (Multi)LineString: segments join consecutive
    # coordinates of the same part
    parts = shapely.get_parts(shapely.boundary(geoms[used]), return_index=True)
    pcoords, pidx = shapely.get_coordinates(parts[0], return_index=True)
    fp_of_part = parts[1][pidx]
    same = pidx[1:] == pidx[:-1]
    a, b = pcoords[:-1][same], pcoords[1:][same]
    seg_fp = used[fp_of_part[:-1][same]]
    order = np.argsort(seg_fp, kind="stable")
    a, b, seg_fp = a[order], b[order], seg_fp[order]
    lo = np.searchsorted(seg_fp, which, "left")
    cnt = np.searchsorted(seg_fp, which, "right") - lo
    pt = np.repeat(np.arange(len(xy)), cnt)
    sg = np.repeat(lo - np.cumsum(cnt) + cnt, cnt) + np.arange(cnt.sum())
    ab = b[sg] - a[sg]
    ap = xy[pt] - a[sg]
    t = np.clip(np.einsum("ij,ij->i", ap, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab),
                                                          1e-300), 0.0, 1.0)
    d = ap - t[:, None] * ab
    d2 = np.einsum("ij,ij->i", d, d)
    best = np.full(len(xy), np.inf)
    np.minimum.at(best, pt, d2)
    best = np.sqrt(best)
    odd = np.flatnonzero(~np.isfinite(best))  # a footprint without polygon boundary segments
    if len(odd):
        best[odd] = shapely.distance(geoms[which[odd]], shapely.points(xy[odd]))
    return best


def _r_oe(m: _Meshes, fps: list[BaseGeometry | None]) -> np.ndarray:
    edges, _ = m.edges
    labels = vertex_components(len(m.vertices), edges)
    comp_roots, comp_of_face = np.unique(labels[m.faces[:, 0]], return_inverse=True)
    n = m.per_mesh(m.mesh_of_vertex[comp_roots])
    dist = outside_distances(m.vertices[:, :2], m.mesh_of_vertex, fps)
    worst = np.zeros(len(comp_roots))
    np.maximum.at(worst, np.repeat(comp_of_face.reshape(-1), 3), dist[m.faces.reshape(-1)])
    inside = m.per_mesh(m.mesh_of_vertex[comp_roots[worst <= CONSTANTS["oe_tol_m"]]])
    delta = CONSTANTS["oe_smoothing"]
    return np.where(n > 0, (inside + delta) / (n + delta), 0.0)


def score(mesh: BuildingMesh | None, footprint: BaseGeometry | None = None) -> BMQIResult:
    """BMQI of one building mesh; ``footprint`` defaults to the mesh's own ground faces.

    An empty or missing mesh scores 0 everywhere.
    """
    return score_many([mesh], [footprint])[0]


def score_many(meshes: list[BuildingMesh | None], footprints: list[BaseGeometry | None]
               ) -> list[BMQIResult]:
    """:func:`score` of many meshes (a footprint None = the mesh's own), in one batch.

    Every term is a few numpy calls over all the meshes' faces, edges and vertices together:
    per building they would cost a few hundred numpy calls, most of BMQI's time.
    """
    zero = BMQIResult(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    live = [k for k, mesh in enumerate(meshes) if mesh is not None and len(mesh.faces)]
    out = [zero] * len(meshes)
    if not live:
        return out
    ms = [m for m in meshes if m is not None and len(m.faces)]  # the live ones, in order
    fps = [footprints[k] for k in live]
    own = [k for k, fp in enumerate(fps) if fp is None]
    for k, fp in zip(own, _footprints([ms[k] for k in own]), strict=True):
        fps[k] = fp
    m = _Meshes.of(ms)
    terms = np.stack([_s_adj(m), _s_smo(m), _s_geom(m)], axis=1)
    aa = _gmeans(terms)
    top = np.stack([aa, _r_fv(m), _r_oe(m, fps)], axis=1)
    bm = _gmeans(top)
    for i, k in enumerate(live):
        out[k] = BMQIResult(float(bm[i]), float(aa[i]), float(top[i, 1]), float(top[i, 2]),
                            float(terms[i, 0]), float(terms[i, 1]), float(terms[i, 2]))
    return out


def _gmeans(values: np.ndarray) -> np.ndarray:
    """Row-wise :func:`_gmean`."""
    v = np.clip(values, CONSTANTS["factor_floor"], 1.0)
    return np.prod(v, axis=1) ** (1.0 / v.shape[1])


def definition() -> dict[str, Any]:
    """The BMQI definition for output metadata (``cw_bmqi_definition``)."""
    return {"name": "BMQI (Building Mesh Quality Index)", "reference": "cityweaver.quality.bmqi",
            **CONSTANTS}
