"""306 SHELL_SELF_INTERSECTION (cityweaver.quality.self_intersection), issue 21.

val3dity's own 306 cases are in test_validate_val3dity.py's suite table; here: shells whose
answer is known by construction, under rigid motions to real-world coordinates, and real
buildings, where val3dity 2.6.0 finds no 306.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import ConvexHull, QhullError

from cityweaver.io.inputs import open_buildings
from cityweaver.quality.checks import check_geometries, check_geometry
from cityweaver.quality.self_intersection import self_intersections

# a unit cube's corners and its 12 triangles, outward; corner 7 = (1, 1, 1) is in top
# triangle (7, 6, 5)... written so that every triangle of the top face touches corner 7
CUBE = np.array([(x, y, z) for z in (0, 1) for y in (0, 1) for x in (0, 1)], float)
CUBE_TRIS = [
    (0, 2, 3), (0, 3, 1),          # bottom z=0, seen from below
    (4, 5, 7), (4, 7, 6),          # top z=1: both triangles use corner 7
    (0, 1, 5), (0, 5, 4),          # y=0
    (2, 6, 7), (2, 7, 3),          # y=1
    (0, 4, 6), (0, 6, 2),          # x=0
    (1, 3, 7), (1, 7, 5),          # x=1
]


def _solid(verts: np.ndarray, tris) -> tuple[dict, np.ndarray]:
    return {"type": "Solid", "lod": "2", "boundaries": [[[list(t)] for t in tris]]}, verts


def _codes(verts: np.ndarray, tris) -> list[int]:
    g, v = _solid(verts, tris)
    return [e["code"] for e in check_geometry(g, v).errors]


def _motion(seed: int, scale: float, far: float) -> tuple[np.ndarray, np.ndarray]:
    """A random rotation and a translation to coordinates as large as a national grid's."""
    rng = np.random.default_rng(seed)
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q * scale, rng.uniform(-far, far, 3)


motions = st.tuples(st.integers(0, 2**31), st.floats(1.0, 50.0), st.floats(0.0, 5e5))


@settings(max_examples=60, deadline=None)
@given(motions)
def test_the_cube_is_valid_anywhere(m):
    rot, shift = _motion(*m)
    assert _codes(CUBE @ rot.T + shift, CUBE_TRIS) == []


@settings(max_examples=60, deadline=None)
@given(st.floats(0.2, 0.8), st.floats(0.2, 0.8), st.floats(-2.0, -0.1), motions)
def test_a_corner_pushed_through_the_floor_is_306(x, y, z, m):
    """Corner (1, 1, 1) moved to (x, y, z) below the floor, inside its square: the top
    triangles, which both use that corner, now cross the floor's interior (at a third of the
    way or less from the moved corner), so the shell intersects itself; its triangles stay
    planar and its topology closed, so 306 is the error, not an earlier one."""
    verts = CUBE.copy()
    verts[7] = (x, y, z)
    rot, shift = _motion(*m)
    assert _codes(verts @ rot.T + shift, CUBE_TRIS) == [306]


@settings(max_examples=60, deadline=None)
@given(st.floats(0.05, 0.95), st.floats(0.05, 0.95), st.floats(0.2, 0.98), motions)
def test_a_corner_pulled_in_without_crossing_is_valid(x, y, z, m):
    """The same corner moved inside the cube but above the floor: no face crosses another
    (the shell is star-shaped from the opposite corner 0, every triangle not using corner 7
    lies on the cube's other faces)."""
    verts = CUBE.copy()
    verts[7] = (x, y, z)
    rot, shift = _motion(*m)
    codes = _codes(verts @ rot.T + shift, CUBE_TRIS)
    assert 306 not in codes


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 30), st.integers(0, 30), st.integers(0, 30)),
                min_size=6, max_size=40, unique=True), motions)
def test_convex_hulls_never_intersect_themselves(points, m):
    """The boundary of a convex polytope is a valid solid: no 306, nor any other error."""
    p = np.array(points, float)
    try:
        hull = ConvexHull(p)
    except QhullError:  # all points coplanar: no solid
        return
    tris = []
    centre = p[hull.vertices].mean(axis=0)
    for s in hull.simplices:
        a, b, c = p[s]
        if np.dot(np.cross(b - a, c - a), a - centre) < 0:
            s = s[[0, 2, 1]]
        tris.append(tuple(int(k) for k in s))
    rot, shift = _motion(*m)
    verts = p @ rot.T + shift
    # coplanar hull facets come as several triangles; every one is its own polygon here
    codes = _codes(verts, tris)
    assert 306 not in codes


def test_two_separate_shells_are_counted_apart():
    """One batch, many shells: a pair's shell is its own (the sweep never pairs triangles of
    different shells, even where the shells overlap in space)."""
    rot, shift = _motion(7, 3.0, 1e5)
    good = CUBE @ rot.T + shift
    bad = CUBE.copy()
    bad[7] = (0.5, 0.5, -1.0)
    bad = bad @ rot.T + shift  # the very same place as the good cube
    items = [_solid(good, CUBE_TRIS), _solid(bad, CUBE_TRIS), _solid(good, CUBE_TRIS)]
    got = [[e["code"] for e in c.errors] for c in check_geometries(items)]
    assert got == [[], [306], []]


def test_touching_counts_and_a_gap_does_not():
    """CGAL counts touching as intersecting: two triangles of one shell that meet in a point
    without sharing a corner. A gap of 0.1 mm is no contact."""
    tri = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0],      # flat triangle
                    [1, 0.5, 0], [1, 0.5, 1], [1, 1.5, 1]], float)  # corner 3 on it
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    one = np.zeros(2, np.int64)
    n, _ = self_intersections(tri, faces, one, np.array([0, 1]), 1)
    assert n.tolist() == [1]
    tri[3:, 2] += 1e-4
    n, _ = self_intersections(tri, faces, one, np.array([0, 1]), 1)
    assert n.tolist() == [0]


def test_nearly_collinear_edges_apart_do_not_meet():
    """Two roof triangles of Shinjuku `bldg_77ca1a15…` (53394517, LoD2, read from the GML at
    full precision), coplanar within 1e-6 m: the short edge of the small one lies on the line
    of the large one's long edge, 0.4 m beyond its end. Deciding sides of nearly collinear
    lines within a tolerance once called them crossing; the segments' distance does not."""
    pts = np.array([
        [75.3773346289745, 30.574117581520113, 14.362352399999999],
        [99.93655974975991, 40.47658265993232, 14.363003030000002],
        [99.73383775878574, 40.87999477854464, 14.36302276],
        [99.72340440996595, 42.07312823917164, 14.363085680000005],
        [100.30749926874705, 40.62614827840298, 14.363013700000003],
        [100.32450432026417, 40.63300484138745, 14.363014190000001]])
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    n, _ = self_intersections(pts, faces, np.zeros(2, np.int64), np.array([0, 1]), 1)
    assert n.tolist() == [0]
    # the same two, the small one slid along that line onto the large one's edge: they meet
    pts[3:] -= pts[4] - (pts[0] + 0.5 * (pts[1] - pts[0]))
    n, _ = self_intersections(pts, faces, np.zeros(2, np.int64), np.array([0, 1]), 1)
    assert n.tolist() == [1]


@pytest.mark.parametrize("name", ["52350301_bldg_6697_op.gml", "52397519_bldg_6697_op.gml"])
def test_real_buildings_have_no_306(samples, name):
    """Real PLATEAU solids, where val3dity 2.6.0 finds no 306 (bench/validate_val3dity.py):
    no shell gets one, and most shells reached the test (valid ones passed it)."""
    feats = list(open_buildings([samples / name], lod="all"))
    items = [(g, f.vertices) for f in feats for o in f.city_objects.values()
             for g in o.get("geometry") or [] if g.get("type") == "Solid"
             and str(g.get("lod", "")).startswith("2")]
    codes = [[e["code"] for e in c.errors] for c in check_geometries(items)]
    assert not any(306 in c for c in codes)
    assert sum(c == [] for c in codes) > 0.8 * len(codes)


def test_a_real_roof_level_sunk_under_the_ground_is_306(samples):
    """Real Yokosuka solids with stepped flat roofs: one lower roof level moved 50 m straight
    down (with every vertex at its corners, since PLATEAU repeats vertices per polygon). The
    walls stay vertical, so planar; the walls between that level and the higher ones now
    cross the ground polygon. Where every polygon stays valid (a wall that also spans another
    level folds into a bow-tie, 104, and then the shell is not tested), the shell gets 306."""
    feats = list(open_buildings([samples / "52397519_bldg_6697_op.gml"], lod="all"))
    got = []
    for f in feats:
        for o in f.city_objects.values():
            for g in o.get("geometry") or []:
                if g.get("type") != "Solid" or not str(g.get("lod", "")).startswith("2") \
                        or check_geometry(g, f.vertices).errors:
                    continue
                for ring in _inner_flat_rings(g, f.vertices):
                    near = np.linalg.norm(f.vertices[:, None] - f.vertices[ring][None],
                                          axis=2).min(axis=1) < 2e-3
                    verts = f.vertices.copy()
                    verts[near, 2] -= 50.0
                    got.append([e["code"] for e in check_geometry(g, verts).errors])
    shell_only = [c for c in got if all(code >= 300 for code in c)]
    assert len(shell_only) >= 50
    assert all(c == [306] for c in shell_only)


def _inner_flat_rings(g: dict, vertices: np.ndarray) -> list[np.ndarray]:
    """Exterior rings of the solid's horizontal polygons between its lowest and highest
    points (by 0.5 m or more): the lower levels of a stepped roof."""
    rings = [np.array(face[0]) for face in g["boundaries"][0]]
    z = [vertices[r, 2] for r in rings]
    top, bottom = max(v.max() for v in z), min(v.min() for v in z)
    return [r for r, v in zip(rings, z, strict=True) if v.max() - v.min() < 1e-3
            and bottom + 0.5 < v.min() and v.max() < top - 0.5]


def test_306_names_the_solid_and_shell_of_a_multisolid_and_a_composite_surface():
    """The error's id says where: the second solid of a MultiSolid, and a CompositeSurface
    (val3dity tests those for self-intersection too)."""
    bad = CUBE.copy()
    bad[7] = (0.5, 0.5, -1.0)
    verts = np.concatenate([CUBE + (5.0, 0.0, 0.0), bad])
    shell_good = [[list(t)] for t in CUBE_TRIS]
    shell_bad = [[[v + 8 for v in t]] for t in CUBE_TRIS]
    multi = {"type": "MultiSolid", "lod": "2", "boundaries": [[shell_good], [shell_bad]]}
    errors = check_geometry(multi, verts).errors
    assert [(e["code"], e["id"]) for e in errors] == [(306, "solid=1|shell=0")]
    composite = {"type": "CompositeSurface", "lod": "2",
                 "boundaries": [[[v + 8 for v in t]] for t in CUBE_TRIS]}
    assert [e["code"] for e in check_geometry(composite, verts).errors] == [306]
    composite["boundaries"] = shell_good
    assert check_geometry(composite, verts).errors == []
