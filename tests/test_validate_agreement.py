"""Issue 21: where `validate` disagreed with val3dity 2.6.0, on the real geometries.

Each expectation is val3dity's verdict on that geometry (run with its default tolerances, on
the same CityJSON), except where the module says otherwise. Ids are Vienna's part ids
("UUID_LOD2_011391-…_1" is written here as ("011391", "_1")), 3DBAG's Pand ids, Rotterdam's
GUIDs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cityweaver.geometry.snapping import snap_first
from cityweaver.io.inputs import open_buildings
from cityweaver.quality.checks import check_geometry
from cityweaver.quality.validate import validate_features


def _codes(path, wanted):
    """{(building fragment, part suffix): {geometry index: codes}} for the wanted parts."""
    feats = list(open_buildings([path], lod="all"))
    out = {}
    for f, r in zip(feats, validate_features(feats), strict=True):
        for frag, suffix in wanted:
            if frag not in f.id or r is None:
                continue
            for p in r.primitives:
                if p["object"].endswith(suffix) and (suffix or p["object"] == f.id):
                    out.setdefault((frag, suffix), {})[p["geometry"]] = sorted(
                        {e["code"] for e in r.errors
                         if e.get("object") == p["object"] and e.get("geometry") == p["geometry"]
                         or (e.get("other") or {}).get("object") == p["object"]
                         and (e.get("other") or {}).get("geometry") == p["geometry"]})
    assert set(out) == set(wanted), set(wanted) - set(out)
    return out


@pytest.fixture(scope="module")
def vienna(corpus):
    return corpus / "cityjson" / "vienna" / "vienna.jsonl"


def test_no_303_from_shared_near_collinear_vertices(corpus, vienna):
    """A vertex shared by two polygons 0.3–1.2 mm off the line through its neighbours: both
    polygons' earcut cut the same sliver, so one edge had four triangles (303). The
    constrained Delaunay triangulation (val3dity's) does not. val3dity: no 303; the Solids
    of …011530_2 and …012089_9 overlap a neighbouring part (601, for val3dity too)."""
    got = _codes(vienna, [("011391", "_1"), ("011474", ""), ("011530", "_2"),
                          ("012089", "_9")])
    assert got == {("011391", "_1"): {0: [], 1: []}, ("011474", ""): {0: [], 1: []},
                   ("011530", "_2"): {0: [], 1: [601]}, ("012089", "_9"): {0: [], 1: [601]}}
    got = _codes(corpus / "cityjson/3dbag/tile_901_trimmed.jsonl",
                 [("0503100000033926", "-0")])
    assert got[("0503100000033926", "-0")][2] == []


def test_no_302_from_dropped_collinear_vertices_or_1mm_points(vienna):
    """A ring vertex exactly on the line between its neighbours is a vertex of the
    triangulation (it was dropped, opening a T-junction: 302); two points exactly 1 mm apart
    merge, as in val3dity (d² = 9.99999979e-7 < 1e-6). val3dity: no 302; four of the Solids
    overlap a neighbouring part (601, for val3dity too)."""
    got = _codes(vienna, [("011444", ""), ("011992", "_3"), ("012082", "_2"),
                          ("011588", "_2"), ("011983", "_5"), ("012089", "_8")])
    valid = {("011444", ""), ("011992", "_3")}
    assert all(got[k] == {0: [], 1: []} for k in valid)
    assert all(g == {0: [], 1: [601]} for k, g in got.items() if k not in valid), got


def test_204_on_the_constrained_delaunay_triangles(corpus, vienna):
    """Polygons 0.2–0.6 mm off their plane whose CDT has a triangle deviating 20.2°–52°
    (val3dity: 204 with those values); earcut's triangles had not shown it."""
    got = _codes(vienna, [("011486", "_2"), ("011506", "_2"), ("012093", "_1")])
    assert all(c == [204] for g in got.values() for c in g.values()), got
    f = next(b for b in open_buildings([corpus / "cityjson/3dbag/5870_ext.jsonl"])
             if "0518100000341549" in b.id)
    rep = validate_features([f])[0]
    e = [e for e in rep.errors if e["code"] == 204]
    assert [x["id"] for x in e] == ["shell=0|face=38"]
    assert e[0]["value"] == pytest.approx(36.87, abs=0.1)  # val3dity: 36.8651


def test_rotterdam_102_alone_and_the_1mm_strip(corpus):
    """Rotterdam: a ring with repeated points is 102 (val3dity's code), without a 101 beside
    it; {AA2C1789…} face 6, an 11.3 m × 1 mm vertical strip whose 1 mm is just above the
    snap tolerance, is a valid polygon: val3dity's 104 for it comes from rounding in its
    projection, since val3dity finds it valid at another translation (deliberate difference,
    README) — here the verdict does not depend on where the strip is."""
    feats = list(open_buildings([corpus / "cityjson/rotterdam/3-20-DELFSHAVEN.city.json"],
                                lod="all"))
    reps = validate_features(feats)
    codes = [r.codes for r in reps]
    assert sum(c == [102] for c in codes) > 150 and not any(101 in c for c in codes)
    f = next(b for b in feats if "AA2C1789" in b.id)
    g = f.city_objects[f.id]["geometry"][0]
    strip = {"type": "MultiSurface", "lod": "2", "boundaries": [g["boundaries"][6]]}
    for shift in ([0, 0, 0], [-90000.0, -435000.0, 0], [1e5, 3e5, 0]):
        assert check_geometry(strip, f.vertices + np.asarray(shift)).errors == []


def test_plateau_52350302_no_303(corpus, tmp_path):
    """PLATEAU Osaka 52350302 imported to CityJSON: no 303 (two were from earcut); the one
    invalid building is the one val3dity finds invalid, by the same code (104)."""
    import sys
    from subprocess import run

    out = tmp_path / "osaka.city.json"
    run([sys.executable, "-m", "cityweaver", "import",
         str(corpus / "plateau/27100_osaka-shi/52350302_bldg_6697_op.gml"), "-o", str(out)],
        check=True, capture_output=True)
    feats = list(open_buildings([out], lod="all"))
    bad = {r.id: [c for c in r.codes if c < 1000] for r in validate_features(feats) if r}
    assert {k: v for k, v in bad.items() if v} == {
        "bldg_c9282829-0f5f-4483-9ecb-84488413cff9": [104]}


def _greedy(p, tol):
    kept, rep = [], []
    for q in p:
        for k, j in enumerate(kept):
            d = q - p[j]
            if (d[0] * d[0] + d[1] * d[1]) + d[2] * d[2] < tol * tol:
                rep.append(k)
                break
        else:
            kept.append(len(rep))
            rep.append(len(kept) - 1)
    return p[kept], np.asarray(rep)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 6), st.integers(0, 6), st.integers(0, 6)),
                min_size=1, max_size=40),
       st.sampled_from([0.0, 92000.0, 5641000.0]),
       st.sampled_from([0.001, 0.0007, 0.0015]))
def test_snap_first_is_vals3ditys_rule(cells, origin, step):
    """snap_first merges exactly as val3dity's Surface::add_point does (each point into the
    first point kept before it with d² < tol², in double precision), for points on grids
    around the tolerance, at small and at projected-CRS coordinates."""
    p = np.asarray(cells, np.float64) * step + origin
    merged, idx = snap_first(p, np.zeros(len(p), np.int64), 0.001)
    want_p, want_i = _greedy(p, 0.001)
    assert np.array_equal(merged, want_p) and np.array_equal(idx, want_i)


@pytest.mark.parametrize("name", ["roof_sliver_wall", "roof_gable_around_hole",
                                  "roof_step_around_hole"])
def test_roof_kernel_solids_val3dity_accepts_are_valid(name):
    """Three solids the roof kernel (geometry.roof_solid) wrote, which val3dity 2.6.0 finds
    VALID: the validator before val3dity's snapping and triangulation said 302 (collinear
    vertices on the inner rings of a roof and its floor) and 303 (a thin vertical sliver wall).
    Fixtures in tests/fixtures/, made by the kernel from primitive roofs."""
    path = Path(__file__).parent / "fixtures" / f"{name}.city.json"
    feats = list(open_buildings([path]))
    results = validate_features(feats)
    assert len(results) == 1 and results[0] is not None
    assert results[0].primitives and results[0].errors == []
