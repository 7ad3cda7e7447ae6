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

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry

from cityweaver.geometry import CLASSIFY, SNAP_TOLERANCE, BuildingMesh
from cityweaver.geometry import footprint as _footprint
from cityweaver.geometry.surfaces import SURFACE_ROOF, SURFACE_WALL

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
    "tjunction_tol_m": SNAP_TOLERANCE,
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
        return asdict(self)


def _gmean(values: list[float]) -> float:
    v = np.clip(np.asarray(values, dtype=np.float64), CONSTANTS["factor_floor"], 1.0)
    return float(np.prod(v) ** (1.0 / len(v)))


def _split_open_edges(mesh: BuildingMesh, tol: float) -> tuple[int, int]:
    """(edges with exactly two faces, number of edges) after splitting at T-junctions."""
    counts = mesh.edge_face_count
    total, good = len(counts), int(np.sum(counts == 2))
    open_e = mesh.edges[counts == 1]
    if len(open_e) == 0:
        return good, total
    v = mesh.vertices
    cand = np.unique(open_e)
    a, b, p = v[open_e[:, 0]][:, None], v[open_e[:, 1]][:, None], v[cand][None]
    ab = b - a
    ll = np.maximum(np.einsum("ijk,ijk->ij", ab, ab), 1e-300)
    t = np.einsum("ijk,ijk->ij", p - a, ab) / ll
    d2 = np.einsum("ijk,ijk->ij", a + t[..., None] * ab - p, a + t[..., None] * ab - p)
    length = np.sqrt(ll)
    on = (d2 <= tol * tol) & (t * length > tol) & ((1 - t) * length > tol)
    segs = []
    for i in np.flatnonzero(on.any(axis=1)).tolist() if on.any() else []:
        pts = cand[on[i]][np.argsort(t[i][on[i]])]
        chain = np.concatenate([[open_e[i, 0]], pts, [open_e[i, 1]]])
        segs.append(np.stack([chain[:-1], chain[1:]], axis=1))
    unsplit = open_e[~on.any(axis=1)]
    allseg = np.sort(np.concatenate([unsplit, *segs]) if segs else unsplit, axis=1)
    # one int64 key per segment: 1-D unique is several times cheaper than unique(axis=0)
    _, c = np.unique(allseg[:, 0] * (len(v) + 1) + allseg[:, 1], return_counts=True)
    return good + int(np.sum(c == 2)), total - len(open_e) + len(c)


def s_adj(mesh: BuildingMesh, tol: float | None = None) -> float:
    good, total = _split_open_edges(mesh, CONSTANTS["tjunction_tol_m"] if tol is None else tol)
    return good / total if total else 0.0


def s_smo(mesh: BuildingMesh, eps: float | None = None) -> float:
    eps = CONSTANTS["epsilon"] if eps is None else eps
    area = mesh.face_areas[mesh.face_type == SURFACE_ROOF]
    if len(area) == 0 or area.sum() <= 0:
        return 0.0
    return 1.0 - float(np.mean(area <= eps * area.mean()))


def _normal_bins(normals: np.ndarray) -> np.ndarray:
    nb = CONSTANTS["normal_bins"]
    az = np.arctan2(normals[:, 1], normals[:, 0])
    ia = np.floor((az + np.pi) / (2 * np.pi) * nb["azimuth"]).astype(np.int64) % nb["azimuth"]
    ia[np.abs(normals[:, 2]) >= np.cos(np.radians(CONSTANTS["parallel_tol_deg"]))] = 0
    el = np.arcsin(np.clip(normals[:, 2], -1, 1))
    ie = np.minimum(np.floor((el + np.pi / 2) / np.pi * nb["elevation"]).astype(np.int64),
                    nb["elevation"] - 1)
    return ie * nb["azimuth"] + ia


def _weights(mesh: BuildingMesh, term: str) -> np.ndarray:
    """Per-face weight of a share: 1 (the paper's face counts) or the face area."""
    if CONSTANTS["weighting"][term] == "area":
        return mesh.face_areas
    return (mesh.face_areas > 0).astype(np.float64)


def s_geom(mesh: BuildingMesh) -> float:
    area = _weights(mesh, "s_geom")
    total = area.sum()
    if total <= 0:
        return 0.0
    nb = CONSTANTS["normal_bins"]
    n_bins = nb["azimuth"] * nb["elevation"]
    p = np.bincount(_normal_bins(mesh.face_normals), weights=area, minlength=n_bins) / total
    p = p[p > 0]
    entropy = float(-(p * np.log(p)).sum() / np.log(n_bins))
    cos_par = np.cos(np.radians(CONSTANTS["parallel_tol_deg"]))
    parallel = float(area[np.abs(mesh.face_normals[:, 2]) >= cos_par].sum() / total)
    return CONSTANTS["alpha"] * entropy + CONSTANTS["beta"] * (1.0 - parallel)


def facade_tilt_deg(normals: np.ndarray) -> np.ndarray:
    """Angle of each face from vertical, in degrees (0 = a perfectly vertical facade)."""
    return np.degrees(np.arcsin(np.clip(np.abs(normals[:, 2]), 0.0, 1.0)))


def r_fv(mesh: BuildingMesh, tol_deg: float | None = None) -> float:
    tol = CONSTANTS["fv_tol_deg"] if tol_deg is None else tol_deg
    wall = mesh.face_type == SURFACE_WALL
    area = _weights(mesh, "r_fv")[wall]
    if area.sum() <= 0:
        return 1.0
    ok = facade_tilt_deg(mesh.face_normals[wall]) <= tol
    return float(area[ok].sum() / area.sum())


def outside_distance(xy: np.ndarray, fp: BaseGeometry) -> np.ndarray:
    """Horizontal distance of each point outside ``fp`` (0 inside or on its boundary)."""
    out = np.zeros(len(xy))
    if fp is None or fp.is_empty or len(xy) == 0:
        return out
    shapely.prepare(fp)
    inside = shapely.intersects_xy(fp, xy[:, 0], xy[:, 1])
    if not inside.all():
        out[~inside] = shapely.distance(fp, shapely.points(xy[~inside]))
    return out


def r_oe(mesh: BuildingMesh, fp: BaseGeometry | None = None, tol: float | None = None) -> float:
    tol = CONSTANTS["oe_tol_m"] if tol is None else tol
    n = mesh.n_components
    if n == 0:
        return 0.0
    fp = _footprint(mesh) if fp is None else fp
    dist = outside_distance(mesh.vertices[:, :2], fp)
    comp_of_vertex = np.full(len(mesh.vertices), -1, np.int64)
    comp_of_vertex[mesh.faces.reshape(-1)] = np.repeat(mesh.components, 3)
    used = comp_of_vertex >= 0
    worst = np.zeros(n)
    np.maximum.at(worst, comp_of_vertex[used], dist[used])
    delta = CONSTANTS["oe_smoothing"]
    return float((np.sum(worst <= tol) + delta) / (n + delta))


def score(mesh: BuildingMesh | None, footprint: BaseGeometry | None = None) -> BMQIResult:
    """BMQI of one building mesh; ``footprint`` defaults to the mesh's own ground faces.

    An empty or missing mesh scores 0 everywhere.
    """
    if mesh is None or len(mesh.faces) == 0:
        return BMQIResult(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    adj, smo, geom = s_adj(mesh), s_smo(mesh), s_geom(mesh)
    aa = _gmean([adj, smo, geom])
    fv = r_fv(mesh)
    oe = r_oe(mesh, footprint)
    return BMQIResult(_gmean([aa, fv, oe]), aa, fv, oe, adj, smo, geom)


def definition() -> dict[str, Any]:
    """The BMQI definition for output metadata (``cw_bmqi_definition``)."""
    return {"name": "BMQI (Building Mesh Quality Index)", "reference": "cityweaver.quality.bmqi",
            **CONSTANTS}
