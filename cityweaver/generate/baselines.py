"""Non-learned LoD2.0 baselines from footprint + height: hip / gable / flat roofs and LoD1 boxes.

These are what ``--method procedural`` and ``--method lod1`` produce, and what the model path
falls back to when every sampling round fails, so they must never fail on a usable footprint.

Hip roofs come from the straight skeleton. For a convex footprint the straight-skeleton roof
is exactly the lower envelope of the planes that rise from each footprint edge at the pitch
(z = eave + tan(pitch) * distance to the edge's line), so each roof face is the footprint
clipped by half-planes: exact, robust, no event queue. A gable roof is the same envelope
without the planes of the two short edges of a (near-)rectangle, whose walls then rise to the
ridge. For a non-convex footprint (L, T, U shapes) the envelope would dip below the eaves, so
the roof comes from CGAL's straight skeleton (``compas_cgal``, with its event queue) instead;
where that is not installed or fails, the roof is flat. Very large or very complex footprints
and ones with courtyards get flat roofs, as LoD2 city models mostly do for such buildings.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from shapely.geometry import Polygon

from cityweaver.generate.methods import Method
from cityweaver.generate.options import RoofParams
from cityweaver.generate.scoring import Outcome, safe_score
from cityweaver.geometry.extrude import add_walls, prism, ring_coords
from cityweaver.geometry.footprint import FootprintError, clean_footprint
from cityweaver.geometry.shell import Shell, compact, fix_t_junctions
from cityweaver.geometry.surfaces import SURFACE_GROUND, SURFACE_ROOF
from cityweaver.geometry.targets import BuildingInput

ROOF_SHAPES = ("auto", "hip", "gable", "flat")
DEFAULT_ROOF = RoofParams()


def _clip(poly: np.ndarray, a: np.ndarray, b: float) -> np.ndarray:
    """Convex polygon (k, 2) clipped to the half-plane a·p <= b (Sutherland–Hodgman)."""
    if not len(poly):
        return poly
    s = poly @ a - b
    out: list[np.ndarray] = []
    nxt_p, nxt_s = np.roll(poly, -1, axis=0), np.roll(s, -1)
    for p, sp, q, sq in zip(poly, s, nxt_p, nxt_s, strict=True):
        if sp <= 0:
            out.append(p)
        if (sp < 0 < sq) or (sq < 0 < sp):
            out.append(p + (q - p) * (sp / (sp - sq)))
    return np.asarray(out).reshape(-1, 2)


def _edge_planes(ring: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inward unit normals n_k and offsets c_k with distance_k(p) = n_k·p - c_k."""
    d = np.roll(ring, -1, axis=0) - ring
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    n = np.c_[-d[:, 1], d[:, 0]]
    return n, np.einsum("ij,ij->i", n, ring)


def _envelope_faces(ring: np.ndarray, active: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """Roof faces (edge k, region polygon) of the lower envelope of the active edges' planes."""
    n, c = _edge_planes(ring)
    faces = []
    for k in np.flatnonzero(active):
        region = ring.copy()
        for j in np.flatnonzero(active):
            if j != k:  # d_k <= d_j  <=>  (n_k - n_j)·p <= c_k - c_j
                region = _clip(region, n[k] - n[j], c[k] - c[j])
        if len(region) >= 3 and Polygon(region).area > 1e-6:
            faces.append((int(k), region))
    return faces


def is_convex(ring: np.ndarray, tol: float = 1e-9) -> bool:
    """Counter-clockwise ring turns left (or straight) at every corner."""
    d = np.roll(ring, -1, axis=0) - ring
    cross = d[:, 0] * np.roll(d, -1, axis=0)[:, 1] - d[:, 1] * np.roll(d, -1, axis=0)[:, 0]
    return bool(np.all(cross >= -tol * np.linalg.norm(d, axis=1) ** 2))


def choose_shape(footprint: Polygon, params: RoofParams) -> str:
    """Which roof the footprint gets: 'hip', 'gable' or 'flat'."""
    if params.shape == "flat":
        return "flat"
    ring = ring_coords(footprint.exterior.coords)
    if footprint.interiors or footprint.area > params.max_area or len(ring) > params.max_corners:
        return "flat"
    if not is_convex(ring):
        return "hip" if skeleton_available() else "flat"
    if params.shape in ("hip", "gable"):
        return "gable" if params.shape == "gable" and len(ring) == 4 else "hip"
    if len(ring) == 4:
        sides = np.linalg.norm(np.roll(ring, -1, axis=0) - ring, axis=1)
        if max(sides) / max(min(sides), 1e-9) >= params.gable_aspect:
            return "gable"
    return "hip"


def pitched_roof(footprint: Polygon, ground_z: float, height: float, shape: str,
                 params: RoofParams) -> Shell | None:
    """Hip or gable roof, ridge at ``ground_z + height``; None if too flat (or no skeleton)."""
    ring = ring_coords(footprint.exterior.coords)
    if not is_convex(ring):
        return skeleton_roof(ring, ground_z, height, params)
    active = np.ones(len(ring), dtype=bool)
    if shape == "gable":
        sides = np.linalg.norm(np.roll(ring, -1, axis=0) - ring, axis=1)
        short = int(np.argmin(sides[:2]))  # edges short and short+2 are the gable ends
        active[[short, short + 2]] = False
    faces = _envelope_faces(ring, active)
    n, c = _edge_planes(ring)
    depth = max(float((reg @ n[k] - c[k]).max()) for k, reg in faces)
    se = _slope_and_eave(depth, ground_z, height, params)
    if se is None:
        return None
    slope, eave = se
    return _assemble_pitched(ring, faces, n, c, ground_z, eave, slope)


def _assemble_pitched(ring: np.ndarray, faces: list[tuple[int, np.ndarray]], n: np.ndarray,
                      c: np.ndarray, ground_z: float, eave: float, slope: float) -> Shell:
    """Floor, walls up to the roof line, and the lifted roof faces; welded and T-fixed."""
    k_ring = len(ring)
    pts: list[np.ndarray] = [np.c_[ring, np.full(k_ring, ground_z)]]
    roof_ids: list[list[int]] = []
    base = k_ring
    for k, reg in faces:
        z = eave + slope * (reg @ n[k] - c[k])
        pts.append(np.c_[reg, z])
        roof_ids.append(list(range(base, base + len(reg))))
        base += len(reg)
    verts = np.vstack(pts)
    top = [_top_of_edge(verts[k_ring:], ring[k], ring[(k + 1) % k_ring]) + k_ring
           for k in range(k_ring)]
    shell = Shell(verts)
    shell.add([list(reversed(range(k_ring)))], SURFACE_GROUND)
    add_walls(shell, list(range(k_ring)), [t.tolist() for t in top])
    for ids in roof_ids:
        shell.add([ids], SURFACE_ROOF)
    return fix_t_junctions(compact(shell))


def _slope_and_eave(depth: float, ground_z: float, height: float,
                    params: RoofParams) -> tuple[float, float] | None:
    """Roof slope and eave height for a roof ``depth`` m deep; None if it would be too flat."""
    min_eave = max(params.min_eave, params.min_eave_share * height)
    slope = min(math.tan(math.radians(params.pitch_deg)), (height - min_eave) / max(depth, 1e-9))
    if slope < math.tan(math.radians(params.min_pitch_deg)):
        return None
    return slope, ground_z + height - slope * depth


def skeleton_available() -> bool:
    """Whether CGAL's straight skeleton (``compas_cgal``) can be imported."""
    return _skeleton_extruder() is not None


def _skeleton_extruder() -> Any:
    """CGAL's skeleton extrusion (polygon faces, not compas's re-triangulated mesh), or None.

    compas_cgal's public ``extrude`` ear-clips the faces again and fails on some real
    footprints, so the compiled function it wraps is called directly (pinned to 0.10.x).
    """
    try:
        from compas_cgal import _straight_skeleton_2, _types_std  # noqa: F401
    except ImportError:
        return None
    return getattr(_straight_skeleton_2, "extrude_straight_skeleton", None)


def skeleton_faces(ring: np.ndarray) -> tuple[np.ndarray, list[list[int]]] | None:
    """The straight-skeleton roof of a counter-clockwise ring at unit slope.

    Vertices (x, y, d), d the distance the wavefront travelled (the height at 45°; the ring's
    own corners at d = 0, in CGAL's copy), and the roof faces as vertex-id lists; None when
    CGAL is missing or fails on the ring.
    """
    run = _skeleton_extruder()
    if run is None:
        return None
    pts = np.ascontiguousarray(np.c_[ring, np.zeros(len(ring))], dtype=np.float64)
    try:
        v, faces = run(pts, [], [[1.0] * len(ring)], False, -1.0)
    except Exception:  # noqa: BLE001 - CGAL refusing a ring just means a flat roof
        return None
    v = np.asarray(v, dtype=np.float64)
    roof = [list(f) for f in faces if v[list(f), 2].max() > 1e-9]  # the base lies at d = 0
    if not roof or not np.isfinite(v).all():
        return None
    return v, roof


def _skeleton_ring(ring: np.ndarray, v: np.ndarray) -> np.ndarray | None:
    """The corners CGAL kept, in ring order; None if dropping the others moves the outline
    outwards.

    CGAL merges nearly collinear edges (a corner a centimetre off the line); the walls and
    floor then follow the merged outline, which must stay inside the footprint so that parts
    sharing a wall do not overlap.
    """
    base = v[v[:, 2] <= 1e-9, :2]
    d = np.abs(ring[:, None, :] - base[None, :, :]).max(axis=2).min(axis=1)
    kept = ring[d < 1e-9]
    if len(kept) == len(ring):
        return ring
    if len(kept) < 3 or not Polygon(ring).buffer(1e-7).contains(Polygon(kept)):
        return None  # the merged outline would reach outside the footprint (issue 21: 601)
    return kept


def _upward(v: np.ndarray, face: list[int]) -> list[int]:
    """The face's vertex ids ordered so that its normal points up (no roof face is vertical)."""
    xy = v[face, :2]
    area2 = float(np.sum(xy[:, 0] * np.roll(xy[:, 1], -1) - np.roll(xy[:, 0], -1) * xy[:, 1]))
    return face if area2 > 0 else face[::-1]


def skeleton_roof(ring: np.ndarray, ground_z: float, height: float,
                  params: RoofParams) -> Shell | None:
    """Hip roof on any simple footprint (non-convex too) from the straight skeleton.

    All eaves are at one height, so each wall is a rectangle; CGAL's planar faces are the
    roof polygons (a face may span two collinear edges), welded onto the walls' tops.
    """
    sk = skeleton_faces(ring)
    if sk is None:
        return None
    v, roof_faces = sk
    kept = _skeleton_ring(ring, v)
    se = None if kept is None else _slope_and_eave(float(v[:, 2].max()), ground_z, height, params)
    if kept is None or se is None:
        return None
    ring = kept
    slope, eave = se
    k = len(ring)
    shell = Shell(np.vstack([np.c_[ring, np.full(k, ground_z)], np.c_[ring, np.full(k, eave)],
                             np.c_[v[:, :2], eave + slope * v[:, 2]]]))
    shell.add([list(reversed(range(k)))], SURFACE_GROUND)
    add_walls(shell, list(range(k)), [[k + i, k + (i + 1) % k] for i in range(k)])
    for face in roof_faces:
        shell.add([[i + 2 * k for i in _upward(v, face)]], SURFACE_ROOF)
    shell = fix_t_junctions(compact(shell))
    return shell if _roof_faces_ok(shell) else None


PLANARITY_TOL = 0.005  # metres: half val3dity's 0.01 m, so the millimetre grid cannot tip it over


def _roof_faces_ok(shell: Shell) -> bool:
    """Every roof polygon simple in plan and planar within ``PLANARITY_TOL``.

    CGAL merges the faces of (nearly) collinear edges into one, which can leave a face a
    centimetre out of plane or touching itself; such a roof is rebuilt flat instead.
    """
    for rings, t in zip(shell.polygons, shell.types, strict=True):
        if t != SURFACE_ROOF:
            continue
        p = shell.vertices[rings[0]]
        if len(set(rings[0])) != len(rings[0]) or not Polygon(p[:, :2]).is_valid:
            return False
        q = p - p.mean(axis=0)
        normal = np.linalg.svd(q)[2][-1]  # of the best-fit plane
        if np.abs(q @ normal).max() > PLANARITY_TOL:
            return False
    return True


def _top_of_edge(roof_pts: np.ndarray, a: np.ndarray, b: np.ndarray,
                 tol: float = 1e-6) -> np.ndarray:
    """Indices of roof points above edge a-b (on its vertical plane), ordered from a to b."""
    d = b - a
    length = float(np.linalg.norm(d))
    t = (roof_pts[:, :2] - a) @ d / length**2
    off = np.abs((roof_pts[:, 0] - a[0]) * d[1] - (roof_pts[:, 1] - a[1]) * d[0]) / length
    on = np.flatnonzero((off < tol * max(length, 1.0)) & (t > -tol) & (t < 1 + tol))
    on = on[np.argsort(t[on], kind="stable")]
    # one point per position along the edge (regions share their corners): keep the first
    keys = np.round(t[on] * length / 1e-4).astype(np.int64)
    _, first = np.unique(keys, return_index=True)
    return on[np.sort(first)]


def procedural_shell(footprint: Polygon, ground_z: float, height: float,
                     params: RoofParams = DEFAULT_ROOF) -> tuple[Shell, str]:
    """The procedural LoD2.0 shell and the roof shape it got ('hip', 'gable' or 'flat')."""
    poly = clean_footprint(footprint)
    _check_height(height)
    shape = choose_shape(poly, params)
    if shape != "flat":
        shell = pitched_roof(poly, ground_z, height, shape, params)
        if shell is not None:
            return shell, shape
    return compact(prism(poly, ground_z, ground_z + height)), "flat"


def lod1_shell(footprint: Polygon, ground_z: float, height: float) -> Shell:
    """Plain extrusion of the footprint to ``height`` (the ``--method lod1`` baseline)."""
    poly = clean_footprint(footprint)
    _check_height(height)
    return compact(prism(poly, ground_z, ground_z + height))


def _check_height(height: float) -> None:
    if height is None or not math.isfinite(height) or height <= 0.1:
        raise FootprintError(f"no usable height ({height!r} m)")


class _Baseline(Method):
    """A non-learned method: one solid per building from its footprint and height, scored."""

    def shell(self, b: BuildingInput) -> tuple[Shell, str]:
        """The solid and the name of its roof (cw_roof_type)."""
        raise NotImplementedError

    def run(self, inputs: list[BuildingInput], epsg: int | None, chunk: int) -> list[Outcome]:
        return [self.outcome(b) for b in inputs]

    def outcome(self, b: BuildingInput) -> Outcome:
        """The building's solid and its scores, or why there is none."""
        try:
            shell, roof = self.shell(b)
        except FootprintError as e:
            return Outcome(None, self.name, message=str(e))
        out = Outcome(shell, self.name, rounds=0, roof_type=roof)
        if self.options.score:
            out.bmqi, out.errors = safe_score(shell, clean_footprint(b.footprint), b.object_id)
        return out


class ProceduralMethod(_Baseline):
    """``--method procedural``: hip, gable or flat roofs (the model's fallback too)."""

    name = "procedural"

    def shell(self, b: BuildingInput) -> tuple[Shell, str]:
        footprint, ground_z, height = b.usable()
        return procedural_shell(footprint, ground_z, height, self.options.roof)


class LoD1Method(_Baseline):
    """``--method lod1``: the footprint extruded to the height."""

    name = "lod1"

    def shell(self, b: BuildingInput) -> tuple[Shell, str]:
        return lod1_shell(*b.usable()), "flat"
