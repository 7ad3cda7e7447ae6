"""601 BUILDINGPARTS_OVERLAP: val3dity's own cases, and the shared volume against shapely."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from cityweaver.quality.overlap import OVERLAP_VOLUME_TOL, overlap_volumes


def _validate(path, tmp_path, *args):
    report = tmp_path / "r.json"
    subprocess.run([sys.executable, "-m", "cityweaver", "validate", str(path), "--report",
                    str(report), "-q", "--fail-on", "never", *args], check=True)
    return json.loads(report.read_text())


def _pairs(rep):
    return {tuple(sorted(e["id"].split("&&"))) for f in rep["features"] for e in f["errors"]
            if e["code"] == 601}


def test_val3dity_601_cases(corpus, tmp_path):
    """val3dity's test_geometry_specific/601 (two parts overlapping by 50 units, LoD1),
    601_1 (six Den Haag parts overlapping by < 1 cm: invalid at the default, no tolerance)
    and test_cityjson/several_lods_* (two LoD1.3 solids of one part overlap)."""
    root = corpus / "invalid" / "val3dity"
    rep = _validate(root / "test_geometry_specific" / "601.json", tmp_path, "--min-lod", "1")
    assert _pairs(rep) == {("elvisisstillalive-1|geom=0", "elvisisstillalive-2|geom=0")}
    assert not rep["features"][0]["validity"]
    rep = _validate(root / "test_geometry_specific" / "601_1.json", tmp_path)
    assert len(_pairs(rep)) == 5
    assert all(p["validity"] is False for p in rep["features"][0]["primitives"]
               if any(p["object"] in e["id"] for e in rep["features"][0]["errors"]))
    vols = [e["value"] for e in rep["features"][0]["errors"] if e["code"] == 601]
    assert max(vols) < 0.02 and min(vols) > OVERLAP_VOLUME_TOL  # millimetres deep
    assert 601 in rep["checked_codes"]
    assert 601 not in [c["code"] for c in rep["not_checked"]]
    rep = _validate(root / "test_cityjson" / "several_lods_invalid.json", tmp_path,
                    "--min-lod", "1")
    assert {c for f in rep["features"] for e in f["errors"] for c in [e["code"]]} == {601}
    rep = _validate(root / "test_cityjson" / "several_lods_valid.json", tmp_path,
                    "--min-lod", "1")
    assert rep["validity"]


def _prism(poly: shapely.Polygon, z0: float, z1: float) -> np.ndarray:
    """Outward-oriented triangles (m, 3, 3) of a convex polygon extruded from z0 to z1."""
    xy = np.asarray(shapely.geometry.polygon.orient(poly, 1).exterior.coords)[:-1]
    n = len(xy)
    lo = np.c_[xy, np.full(n, z0)]
    hi = np.c_[xy, np.full(n, z1)]
    tri = [[lo[0], lo[i + 1], lo[i]] for i in range(1, n - 1)]       # bottom, facing down
    tri += [[hi[0], hi[i], hi[i + 1]] for i in range(1, n - 1)]      # top, facing up
    for i in range(n):
        j = (i + 1) % n
        tri += [[lo[i], lo[j], hi[j]], [lo[i], hi[j], hi[i]]]         # walls, outwards
    return np.asarray(tri)


coord = st.floats(-5, 5, allow_nan=False).map(lambda v: round(v, 3))  # a millimetre grid


@st.composite
def convex_prism(draw):
    pts = draw(st.lists(st.tuples(coord, coord), min_size=3, max_size=8))
    hull = shapely.MultiPoint(pts).convex_hull
    if not isinstance(hull, shapely.Polygon) or hull.area < 1e-3:
        hull = shapely.box(0, 0, 1, 1)
    z0 = draw(coord)
    z1 = z0 + draw(st.floats(0.01, 5).map(lambda v: round(v, 3)))
    return hull, z0, z1


@settings(max_examples=150, deadline=None)
@given(convex_prism(), convex_prism(), st.sampled_from([0.0, 360000.0]))
def test_shared_volume_of_prisms_equals_shapely(a, b, offset):
    """The shared volume of two prisms (any convex footprints, any heights, touching or not,
    at small or at UTM-sized coordinates) is the area of the footprints' intersection times
    the overlap of the height ranges."""
    (pa, a0, a1), (pb, b0, b1) = a, b
    expect = pa.intersection(pb).area * max(0.0, min(a1, b1) - max(a0, b0))
    shift = np.array([offset, offset, 0.0])
    got = overlap_volumes([_prism(pa, a0, a1) + shift, _prism(pb, b0, b1) + shift],
                          [(0, 1), (1, 0)])
    assert got == pytest.approx([expect, expect], abs=1e-6)


def test_touching_and_stacked_parts_share_nothing():
    """Parts sharing a wall, a part standing on another, a part sharing a corner: 0 (no
    tolerance needed); a part 1 mm into its neighbour over 1 m × 3 m: 0.003 m³."""
    a = _prism(shapely.box(0, 0, 10, 5), 0, 3)
    cases = {"wall": _prism(shapely.box(10, 0, 20, 5), 0, 3),
             "stacked": _prism(shapely.box(2, 1, 8, 4), 3, 6),
             "corner": _prism(shapely.box(10, 5, 12, 7), 0, 3),
             "into": _prism(shapely.box(9.999, 1, 20, 2), 0, 3)}
    off = np.array([364000.0, 5646000.0, 50.0])
    vols = overlap_volumes([a + off] + [c + off for c in cases.values()],
                           [(0, k + 1) for k in range(len(cases))])
    assert np.all(np.abs(vols[:3]) <= OVERLAP_VOLUME_TOL)
    assert vols[3] == pytest.approx(0.003, rel=1e-6)


@pytest.mark.parametrize("tile", ["LoD2_32_357_5639_1_NW", "LoD2_32_360_5641_1_NW"])
@pytest.mark.parametrize("method", ["procedural", "model"])
def test_generated_parts_overlap_no_more_than_their_input(corpus, tmp_path, tile, method):
    """Issue 21: on NRW tiles with BuildingParts (357_5639: 28 parts, two of which overlap in
    the LoD2 ground truth, 601, as val3dity finds too; 360_5641, where simplified footprints
    made 18 buildings fail with 601), the LoD2.0 solids `generate` writes beside the input
    have no 601 that the input's LoD2 solids of the same parts do not have: footprints are
    only simplified inwards (geometry.footprint.simplify_inward)."""
    src = tmp_path / "in.city.json"
    out = tmp_path / "gen.city.json"
    def run(*a):
        return subprocess.run([sys.executable, "-m", "cityweaver", *a], check=True,
                              capture_output=True)
    run("import", str(corpus / f"citygml-de/nrw/{tile}.gml"), "-o", str(src))
    run("generate", str(src), "--method", method, "-o", str(out))
    rep = _validate(out, tmp_path)
    by_lod: dict[str, set] = {"2": set(), "2.0": set()}
    lods = {(p["object"], p["geometry"]): p["lod"] for f in rep["features"]
            for p in f["primitives"]}
    for f in rep["features"]:
        for e in f["errors"]:
            if e["code"] == 601:
                lod = lods[(e["object"], e["geometry"])]
                by_lod[lod].add(tuple(sorted((e["object"], e["other"]["object"]))))
    if tile == "LoD2_32_357_5639_1_NW":
        assert by_lod["2"], "the input's overlapping parts are found"
    assert by_lod["2.0"] <= by_lod["2"], by_lod["2.0"] - by_lod["2"]


@pytest.mark.parametrize("method", ["lod1", "procedural", "model"])
def test_parts_whose_footprints_overlap_get_disjoint_solids(tmp_path, method):
    """Two BuildingParts whose LoD0 footprints overlap by 2 mm (as footprints taken from LoD2
    ground surfaces or digitised by hand do): the later part loses the overlap plus a
    5 mm (geometry.targets.disjoint_parts), so the generated solids share no volume."""
    scale = 0.001
    a = [(0, 0), (10000, 0), (10000, 8000), (0, 8000)]
    b = [(9998, 1000), (16000, 1000), (16000, 7000), (9998, 7000)]  # 2 mm into a
    verts = [[x, y, 0] for x, y in a + b]
    doc = {"type": "CityJSON", "version": "2.0",
           "transform": {"scale": [scale] * 3, "translate": [1000.0, 2000.0, 10.0]},
           "metadata": {"referenceSystem": "https://www.opengis.net/def/crs/EPSG/0/6677"},
           "CityObjects": {
               "b": {"type": "Building", "children": ["p1", "p2"]},
               "p1": {"type": "BuildingPart", "parents": ["b"],
                      "attributes": {"measuredHeight": 9.0},
                      "geometry": [{"type": "MultiSurface", "lod": "0",
                                    "boundaries": [[[0, 1, 2, 3]]]}]},
               "p2": {"type": "BuildingPart", "parents": ["b"],
                      "attributes": {"measuredHeight": 6.0},
                      "geometry": [{"type": "MultiSurface", "lod": "0",
                                    "boundaries": [[[4, 5, 6, 7]]]}]}},
           "vertices": verts}
    src, out = tmp_path / "parts.city.json", tmp_path / "gen.city.json"
    src.write_text(json.dumps(doc))
    subprocess.run([sys.executable, "-m", "cityweaver", "generate", str(src), "--method", method,
                    "-o", str(out), "-q"], check=True)
    rep = _validate(out, tmp_path)
    assert [p["object"] for f in rep["features"] for p in f["primitives"]] == ["p1", "p2"]
    assert all(f["errors"] == [] for f in rep["features"]), rep["features"]


def test_parts_sharing_a_wall_get_disjoint_solids_on_a_real_tile(corpus, tmp_path):
    """Three buildings of the held-out NRW tile 333_5728 (12 parts along shared walls, the
    LoD2 stripped as the experiment strips it): their parts touch without overlapping, so
    they were not cut apart, and the roof model's solids came out sharing up to 0.05 m³
    (601) through the output's millimetre rounding and the kernel's node merging. Parts
    that touch are now kept 5 mm apart (geometry.targets.disjoint_parts)."""
    from cityweaver.geometry.strip import strip_lod2
    from cityweaver.io.cityjson import write_stream
    from cityweaver.io.features import ListStream
    from cityweaver.io.inputs import open_buildings

    keep = {"DENW34AL00008nde", "DENW34AL0000hF0i", "DENW34AL00008ncZ"}
    stream = open_buildings([corpus / "citygml-de/nrw/LoD2_32_333_5728_1_NW.gml"])
    feats = [strip_lod2(f) for f in stream if keep & set(f.city_objects)]
    assert len(feats) == 3 and all(f is not None for f in feats)
    src, out = tmp_path / "in.city.json", tmp_path / "gen.city.json"
    write_stream(ListStream(feats, epsg=stream.epsg), str(src))
    subprocess.run([sys.executable, "-m", "cityweaver", "generate", str(src), "-o", str(out),
                    "-q"], check=True)
    rep = _validate(out, tmp_path)
    parts = [p for f in rep["features"] for p in f["primitives"] if p["lod"] == "2.0"]
    assert len(parts) == 12
    assert [e for f in rep["features"] for e in f["errors"]] == []
