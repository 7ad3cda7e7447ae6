"""cityweaver validate: LoD2.0 findings on modified real PLATEAU buildings, PLATEAU quality-check
fixtures, the CLI (report shape, annotated output, exit codes, stdin, CityJSON 1.1)."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from cityweaver.geometry import SURFACE_WALL, flatten_geometry, footprint, mesh_from_feature
from cityweaver.io.cityjson import read_cityjson, write_stream
from cityweaver.io.cityjson.schema import validate_file
from cityweaver.io.features import Feature, ListStream
from cityweaver.io.inputs import open_buildings
from cityweaver.quality.breakage import _outer_walls, _wall_frame
from cityweaver.quality.validate import validate_feature, validate_features

OSAKA = "52350301_bldg_6697_op.gml"


def _cli(*args: str, stdin: bytes | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cityweaver", "validate", *args],
                          input=stdin, capture_output=True, timeout=300, check=False)


@pytest.fixture(scope="module")
def osaka(samples) -> list[Feature]:
    return list(open_buildings([samples / OSAKA], lod="all"))


def _single_geometry_building(features: list[Feature]) -> tuple[Feature, int]:
    """A valid building with one LoD2 geometry on the root, and an outer wall polygon of it."""
    for f in features:
        m = mesh_from_feature(f)
        rep = validate_feature(f)
        if m is None or not rep.validity or m.objects != [f.id]:
            continue
        walls = _outer_walls(m, footprint(m))
        if walls and m.poly_type[walls[0]] == SURFACE_WALL:
            return f, walls[0]
    raise AssertionError("no suitable building")


def _copy(f: Feature) -> Feature:
    return Feature(f.id, json.loads(json.dumps(f.city_objects)), f.vertices.copy())


def _tilted(f: Feature, poly: int, degrees: float) -> Feature:
    """The building with one wall leaning out by ``degrees`` (its points sheared about its
    base, moving the vertices it shares with its neighbours too)."""
    g = _copy(f)
    m = mesh_from_feature(g)
    _, n, z0, _ = _wall_frame(m, poly)
    geom = g.root["geometry"][m.geometries[0]]
    ss = flatten_geometry(geom)
    wall = np.unique(ss.ring_verts[np.repeat(ss.ring_poly == poly, ss.ring_len)])
    v = g.vertices
    # the importer keeps one vertex per ring point: move every copy of the wall's points
    near = np.linalg.norm(v[:, None, :] - v[wall][None, :, :], axis=2).min(axis=1) < 1e-3
    raw = np.flatnonzero(near)
    v[raw, :2] += np.outer((v[raw, 2] - z0) * math.tan(math.radians(degrees)), n[:2])
    return g


def _with_bay(f: Feature, poly: int, beyond: float) -> Feature:
    """The building plus a BuildingPart: a 2 m wide bay window from 3 to 5 m above ground that
    reaches ``beyond`` metres past the outer wall ``poly`` (no ground surface of its own)."""
    g = _copy(f)
    m = mesh_from_feature(g)
    ids, n, z0, _ = _wall_frame(m, poly)
    c = m.vertices[ids].mean(axis=0)
    # how far the wall's centre already is from the footprint edge (0 for an outer wall)
    t = np.array([-n[1], n[0], 0.0])
    pts = []
    for dz in (3.0, 5.0):
        for a, b in ((-0.5, -1.0), (beyond, -1.0), (beyond, 1.0), (-0.5, 1.0)):
            pts.append(c[:2] + a * n[:2] + b * t[:2])
            pts[-1] = [*pts[-1], z0 + dz]
    base = len(g.vertices)
    quads = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]]
    if np.cross(n, t)[2] < 0:
        quads = [q[::-1] for q in quads]
    shell = [[[base + i for i in q]] for q in quads]
    sem = {"surfaces": [{"type": "OuterFloorSurface"}, {"type": "RoofSurface"},
                        {"type": "WallSurface"}], "values": [[0, 1, 2, 2, 2, 2]]}
    g.city_objects["bay"] = {"type": "BuildingPart", "parents": [g.id], "geometry": [
        {"type": "Solid", "lod": "2", "boundaries": [shell], "semantics": sem}]}
    g.root["children"] = [*g.root.get("children", []), "bay"]
    g.vertices = np.vstack([g.vertices, np.asarray(pts)])
    return g


def test_tilted_wall_flagged_at_default_not_at_2deg(osaka):
    f, poly = _single_geometry_building(osaka)
    t = _tilted(f, poly, 1.5)
    rep = validate_feature(t)
    hits = [e for e in rep.errors if e["code"] == 1001]
    assert hits, rep.errors
    assert any(abs(e["value"] - 1.5) < 0.05 for e in hits)
    assert all(e["object"] == f.id and "surface" in e for e in hits)
    assert validate_feature(t, tilt_tol=2.0).validity  # neighbours followed: still closed
    assert not [e for e in validate_feature(f).errors if e["code"] == 1001]


def test_protrusion_flagged_at_03_not_at_005(osaka):
    f, poly = _single_geometry_building(osaka)
    far = validate_feature(_with_bay(f, poly, 0.3))
    hits = [e for e in far.errors if e["code"] == 1002]
    assert hits and all(e["object"] == "bay" for e in hits)
    assert max(e["value"] for e in hits) == pytest.approx(0.3, abs=0.01)
    near = validate_feature(_with_bay(f, poly, 0.05))
    assert not [e for e in near.errors if e["code"] == 1002]
    assert far.bmqi.r_oe < 1.0 and near.bmqi.r_oe == 1.0


# PLATEAU quality-check fixtures (reearth-flow): expected issue → val3dity codes that mean it
ISSUE_CODES = {
    "InvalidSolidBoundaries": {301, 302, 303, 305, 307, 405},
    "Surface Not Closed": {302},
    "DuplicateConsecutivePoints": {102},
    "InteriorRingNotContainedInExteriorRing": {201, 206},
    "IntersectionBetweenInteriorAndInterior": {201, 207},
}


@pytest.mark.parametrize("case", ["L07_LOD2-4", "L13_LOD1_01", "L13_LOD1_02", "L13_LOD1_03",
                                  "L14"])
def test_plateau_qc_fixtures(corpus, case, tmp_path):
    folder = corpus / "invalid" / "plateau-qc" / case
    gml = next(folder.glob("*.gml"))
    report = tmp_path / "r.json"
    res = _cli(str(gml), "--min-lod", "1", "--report", str(report), "-q")
    assert res.returncode == 1, res.stderr
    rep = json.loads(report.read_text())
    by_id = {f["id"]: {e["code"] for e in f["errors"]} for f in rep["features"]}
    expected = []
    for p in folder.glob("*.csv"):
        with p.open(encoding="utf-8") as fh:
            expected += [r for r in csv.DictReader(fh) if "issue" in r]
    assert expected
    for row in expected:
        codes = ISSUE_CODES[row["issue"]]
        if row.get("gml_id"):
            assert by_id[row["gml_id"]] & codes, (row, by_id[row["gml_id"]])
        else:  # only the surface type is given
            assert any(c & codes for c in by_id.values()), row
    # buildings the fixture does not list are valid
    listed = {r.get("gml_id") for r in expected}
    if all(r.get("gml_id") for r in expected):
        assert all(not c for i, c in by_id.items() if i not in listed)


def test_cli_report_annotated_output_and_exit_codes(osaka, tmp_path):
    f, poly = _single_geometry_building(osaka)
    src = tmp_path / "in.city.json"
    write_stream(ListStream([_tilted(f, poly, 3.0), osaka[1]], epsg=6674), str(src))
    report, ann = tmp_path / "r.json", tmp_path / "out.city.json"
    res = _cli(str(src), "--report", str(report), "-o", str(ann))
    assert res.returncode == 1
    assert b"1001 LOD2_FACADE_TILTED" in res.stderr and b"BMQI median" in res.stderr
    rep = json.loads(report.read_text())
    for key in ("validity", "parameters", "all_errors", "features"):
        assert key in rep
    assert rep["validity"] is False and 1001 in rep["all_errors"]
    feat = rep["features"][0]
    assert {"id", "type", "validity", "errors", "bmqi"} <= set(feat)
    assert {"code", "description", "id", "info"} <= set(feat["errors"][0])
    assert rep["parameters"]["planarity_n_tol"] == 20.0
    assert validate_file(ann) == []
    doc = json.loads(ann.read_text())
    root = doc["CityObjects"][f.id]
    assert 1001 in root["attributes"]["cw_errors"]
    assert 0 < root["attributes"]["cw_bmqi"] <= 1
    assert "cw_bmqi_definition" in doc["metadata"]
    sem = [s for g in root["geometry"] for s in g.get("semantics", {}).get("surfaces", [])]
    assert max(s.get("cw_tilt_deg", 0) for s in sem) == pytest.approx(3.0, abs=0.05)
    assert all("cw_outside_footprint_m" in s for s in sem)
    assert _cli(str(src), "--fail-on", "never", "-q").returncode == 0
    assert _cli(str(src), "--tilt-tol", "5", "-q").returncode in (0, 1)


def test_cli_valid_input_exit_0_and_stdin(samples, tmp_path):
    out = tmp_path / "osaka.city.jsonl"
    feats = list(open_buildings([samples / OSAKA]))[:5]
    write_stream(ListStream(feats, epsg=6674), str(out), seq=True)
    res = _cli("-", "-q", stdin=out.read_bytes())
    assert res.returncode == 0, res.stderr


def test_cli_bad_input_exit_2(tmp_path):
    bad = tmp_path / "bad.city.json"
    bad.write_text('{"type": "CityJSON", "version": "2.0", ')
    res = _cli(str(bad))
    assert res.returncode == 2 and b"bad.city.json" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    assert _cli(str(tmp_path / "missing.city.json")).returncode == 2


def test_cityjson_11_upgraded_on_read(corpus, tmp_path):
    """3DBAG CityJSON 1.1 has numeric lod (2.2): upgraded to strings on read, so writing it back
    is schema-valid apart from the object cjdb deliberately retyped to 'BuildingZ'."""
    out = tmp_path / "5870.city.json"
    write_stream(read_cityjson(corpus / "cityjson/3dbag/5870_ext.jsonl"), str(out))
    errors = validate_file(out)
    doc = json.loads(out.read_text())
    retyped = [k for k, o in doc["CityObjects"].items() if o["type"] == "BuildingZ"]
    assert len(retyped) == 1 and len(errors) == 1
    assert errors[0].startswith(f"CityObjects/{retyped[0]}:")
    ann = tmp_path / "901.city.jsonl"
    res = _cli(str(corpus / "cityjson/3dbag/tile_901_trimmed.jsonl"), "-o", str(ann), "-q",
               "--fail-on", "never")
    assert res.returncode == 0, res.stderr
    assert validate_file(ann) == []
    lines = [json.loads(x) for x in ann.read_text().splitlines()]
    parts = [o for ln in lines[1:] for o in ln["CityObjects"].values()
             if o["type"] == "BuildingPart"]
    assert parts and all("cw_errors" in o["attributes"] for o in parts)


def test_batch_reports_equal_one_by_one(osaka, corpus):
    """validate_features on a batch (what the CLI runs, BATCH buildings at a time) reports
    every building exactly as validate_feature does alone: real PLATEAU buildings plus
    Vienna's parts (geometries sharing rings) and Rotterdam's faulty rings (102, 104) in one
    batch."""
    feats = osaka + list(open_buildings([corpus / "cityjson/vienna/vienna.jsonl"]))[:15] \
        + list(open_buildings(sorted((corpus / "cityjson/rotterdam").glob("*.json"))))[:60]
    batch = validate_features(feats)
    assert sum(r is not None for r in batch) > 60
    codes = set()
    for f, b in zip(feats, batch, strict=True):
        one = validate_feature(f)
        assert (b is None) == (one is None)
        if one is not None:
            assert b.as_dict() == one.as_dict()
            assert b.measures.keys() == one.measures.keys()
            for k, m in one.measures.items():
                for name, v in m.items():
                    assert np.array_equal(b.measures[k][name], v, equal_nan=True)
            codes |= set(one.codes)
    assert len(codes) >= 3  # the batch mixes valid and invalid buildings
