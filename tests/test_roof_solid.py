"""The roof kernel: primitives → cells → closed 2.5D solids, on synthetic and real footprints."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from shapely.geometry import Polygon, box

from cityweaver.geometry import SURFACE_GROUND, SURFACE_ROOF, SURFACE_WALL, mesh_from_geometry
from cityweaver.geometry.footprint import clean_footprint
from cityweaver.geometry.roof_primitives import KINDS, Primitive, Rect, roof_cells, roof_function
from cityweaver.geometry.roof_solid import AREA_TOL, Cell, PartitionError, solid_from_cells
from cityweaver.geometry.shell import is_closed, solid_geometry
from cityweaver.io.features import Feature
from cityweaver.quality import bmqi
from cityweaver.quality.validate import validate_feature


def _errors(shell) -> list[int]:
    geom = solid_geometry(shell)
    rep = validate_feature(Feature("b", {"b": {"type": "Building", "geometry": [geom]}},
                                   shell.vertices))
    return sorted({int(e["code"]) for e in rep.errors})


def _polygon_area(shell, t: int) -> float:
    total = 0.0
    for rings, typ in zip(shell.polygons, shell.types, strict=True):
        if typ != t:
            continue
        for k, ring in enumerate(rings):
            xy = shell.vertices[ring][:, :2]
            a = abs(0.5 * np.sum(xy[:, 0] * np.roll(xy[:, 1], -1)
                                 - np.roll(xy[:, 0], -1) * xy[:, 1]))
            total += a if k == 0 else -a
    return total


def _check_solid(fp: Polygon, ground: float, prims: list[Primitive]) -> None:
    shell = solid_from_cells(fp, ground, roof_cells(fp, prims), noded=True)
    assert is_closed(shell)
    assert _errors(shell) == []
    # the floor and the roof both cover the footprint exactly (2.5D: no overhang, no gap)
    assert _polygon_area(shell, SURFACE_GROUND) == pytest.approx(fp.area, rel=1e-4, abs=0.01)
    assert _polygon_area(shell, SURFACE_ROOF) == pytest.approx(fp.area, rel=1e-4, abs=0.01)
    # walls are vertical and every vertex lies on the footprint or inside it
    for rings, t in zip(shell.polygons, shell.types, strict=True):
        if t == SURFACE_WALL:
            p = shell.vertices[rings[0]]
            n = np.cross(p[1] - p[0], p[2] - p[0])
            assert abs(n[2]) <= 1e-6 * max(np.linalg.norm(n), 1e-12) + 1e-9
    inside = shapely.contains_xy(fp.buffer(0.002), shell.vertices[:, 0], shell.vertices[:, 1])
    assert inside.all()
    # each roof polygon lies on the roof function (probed inside it, away from step edges)
    for rings, t in zip(shell.polygons, shell.types, strict=True):
        if t != SURFACE_ROOF:
            continue
        p = shell.vertices[rings[0]]
        poly = Polygon(p[:, :2], [shell.vertices[h][:, :2] for h in rings[1:]])
        probe = np.asarray(poly.representative_point().coords)
        a, b, c = np.linalg.lstsq(np.c_[p[:, :2], np.ones(len(p))], p[:, 2], rcond=None)[0]
        z, _ = roof_function(prims, probe)
        assert a * probe[0, 0] + b * probe[0, 1] + c == pytest.approx(
            max(float(z[0]), ground + 0.05), abs=0.01)


@pytest.mark.parametrize("kind", KINDS)
def test_every_kind_on_a_rectangle_is_a_valid_closed_solid(kind):
    fp = box(0, 0, 12, 7)
    prim = Primitive(kind, Rect(6, 3.5, 1, 0, 6, 3.5), 13.0, 16.5, eta=0.4)
    _check_solid(fp, 10.0, [prim])
    shell = solid_from_cells(fp, 10.0, roof_cells(fp, [prim]), noded=True)
    m = mesh_from_geometry(solid_geometry(shell), shell.vertices)
    assert bmqi.score(m, footprint=fp).bmqi >= 0.95


def test_l_shape_two_gables_meet_in_valleys():
    fp = Polygon([(0, 0), (10, 0), (10, 6), (6, 6), (6, 14), (0, 14)])
    a = Primitive("gable", Rect(5, 3, 1, 0, 5, 3), 13, 16)
    b = Primitive("gable", Rect(3, 7, 0, 1, 7, 3), 13, 16)
    _check_solid(fp, 10.0, [a, b])
    cells = roof_cells(fp, [a, b])
    assert len({c.plane for c in cells}) == 4  # two roof planes per wing, no step


def test_stepped_flat_roof_has_a_step_wall_and_holes_stay_holes():
    fp = Polygon([(0, 0), (20, 0), (20, 20), (0, 20)], [[(8, 8), (12, 8), (12, 12), (8, 12)]])
    base = Primitive("flat", Rect(10, 10, 1, 0, 10, 10), 14, 14)
    tower = Primitive("flat", Rect(16, 16, 1, 0, 3, 3), 30, 30)
    _check_solid(fp, 10.0, [base, tower])
    shell = solid_from_cells(fp, 10.0, roof_cells(fp, [base, tower]), noded=True)
    walls = [shell.vertices[r[0]] for r, t in zip(shell.polygons, shell.types, strict=True)
             if t == SURFACE_WALL]
    assert any(w[:, 2].min() >= 14 - 1e-6 and w[:, 2].max() <= 30 + 1e-6 for w in walls)


@st.composite
def _buildings(draw):
    """A rotated rectangle or L footprint, one or two primitives over it."""
    w, d = draw(st.floats(4, 30)), draw(st.floats(4, 20))
    ang = draw(st.floats(0, math.pi))
    c, s = math.cos(ang), math.sin(ang)
    pts = [(0, 0), (w, 0), (w, d), (0, d)]
    if draw(st.booleans()):  # an L: cut a corner
        cw, cd = draw(st.floats(0.2, 0.7)) * w, draw(st.floats(0.2, 0.7)) * d
        pts = [(0, 0), (w, 0), (w, d - cd), (w - cw, d - cd), (w - cw, d), (0, d)]
    ox, oy = draw(st.floats(-5e4, 5e4)), draw(st.floats(-5e4, 5e4))
    fp = Polygon([(ox + x * c - y * s, oy + x * s + y * c) for x, y in pts])
    rect = Rect(ox + (w / 2) * c - (d / 2) * s, oy + (w / 2) * s + (d / 2) * c, c, s, w / 2, d / 2)
    if d > w:
        rect = rect.turned()
    ground = draw(st.floats(-10, 500))
    e = ground + draw(st.floats(2, 12))
    r = e + draw(st.floats(0.5, 8))
    kind = draw(st.sampled_from(KINDS))
    prims = [Primitive(kind, rect, e, r, eta=draw(st.floats(0.1, 0.9)),
                       depth=draw(st.floats(0.3, 1.6)) * rect.b)]
    if draw(st.booleans()):  # a higher main body on part of it, against one long side
        # (a body inside the outline, whose base gets a hole, is left to the validator's own
        # tests: its triangulation of such holes is not val3dity's yet)
        f = draw(st.floats(0.3, 0.8))
        off = rect.b * (1 - f)
        inner = Rect(rect.cx - rect.uy * off, rect.cy + rect.ux * off, rect.ux, rect.uy,
                     rect.a, rect.b * f)
        prims.insert(0, Primitive("flat", rect, e - 1.0, e - 1.0))
        prims[1] = Primitive(kind, inner, e + 1.0, r + 1.0, eta=0.5)
    return fp, ground, prims


@given(_buildings())
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_random_primitive_roofs_are_closed_valid_solids(building):
    fp, ground, prims = building
    try:
        shell = solid_from_cells(fp, ground, roof_cells(fp, prims), noded=True)
    except PartitionError:
        return  # refused is fine (the generator then tries its next candidate); wrong is not
    assert is_closed(shell)
    # node merging may move the outline by millimetres: the kernel's bound is AREA_TOL x perimeter
    tol = AREA_TOL * fp.length + 1e-6 * fp.area
    assert _polygon_area(shell, SURFACE_GROUND) == pytest.approx(fp.area, abs=tol)
    assert _polygon_area(shell, SURFACE_ROOF) == pytest.approx(fp.area, abs=tol)
    for rings in shell.polygons:  # planar within val3dity's 1 cm, simple in its plane
        p = shell.vertices[rings[0]]
        q = p - p.mean(axis=0)
        n = np.linalg.svd(q)[2][-1]
        assert np.abs(q @ n).max() < 0.01
        axes = np.linalg.svd(q)[2][:2]
        flat = [shell.vertices[r] @ axes.T for r in rings]
        assert Polygon(flat[0], flat[1:]).is_valid


def test_cells_that_do_not_tile_the_footprint_are_noded_first():
    """solid_from_cells(noded=False): arbitrary overlapping-edge cells are noded into faces."""
    fp = box(0, 0, 10, 10)
    cells = [Cell(box(0, 0, 5, 10), (0.0, 0.0, 15.0)), Cell(box(5, 0, 10, 10), (0.0, 0.0, 12.0))]
    shell = solid_from_cells(fp, 10.0, cells)
    assert is_closed(shell) and _errors(shell) == []


def test_cleaned_real_footprints_get_valid_roofs(corpus):
    """Every single-primitive shape on the footprints of a real PLATEAU file: the share of
    candidates the kernel builds into valid solids (the generator tries the next otherwise)."""
    from cityweaver.geometry.footprint import FootprintError
    from cityweaver.geometry.roof_fit import outline_rect, shapes
    from cityweaver.geometry.targets import building_input, generation_targets
    from cityweaver.io.inputs import open_buildings

    built = valid = 0
    path = corpus / "plateau" / "27100_osaka-shi" / "52350302_bldg_6697_op.gml"
    for feature in open_buildings([path]):
        for oid in generation_targets(feature):
            b = building_input(feature, oid)
            if b.problem:
                continue
            try:
                fp = clean_footprint(b.usable()[0])
            except FootprintError:
                continue
            rect = outline_rect(fp)
            for _name, prim in shapes(rect)[::3]:
                p = Primitive(prim.kind, prim.rect, b.ground_z + 3.0, b.ground_z + 6.0,
                              prim.eta, prim.depth)
                built += 1
                try:
                    shell = solid_from_cells(fp, b.ground_z, roof_cells(fp, [p]), noded=True)
                except PartitionError:
                    continue
                valid += is_closed(shell) and not _errors(shell)
    assert built > 500
    assert valid / built >= 0.97, (valid, built)
