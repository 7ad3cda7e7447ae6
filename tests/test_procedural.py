"""Procedural baselines and the Solid builder: closed shells, exact footprints, right heights."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from shapely.geometry import Polygon, box
from shapely.geometry.polygon import orient

from cityweaver.generate.baselines import choose_shape, lod1_shell, procedural_shell
from cityweaver.generate.options import RoofParams
from cityweaver.geometry.footprint import MIN_EDGE, FootprintError, clean_footprint
from cityweaver.geometry.shell import compact, is_closed, shell_from_triangles, solid_geometry
from cityweaver.geometry.surfaces import SURFACE_GROUND, SURFACE_ROOF, SURFACE_WALL
from cityweaver.io.cityjson import write_stream
from cityweaver.io.cityjson.schema import validate_file
from cityweaver.io.features import Feature, ListStream


def _poly_area_3d(v: np.ndarray, ring: list[int]) -> np.ndarray:
    """Newell vector area (normal * area) of a ring."""
    p = v[ring]
    return 0.5 * np.cross(p, np.roll(p, -1, axis=0)).sum(axis=0)


def _check_shell(shell, footprint: Polygon, ground: float, height: float) -> None:
    v = shell.vertices
    assert is_closed(shell), "every edge shared by exactly two faces, opposite directions"
    assert v[:, 2].min() == pytest.approx(ground)
    assert v[:, 2].max() == pytest.approx(ground + height, abs=1e-6)
    areas = {t: np.zeros(3) for t in (SURFACE_GROUND, SURFACE_WALL, SURFACE_ROOF)}
    for rings, t in zip(shell.polygons, shell.types, strict=True):
        areas[t] += sum(_poly_area_3d(v, r) for r in rings)  # holes run the other way
    # floor faces down with the footprint's area, roof projects onto the same area facing up
    assert -areas[SURFACE_GROUND][2] == pytest.approx(footprint.area, rel=1e-6)
    assert areas[SURFACE_ROOF][2] == pytest.approx(footprint.area, rel=1e-6)
    # a closed, outward shell: the vector areas cancel
    total = sum(areas.values())
    assert np.abs(total).max() < 1e-6 * max(footprint.area, 1.0)
    # every vertex stands on or inside the footprint (no overhang)
    from shapely.geometry import Point
    grown = footprint.buffer(1e-6)
    assert all(grown.contains(Point(x, y)) for x, y in v[:, :2])


@st.composite
def convex_footprints(draw) -> Polygon:
    """Random convex polygons 4-40 m across (hulls of random points)."""
    n = draw(st.integers(3, 9))
    pts = draw(st.lists(st.tuples(st.floats(0, 30), st.floats(0, 30)), min_size=n, max_size=n))
    hull = Polygon(pts).convex_hull
    if (not isinstance(hull, Polygon) or hull.area < 20
            or hull.minimum_rotated_rectangle.length < 10):
        hull = box(0, 0, 12, 8)
    return orient(hull, 1.0)


@settings(max_examples=60, deadline=None)
@given(fp=convex_footprints(), height=st.floats(3, 30), pitch=st.floats(10, 50),
       shape=st.sampled_from(["auto", "hip", "gable"]))
def test_pitched_roofs_are_closed_and_fit_the_footprint(fp, height, pitch, shape):
    params = RoofParams(pitch_deg=pitch, shape=shape, max_area=10_000)
    shell, got = procedural_shell(fp, 12.5, height, params)
    _check_shell(shell, clean_footprint(fp), 12.5, height)
    assert got in ("hip", "gable", "flat")


@settings(max_examples=30, deadline=None)
@given(fp=convex_footprints(), height=st.floats(0.5, 50))
def test_lod1_is_a_closed_box(fp, height):
    shell = lod1_shell(fp, -3.0, height)
    _check_shell(shell, clean_footprint(fp), -3.0, height)
    assert len(shell.polygons) == len(clean_footprint(fp).exterior.coords) - 1 + 2


def test_gable_on_a_rectangle_has_two_roof_planes_and_gable_walls():
    shell, shape = procedural_shell(box(0, 0, 12, 7), 0.0, 9.0, RoofParams(pitch_deg=35))
    assert shape == "gable"
    assert shell.types.count(SURFACE_ROOF) == 2
    # the two short walls (x = 0 and x = 12) rise to the ridge: pentagons
    pentagons = [r for r, t in zip(shell.polygons, shell.types, strict=True)
                 if t == SURFACE_WALL and len(r[0]) == 5]
    assert len(pentagons) == 2
    ridge = shell.vertices[shell.vertices[:, 2] > 8.999]
    assert np.allclose(ridge[:, 1], 3.5)  # ridge along the long axis, mid-way
    eave = 9.0 - math.tan(math.radians(35)) * 3.5
    assert shell.vertices[:, 2][shell.vertices[:, 2] > 0].min() == pytest.approx(eave)


def test_hip_on_a_square_is_a_pyramid():
    shell, shape = procedural_shell(box(0, 0, 10, 10), 0.0, 8.0, RoofParams(shape="hip"))
    assert shape == "hip"
    assert shell.types.count(SURFACE_ROOF) == 4 and len(shell.vertices) == 9


def test_low_building_keeps_its_eave_by_lowering_the_pitch_or_going_flat():
    shell, shape = procedural_shell(box(0, 0, 30, 18), 0.0, 3.0, RoofParams(pitch_deg=40))
    assert shape == "flat"  # 2 m eave leaves 1 m rise over 9 m: under the 5 degree floor
    shell, shape = procedural_shell(box(0, 0, 10, 6), 0.0, 6.0, RoofParams(pitch_deg=60))
    assert shape == "gable"
    z = shell.vertices[:, 2]
    assert z[z > 0].min() == pytest.approx(3.0)  # eave at min_eave_share * height


def test_complex_and_large_footprints_get_flat_roofs():
    courtyard = box(0, 0, 15, 15).difference(box(5, 5, 10, 10))
    assert choose_shape(orient(courtyard), RoofParams()) == "flat"
    assert choose_shape(box(0, 0, 40, 30), RoofParams()) == "flat"
    shell, shape = procedural_shell(courtyard, 0.0, 10.0)
    assert shape == "flat"
    _check_shell(shell, courtyard, 0.0, 10.0)
    assert any(len(rings) == 2 for rings in shell.polygons)  # floor and roof keep the hole


@st.composite
def orthogonal_non_convex_footprints(draw) -> Polygon:
    """L, T and U shapes: a 6-24 m block with one or two notches cut from its sides."""
    w, d = draw(st.floats(6, 24)), draw(st.floats(6, 24))
    poly = box(0, 0, w, d)
    for _ in range(draw(st.integers(1, 2))):
        side = draw(st.sampled_from(["n", "e", "s", "w", "ne", "sw"]))
        a, b = draw(st.floats(0.15, 0.45)), draw(st.floats(0.2, 0.45))
        cut = {"n": box(w * a, d * (1 - b), w * (a + 0.4), d + 1),
               "s": box(w * a, -1, w * (a + 0.4), d * b),
               "e": box(w * (1 - b), d * a, w + 1, d * (a + 0.4)),
               "w": box(-1, d * a, w * b, d * (a + 0.4)),
               "ne": box(w * (1 - a), d * (1 - b), w + 1, d + 1),
               "sw": box(-1, -1, w * a, d * b)}[side]
        poly = poly.difference(cut)
    if not isinstance(poly, Polygon) or poly.interiors:
        poly = Polygon([(0, 0), (10, 0), (10, 4), (4, 4), (4, 10), (0, 10)])
    # two notches a centimetre apart make a step the cleaning cuts off at a slant (inwards,
    # tested in test_geometry): then the corners are no longer right angles
    ring = np.asarray(poly.exterior.coords)
    assume(np.hypot(*np.diff(ring, axis=0).T).min() >= 2 * MIN_EDGE)
    return orient(poly, 1.0)


def _validator_codes(shell, oid: str = "b") -> list[int]:
    from cityweaver.quality.validate import validate_feature

    geom = solid_geometry(shell)
    report = validate_feature(Feature(oid, {oid: {"type": "Building", "geometry": [geom]}},
                                      shell.vertices))
    return sorted({int(e["code"]) for e in report.errors})


@settings(max_examples=40, deadline=None)
@given(fp=orthogonal_non_convex_footprints(), height=st.floats(5, 25), pitch=st.floats(15, 45))
def test_non_convex_footprints_get_valid_straight_skeleton_hip_roofs(fp, height, pitch):
    params = RoofParams(pitch_deg=pitch, max_area=10_000, max_corners=16)
    shell, shape = procedural_shell(fp, 3.0, height, params)
    assert shape == "hip"  # exact right angles: CGAL keeps every corner, faces are planar
    _check_shell(shell, clean_footprint(fp), 3.0, height)
    roofs = [r for r, t in zip(shell.polygons, shell.types, strict=True) if t == SURFACE_ROOF]
    assert len(roofs) >= len(clean_footprint(fp).exterior.coords) - 1 - 2  # collinear merges
    assert all(_poly_area_3d(shell.vertices, r[0])[2] > 0 for r in roofs)  # facing up
    assert _validator_codes(shell) == []


def test_an_l_shape_gets_the_textbook_skeleton_roof():
    ell = orient(Polygon([(0, 0), (10, 0), (10, 6), (4, 6), (4, 12), (0, 12)]), 1.0)
    assert choose_shape(ell, RoofParams()) == "hip"
    shell, shape = procedural_shell(ell, 0.0, 9.0, RoofParams(pitch_deg=45))
    assert shape == "hip" and shell.types.count(SURFACE_ROOF) == 6
    v = shell.vertices
    eave = 9.0 - 3.0  # the widest arm is 6 m: ridge 3 m in from the eaves at 45 degrees
    assert v[:, 2][v[:, 2] > 0].min() == pytest.approx(eave)
    def at(z: float) -> set[tuple[float, float]]:
        return {tuple(p) for p in np.round(v[np.abs(v[:, 2] - z) < 1e-6][:, :2], 6).tolist()}

    assert at(9.0) == {(3.0, 3.0), (7.0, 3.0)}  # ridge of the 6 m arm
    assert at(8.0) == {(2.0, 4.0), (2.0, 10.0)}  # ridge of the 4 m arm, 1 m lower


def _non_convex_roofs(paths: list[str]) -> list[str]:
    """Roof shapes the non-convex, courtyard-free footprints of real files get; each solid
    is checked with the validator on the way."""
    from cityweaver.generate.baselines import is_convex
    from cityweaver.geometry.extrude import ring_coords
    from cityweaver.geometry.targets import building_input, generation_targets
    from cityweaver.io.inputs import open_buildings

    params, shapes = RoofParams(), []
    for f in open_buildings(paths):
        for oid in generation_targets(f):
            b = building_input(f, oid)
            if b.problem:
                continue
            try:
                poly = clean_footprint(b.footprint)
            except FootprintError:  # e.g. a 22 m x 4 cm "building" in Osaka: no solid at all
                continue
            ring = ring_coords(poly.exterior.coords)
            if (is_convex(ring) or poly.interiors or poly.area > params.max_area
                    or len(ring) > params.max_corners):
                continue
            shell, shape = procedural_shell(b.footprint, b.ground_z, b.height, params)
            assert _validator_codes(shell, oid) == [], oid
            shapes.append(shape)
    return shapes


def test_real_non_convex_sample_footprints_get_valid_hip_roofs(samples):
    shapes = _non_convex_roofs(sorted(str(p) for p in samples.glob("*.gml")))
    assert shapes.count("hip") >= 3


def test_real_non_convex_corpus_footprints_get_valid_hip_roofs(corpus):
    """All PLATEAU corpus files: L/T/U footprints within the size limits get a skeleton hip
    roof (flat only where CGAL refuses or the pitch would be too low), all validator-clean."""
    shapes = _non_convex_roofs(sorted(str(p) for p in (corpus / "plateau").glob("*/*.gml")))
    print(f"non-convex PLATEAU footprints: {len(shapes)}, hip {shapes.count('hip')}")
    assert len(shapes) >= 100 and shapes.count("hip") >= 0.9 * len(shapes)


def test_bad_footprints_and_heights_are_clear_errors():
    bowtie = Polygon([(0, 0), (10, 10), (10, 0), (0, 10)])
    with pytest.raises(FootprintError, match="self-intersection"):
        procedural_shell(bowtie, 0.0, 5.0)
    with pytest.raises(FootprintError, match="height"):
        procedural_shell(box(0, 0, 5, 5), 0.0, 0.0)
    with pytest.raises(FootprintError, match="height"):
        lod1_shell(box(0, 0, 5, 5), 0.0, float("nan"))
    with pytest.raises(FootprintError, match="empty"):
        lod1_shell(Polygon(), 0.0, 3.0)


def test_triangles_merge_into_polygons_and_stay_closed():
    """A triangulated box (as the model would emit it) comes back as 6 quads."""
    shell = lod1_shell(box(0, 0, 8, 5), 0.0, 4.0)
    tris, types = [], []
    for rings, t in zip(shell.polygons, shell.types, strict=True):
        r = rings[0]
        tris += [[r[0], r[k], r[k + 1]] for k in range(1, len(r) - 1)]
        types += [t] * (len(r) - 2)
    merged = shell_from_triangles(shell.vertices, np.array(tris), np.array(types))
    assert len(merged.polygons) == 6 and all(len(r[0]) == 4 for r in merged.polygons)
    assert is_closed(merged)
    unmerged = shell_from_triangles(shell.vertices, np.array(tris), np.array(types), merge=False)
    assert len(unmerged.polygons) == 12 and is_closed(unmerged)


def test_solid_is_schema_valid_with_semantics(tmp_path):
    shell, _ = procedural_shell(box(100, 200, 112, 207), 30.0, 9.0)
    geom = solid_geometry(compact(shell))
    assert geom["lod"] == "2.0"
    names = {s["type"] for s in geom["semantics"]["surfaces"]}
    assert names == {"GroundSurface", "WallSurface", "RoofSurface"}
    assert len(geom["semantics"]["values"][0]) == len(geom["boundaries"][0])
    f = Feature("b1", {"b1": {"type": "Building", "geometry": [geom]}}, shell.vertices)
    out = tmp_path / "one.city.json"
    write_stream(ListStream([f], epsg=6677), str(out))
    assert validate_file(out) == []
    doc = json.loads(out.read_text())
    assert doc["CityObjects"]["b1"]["geometry"][0]["type"] == "Solid"
