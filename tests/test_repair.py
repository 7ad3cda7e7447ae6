"""Shell repair (cityweaver.geometry.repair): T-junctions split and one-loop holes filled, on
random prisms (hypothesis) checked by the validator's own shell checks, and on real NRW
buildings from the corpus."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cityweaver.geometry.repair import (
    boundary_loops,
    fill_type,
    repair_feature,
    repair_shell,
    ring_edges,
    split_t_junctions,
    unpaired_edges,
)
from cityweaver.geometry.triangulate import triangulate_rings
from cityweaver.quality.checks import check_geometry

NRW_FILE = "citygml-de/nrw/LoD2_32_364_5650_1_NW.gml"


def prism(n: int, radius: float, height: float, roof_tilt: float) -> tuple[np.ndarray, list]:
    """A closed, outward-oriented prism over a regular n-gon whose top is a plane tilted by
    ``roof_tilt`` (its height varies by ± roof_tilt / 2)."""
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    x, y = radius * np.cos(a), radius * np.sin(a)
    bottom = np.stack([x, y, np.zeros(n)], axis=1)
    top = np.stack([x, y, height * (1 + roof_tilt * x / (2 * radius))], axis=1)
    pts = np.concatenate([bottom, top])
    polys = [[np.arange(n)[::-1].copy()], [np.arange(n, 2 * n)]]
    for i in range(n):
        j = (i + 1) % n
        polys.append([np.array([i, j, n + j, n + i])])
    return pts, polys


def volume(pts: np.ndarray, polys: list) -> float:
    rings = [r for p in polys for r in p]
    faces, _ = triangulate_rings(pts, np.concatenate(rings), np.array([len(r) for r in rings]),
                                 np.repeat(np.arange(len(polys)), [len(p) for p in polys]),
                                 len(polys))
    a, b, c = (pts[faces[:, k]] for k in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6)


def solid_errors(pts: np.ndarray, polys: list) -> list[int]:
    """The validator's error codes of the polygons as one CityJSON Solid."""
    geom = {"type": "Solid", "lod": "2", "boundaries": [[[r.tolist() for r in p] for p in polys]]}
    return sorted({e["code"] for e in check_geometry(geom, pts).errors})


def is_closed(polys: list) -> bool:
    e = ring_edges(polys)
    return len(unpaired_edges(e)) == 0 and len(np.unique(e, axis=0)) == len(e)


shapes = st.tuples(st.integers(4, 9), st.floats(2.0, 30.0), st.floats(2.0, 20.0),
                   st.floats(-0.5, 0.5))


@settings(max_examples=60, deadline=None)
@given(shape=shapes, data=st.data())
def test_removed_faces_are_filled_back(shape, data) -> None:
    """Faces of a closed prism that share no vertex are removed: each leaves one planar loop,
    the filler closes the shell again (the validator agrees) with the original volume and
    the type the face had (ground at the base, wall, roof)."""
    n = shape[0]
    pts, polys = prism(*shape)
    assert solid_errors(pts, polys) == []
    v0 = volume(pts, polys)
    # walls i and i+2, ... share no vertex; the bottom and the top share none either
    walls = data.draw(st.sets(st.sampled_from(range(0, n - 1, 2)), min_size=0, max_size=n // 2))
    caps = data.draw(st.sampled_from([[], [0], [1], [0, 1]]))
    removed = caps or [2 + w for w in sorted(walls)] or [1]  # a cap meets every wall
    kept = [p for i, p in enumerate(polys) if i not in removed]
    assert not is_closed(kept)
    rep = repair_shell(pts, kept)
    assert rep.closed and rep.t_junctions == 0 and len(rep.filled) == len(removed)
    filled = rep.polygons + [[ring] for ring, _ in rep.filled]
    assert is_closed(filled)
    assert solid_errors(pts, filled) == []
    assert volume(pts, filled) == pytest.approx(v0, rel=1e-9)
    want = sorted({0: "GroundSurface", 1: "RoofSurface"}.get(i, "WallSurface") for i in removed)
    assert sorted(t for _, t in rep.filled) == want


@settings(max_examples=40, deadline=None)
@given(shape=shapes, edge=st.integers(0, 8), t=st.floats(0.1, 0.9))
def test_t_junctions_are_split(shape, edge, t) -> None:
    """A vertex added on a top edge, listed by the roof but not by the wall below it, is a
    T-junction (302 to the validator); splitting inserts it into the wall: closed again, no
    coordinate moved, same volume."""
    n = shape[0]
    pts, polys = prism(*shape)
    v0 = volume(pts, polys)
    i = edge % n
    j = (i + 1) % n
    m = len(pts)
    pts = np.concatenate([pts, [pts[n + i] + t * (pts[n + j] - pts[n + i])]])
    top = polys[1][0].tolist()
    top.insert(top.index(n + i) + 1, m)
    polys[1] = [np.array(top)]
    assert 302 in solid_errors(pts, polys)
    fixed, inserted = split_t_junctions(pts, polys)
    assert inserted == 1 and is_closed(fixed)  # every edge twice, once each way
    # the validator finds the shell closed and manifold; its triangulation may add a
    # zero-area triangle at the (collinear) inserted vertex whose orientation is left to
    # rounding, which can read as 307 when the vertex is exactly collinear
    assert not set(solid_errors(pts, fixed)) & {302, 303}
    assert volume(pts, fixed) == pytest.approx(v0, rel=1e-9)
    rep = repair_shell(pts, polys)
    assert rep.closed and not rep.filled and rep.t_junctions == 1


def test_loops_that_touch_are_left_open() -> None:
    """Openings meeting at a vertex are no set of separate loops: nothing is filled."""
    bowtie = np.array([[0, 1], [1, 2], [2, 0], [0, 3], [3, 4], [4, 0]])
    assert boundary_loops(bowtie) is None
    assert boundary_loops(bowtie[:3]) is not None and len(boundary_loops(bowtie[:3])) == 1
    pts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [-1, 0, 0], [-1, -1, 0.0]])
    rep = repair_shell(pts, [[bowtie[:3, 0][::-1].copy()], [bowtie[3:, 0][::-1].copy()]])
    assert not rep.closed and not rep.filled
    # two adjacent walls of a prism leave one opening, bounded by one loop
    pts, polys = prism(6, 5.0, 4.0, 0.0)
    loops = boundary_loops(unpaired_edges(ring_edges([p for i, p in enumerate(polys)
                                                      if i not in (2, 3)])))
    assert loops is not None and len(loops) == 1 and len(loops[0]) == 6


def test_fill_type_follows_position_and_facing() -> None:
    pts, polys = prism(4, 5.0, 4.0, 0.0)
    assert fill_type(pts, polys[0][0], 0.0) == "GroundSurface"
    assert fill_type(pts, polys[0][0], -3.0) == "OuterFloorSurface"
    assert fill_type(pts, polys[1][0], 0.0) == "RoofSurface"
    assert fill_type(pts, polys[2][0], 0.0) == "WallSurface"


def test_nrw_buildings_with_t_junctions_are_repaired(corpus) -> None:
    """NRW LoD2 solids with open shells (302): most are T-junctions. Repaired, the validator
    finds them closed; vertices are not moved, the enclosed volume stays, and buildings that
    were valid are left as they were."""
    from cityweaver.data.samples import fatal_codes, validation_codes, volume_ratio
    from cityweaver.geometry import mesh_from_feature
    from cityweaver.io.inputs import open_buildings

    fixed = tried = 0
    for f in open_buildings([corpus / NRW_FILE]):
        codes = validation_codes(f)
        if not fatal_codes(codes, "shell"):
            if len(f.city_objects) < 3:
                assert not repair_feature(f).changed
            continue
        if 302 not in codes:
            continue
        tried += 1
        rep = repair_feature(f)
        after = validation_codes(rep.feature)
        if fatal_codes(after, "shell") or any(c < 300 for c in after):
            continue
        fixed += 1
        assert rep.feature.vertices is f.vertices
        before, now = mesh_from_feature(f, 2), mesh_from_feature(rep.feature, 2)
        assert np.array_equal(np.unique(before.vertices, axis=0), np.unique(now.vertices, axis=0))
        # an open shell's volume is defined up to its (near zero-area) T-junction gaps
        assert volume_ratio(now) == pytest.approx(volume_ratio(before), rel=1e-3)
        assert rep.t_junctions > 0
    assert tried >= 40 and fixed >= 30, (fixed, tried)  # 32 of 46 when written


def test_nrw_sliver_openings_are_filled(corpus) -> None:
    """DENW37AL1000sf1M (NRW 364_5646): two parts each have a sliver opening along a roof
    edge (a vertex 1 mm+ off its neighbour's edge) besides T-junctions; each is closed by one
    wall polygon and the volume stays. Part GUID_o7AFYiD5uZ5YedR8 is then valid. In part
    UUID_72e159d2… the added sliver lies on a sliver triangle that the wall's own constrained
    Delaunay triangulation (val3dity's) cuts, so one edge has four triangles: 303, as
    val3dity 2.6.0 reports for this repaired building too (the validator used to triangulate
    with earcut, which cut that wall elsewhere, and found nothing)."""
    from cityweaver.data.samples import validation_errors, volume_ratio
    from cityweaver.geometry import mesh_from_feature
    from cityweaver.io.inputs import open_buildings

    f = next(b for b in open_buildings([corpus / "citygml-de/nrw/LoD2_32_364_5646_1_NW.gml"])
             if b.id == "DENW37AL1000sf1M")
    errors = validation_errors(f)
    assert {e["code"] for e in errors} >= {302}
    rep = repair_feature(f, {(e["object"], e["geometry"]) for e in errors if e["code"] == 302})
    assert rep.holes == {"WallSurface": 2} and rep.t_junctions > 0
    after_errors = validation_errors(rep.feature)
    assert [(e["code"], e["object"]) for e in after_errors] == [
        (303, "UUID_72e159d2-0234-46e3-b7f3-85e56a04b863")]
    before, after = mesh_from_feature(f, 2), mesh_from_feature(rep.feature, 2)
    assert volume_ratio(after) == pytest.approx(volume_ratio(before), rel=1e-4)
    for oid, gi in rep.geometries:  # the additions are semantic wall surfaces
        g = rep.feature.city_objects[oid]["geometry"][gi]
        n0 = len(f.city_objects[oid]["geometry"][gi]["boundaries"][0])
        added = g["semantics"]["values"][0][n0:]
        assert added and all(g["semantics"]["surfaces"][i]["type"] == "WallSurface"
                             for i in added)
