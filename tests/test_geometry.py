"""Geometry core: triangulation, mesh building, classification, footprint, topology."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from cityweaver.geometry import (
    SNAP_TOLERANCE,
    SURFACE_GROUND,
    SURFACE_ROOF,
    SURFACE_WALL,
    footprint,
    mesh_from_feature,
    mesh_from_geometry,
    triangulate_polygon,
)
from cityweaver.io.cityjson import read_cityjson


def _frame(tilt: float, azim: float) -> np.ndarray:
    """A rotation taking the xy plane to a plane tilted by ``tilt`` around azimuth ``azim``."""
    ca, sa, ct, stt = math.cos(azim), math.sin(azim), math.cos(tilt), math.sin(tilt)
    rz = np.array([[ca, -sa, 0], [sa, ca, 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, ct, -stt], [0, stt, ct]])
    return rz @ rx


def _star(radii: list[float]) -> np.ndarray:
    ang = np.linspace(0, 2 * np.pi, len(radii), endpoint=False)
    r = np.asarray(radii)
    return np.stack([r * np.cos(ang), r * np.sin(ang)], axis=1)


def _area2d(p: np.ndarray) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _lift(p2: np.ndarray, rot: np.ndarray, offset: np.ndarray) -> np.ndarray:
    return np.c_[p2, np.zeros(len(p2))] @ rot.T + offset


def _tri_area_normal(pts: np.ndarray, tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c = np.cross(pts[tris[:, 1]] - pts[tris[:, 0]], pts[tris[:, 2]] - pts[tris[:, 0]])
    return 0.5 * np.linalg.norm(c, axis=1), c


polygon_args = {
    "radii": st.lists(st.floats(2.0, 4.0), min_size=3, max_size=24),
    "tilt": st.floats(0, math.pi), "azim": st.floats(0, 2 * math.pi),
    "offset": st.tuples(*[st.floats(-1e5, 1e5)] * 3), "hole": st.booleans()}


@settings(max_examples=150, deadline=None)
@given(**polygon_args)
def test_triangulation_covers_polygon_in_its_plane(radii, tilt, azim, offset, hole):
    """Star-shaped polygons (optionally with a square hole) in any plane, anywhere: the
    triangles cover exactly the polygon's area, all face the polygon's way, n-2+2h of them."""
    rot, off = _frame(tilt, azim), np.asarray(offset)
    outer2 = _star(radii)
    rings2 = [outer2]
    if hole:
        rings2.append(np.array([[0.5, 0.5], [0.5, -0.5], [-0.5, -0.5], [-0.5, 0.5]]))
    rings = [_lift(r, rot, off) for r in rings2]
    tris = triangulate_polygon(rings)
    pts = np.concatenate(rings)
    area, cross = _tri_area_normal(pts, tris)
    expected = _area2d(outer2) - (1.0 if hole else 0.0)
    assert area.sum() == pytest.approx(expected, rel=1e-6, abs=1e-6)
    normal = rot[:, 2]
    assert np.all(cross @ normal > -1e-9)
    assert len(tris) == len(outer2) - 2 + (6 if hole else 0)  # + hole points + 2 per hole


@settings(max_examples=60, deadline=None)
@given(w=st.floats(1, 50), d=st.floats(1, 50), h=st.floats(2, 30),
       x0=st.floats(-1e5, 1e5), y0=st.floats(-1e5, 1e5), z0=st.floats(-10, 100))
def test_box_solid_is_closed_and_classified(w, d, h, x0, y0, z0):
    """A box Solid without semantics: watertight, one component, bottom=ground, sides=walls,
    top=roof, footprint = w·d, outward normals."""
    verts, geom = _box(w, d, h, x0, y0, z0)
    m = mesh_from_geometry(geom, verts)
    assert len(m.faces) == 12
    assert np.all(m.edge_face_count == 2)
    assert m.n_components == 1
    assert not m.semantic
    assert m.poly_type.tolist() == [SURFACE_GROUND, SURFACE_ROOF] + [SURFACE_WALL] * 4
    assert footprint(m).area == pytest.approx(w * d, abs=2e-3 * (w + d))  # 1 mm grid
    centre = verts.mean(axis=0)
    fc = m.vertices[m.faces].mean(axis=1)
    assert np.all(np.einsum("ij,ij->i", m.face_normals, fc - centre) > 0)
    assert m.face_areas.sum() == pytest.approx(2 * (w * d + w * h + d * h), rel=1e-6)


def _box(w, d, h, x0=0.0, y0=0.0, z0=0.0):
    v = np.array([[0, 0, 0], [w, 0, 0], [w, d, 0], [0, d, 0],
                  [0, 0, h], [w, 0, h], [w, d, h], [0, d, h]], dtype=float) + [x0, y0, z0]
    shell = [[[0, 3, 2, 1]], [[4, 5, 6, 7]], [[0, 1, 5, 4]], [[1, 2, 6, 5]],
             [[2, 3, 7, 6]], [[3, 0, 4, 7]]]
    return v, {"type": "Solid", "lod": "2", "boundaries": [shell]}


def test_tilted_facade_still_a_wall_without_semantics():
    """Classification must not use verticality: a wall leaning 20° is still a wall."""
    v, geom = _box(10, 10, 10)
    v[[5, 6], 0] += 10 * math.tan(math.radians(20))  # lean the x=w facade outwards
    m = mesh_from_geometry(geom, v)
    assert m.poly_type[3] == SURFACE_WALL


def test_snap_merges_vertices_and_drops_duplicates():
    v, geom = _box(5, 5, 5)
    v = np.concatenate([v, v[:1] + 0.0004])  # a copy of vertex 0 within 1 mm
    geom["boundaries"][0][0] = [[8, 3, 2, 1, 1]]  # uses the copy, and a repeated point
    m = mesh_from_geometry(geom, v)
    assert len(m.vertices) == 8
    assert np.all(m.edge_face_count == 2)


def test_semantics_and_parts_from_real_rotterdam(corpus):
    feats = list(read_cityjson(corpus / "cityjson/rotterdam/3-20-DELFSHAVEN.city.json"))
    assert len(feats) > 800
    meshes = [mesh_from_feature(f) for f in feats[:60]]
    assert all(m is not None and m.semantic for m in meshes)
    for f, m in zip(feats[:60], meshes, strict=True):
        assert (m.face_type == SURFACE_ROOF).any() and (m.face_type == SURFACE_WALL).any()
        # triangles cover each polygon's area (Newell) exactly
        geom = f.root["geometry"][0]
        single = mesh_from_geometry(geom, f.vertices)
        assert single.face_areas.sum() == pytest.approx(m.face_areas.sum())
        fp = footprint(m)
        g = m.face_type == SURFACE_GROUND
        projected = float((m.face_areas[g] * np.abs(m.face_normals[g, 2])).sum())
        assert fp.is_valid and fp.area == pytest.approx(projected, rel=1e-2, abs=1e-2)


def test_3dbag_buildingparts_combined_and_lod_choice(corpus):
    """3DBAG: Building has LoD0 only, its BuildingPart LoD1.2/1.3/2.2 → the 2.2 solid is used,
    closed, semantic; min_lod above every geometry → None."""
    feats = list(read_cityjson(corpus / "cityjson/3dbag/5870_ext.jsonl"))[:20]
    for f in feats:
        m = mesh_from_feature(f)
        if m is None:
            continue
        assert m.semantic
        assert len(m.objects) == 1 and m.objects[0] != f.id
        part = f.city_objects[m.objects[0]]
        assert str(part["geometry"][m.geometries[0]]["lod"]) == "2.2"
        assert np.mean(m.edge_face_count == 2) == 1.0
        assert m.n_components == 1
        assert mesh_from_feature(f, min_lod=3) is None
        ground = footprint(m)
        outline = shapely.make_valid(shapely.Polygon(m.vertices[:, :2][
            np.unique(m.faces[m.face_type == SURFACE_GROUND])]).convex_hull)
        assert ground.area <= outline.area + 1e-6


def test_footprint_without_ground_is_projection_outline():
    v, geom = _box(4, 3, 2)
    geom = {"type": "MultiSurface", "lod": "2", "boundaries": geom["boundaries"][0][1:]}
    m = mesh_from_geometry(geom, v)
    assert not (m.face_type == SURFACE_GROUND).any()
    assert footprint(m).area == pytest.approx(12.0)


def test_two_separate_boxes_are_two_components():
    v1, g1 = _box(2, 2, 2)
    v2, _ = _box(2, 2, 2, 10, 0, 0)
    v = np.concatenate([v1, v2])
    shell2 = [[[i + 8 for i in r] for r in s] for s in g1["boundaries"][0]]
    geom = {"type": "MultiSolid", "lod": "2", "boundaries": [g1["boundaries"], [shell2]]}
    m = mesh_from_geometry(geom, v)
    assert m.n_components == 2
    assert np.bincount(m.components).tolist() == [12, 12]
    assert footprint(m).area == pytest.approx(8.0)


@settings(max_examples=30, deadline=None)
@given(sizes=st.lists(st.integers(1, 40), min_size=1, max_size=6),
       scale=st.sampled_from([0.0005, 0.002, 1.0, 300.0]),
       offset=st.floats(-4e6, 4e6), seed=st.integers(0, 2**31 - 1))
def test_snap_groups_equals_one_group_at_a_time(sizes, scale, offset, seed):
    """Snapping many groups in one call (the validator's batches) gives, group by group, what
    snapping each group alone gives: same merged points in the same order, same mapping, and
    points of different groups never merge even where they coincide."""
    from cityweaver.geometry.mesh import snap_groups

    rng = np.random.default_rng(seed)
    base = rng.normal(size=(max(sizes), 3)) * scale + offset
    groups = [base[rng.integers(0, len(base), n)] for n in sizes]  # repeats and shared points
    merged, inv = snap_groups(np.concatenate(groups), np.repeat(np.arange(len(sizes)), sizes),
                              SNAP_TOLERANCE)
    m0, i0 = 0, 0
    for g in groups:
        alone, inv_alone = snap_groups(g, np.zeros(len(g), np.int64), SNAP_TOLERANCE)
        assert np.array_equal(merged[m0:m0 + len(alone)], alone)
        assert np.array_equal(inv[i0:i0 + len(g)] - m0, inv_alone)
        assert np.abs(g - alone[inv_alone]).max() <= SNAP_TOLERANCE * (1 + 1e-6)  # one cell
        m0, i0 = m0 + len(alone), i0 + len(g)
    assert m0 == len(merged)


@st.composite
def _jagged_footprints(draw):
    """Star-shaped polygons with corners jittered by millimetres to decimetres: dents and
    bumps on both sides of every edge, short edges, near-collinear runs."""
    n = draw(st.integers(4, 40))
    cx, cy = draw(st.floats(-1e5, 1e5)), draw(st.floats(-1e5, 1e5))
    base = draw(st.floats(3, 40))
    pts = []
    for k in range(n):
        r = base * (1 + draw(st.floats(-0.01, 0.01)) + draw(st.sampled_from([0, 0, 0.3, -0.2])))
        a = 2 * math.pi * k / n
        pts.append((cx + r * math.cos(a), cy + r * math.sin(a)))
    poly = shapely.Polygon(pts)
    return poly if poly.is_valid else shapely.convex_hull(poly)


@given(_jagged_footprints(), st.sampled_from([0.01, 0.05, 0.2]))
@settings(max_examples=300, deadline=None)
def test_cleaned_footprints_stay_inside_their_input(poly, tol):
    """clean_footprint only cuts area off (issue 21: parts sharing a wall must not overlap in
    the generated solids): the result is valid, inside the input, and loses at most a strip of
    tol (or MIN_EDGE on short edges) along the outline."""
    from cityweaver.geometry.footprint import MIN_EDGE, FootprintError, clean_footprint

    try:
        out = clean_footprint(poly, tol=tol)
    except FootprintError:
        return
    assert out.is_valid and out.exterior.is_ccw
    assert out.difference(poly).area <= 1e-9 * poly.area
    assert poly.area - out.area <= max(tol, MIN_EDGE) * poly.length


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(-2**62, 2**62), max_size=300), st.sampled_from([1, 2, 3]))
def test_sorted_unique_is_np_unique_without_numpy_ma(values, columns):
    """io.arrays.sorted_unique (what the readers and checks use so that numpy.ma is not
    imported) gives np.unique's flattened, sorted distinct values, dtype kept, for any shape."""
    from cityweaver.io.arrays import sorted_unique

    arr = np.array(values[:len(values) // columns * columns], dtype=np.int64).reshape(-1, columns)
    got = sorted_unique(arr)
    want = np.unique(arr)
    assert got.dtype == want.dtype and got.tolist() == want.tolist()
