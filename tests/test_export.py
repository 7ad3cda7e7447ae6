"""``cityweaver export``: footprints to GeoPackage / GeoJSON (read back with pyogrio), meshes to
glTF binary and OBJ (read back with trimesh): counts, CRS and attributes."""

from __future__ import annotations

import json

import numpy as np
import pyproj
import pytest
import shapely
import trimesh
from click.testing import CliRunner
from pyogrio.raw import read as ogr_read

from cityweaver.cli import main
from cityweaver.export.meshes import select_lod
from cityweaver.geometry.mesh import mesh_from_feature
from cityweaver.geometry.targets import building_input, generation_targets
from cityweaver.io.inputs import open_buildings

SAMPLE = "osaka_51357382.city.json"


def _run(args):
    return CliRunner().invoke(main, args, catch_exceptions=False)


@pytest.fixture(scope="module")
def generated(samples, tmp_path_factory):
    """The Osaka sample with procedural LoD2.0 roofs and every cw_* attribute."""
    out = tmp_path_factory.mktemp("gen") / "gen.city.json"
    res = _run(["generate", str(samples / SAMPLE), "--method", "procedural", "-o", str(out)])
    assert res.exit_code == 0, res.output
    return out


def _table(path):
    meta, _, wkb, data = ogr_read(str(path))
    fields = list(meta["fields"])
    rows = [dict(zip(fields, (col[i] for col in data), strict=True)) for i in range(len(wkb))]
    return meta, [shapely.from_wkb(g) for g in wkb], rows


def test_gpkg_round_trip(generated, tmp_path) -> None:
    out = tmp_path / "gen.gpkg"
    res = _run(["export", str(generated), "-o", str(out)])
    assert res.exit_code == 0, res.output
    assert "export: 4 building footprints" in res.output
    meta, geoms, rows = _table(out)
    assert len(rows) == 4 and meta["geometry_type"] == "MultiPolygon"
    # metadata.referenceSystem is EPSG:10167 (JGD2011 VI + height): footprints are its 2D part
    assert json.loads(generated.read_text())["metadata"]["referenceSystem"].endswith("/10167")
    assert pyproj.CRS(meta["crs"]).to_epsg() == 6674
    doc = json.loads(generated.read_text())
    features = {f.id: f for f in open_buildings([generated])}
    assert {r["id"] for r in rows} == set(doc["CityObjects"])
    for row, geom in zip(rows, geoms, strict=True):
        attrs = doc["CityObjects"][row["id"]]["attributes"]
        for key in ("cw_method", "cw_bmqi", "cw_r_aa", "cw_rounds", "cw_roof_type"):
            assert row[key] == attrs[key], (row["id"], key)
        assert row["roof_type"] == attrs["cw_roof_type"]
        assert row["height"] == pytest.approx(attrs["measuredHeight"])
        assert row["lod"] == "2.0" and json.loads(row["cw_errors"]) == attrs["cw_errors"]
        f = features[row["id"]]
        fp = building_input(f, generation_targets(f)[0]).footprint
        assert geom.symmetric_difference(fp).area < 1e-6 * fp.area
    assert not list(tmp_path.glob(".gen.gpkg.*"))


def test_geojson_in_the_data_crs_and_in_wgs84(samples, tmp_path) -> None:
    """Default: the data's CRS (GDAL's crs member); --crs EPSG:4326: RFC 7946 lon/lat, and the
    footprints land where pyproj puts them."""
    local, wgs = tmp_path / "a.geojson", tmp_path / "b.geojson"
    assert _run(["export", str(samples / SAMPLE), "-o", str(local)]).exit_code == 0
    res = _run(["export", str(samples / SAMPLE), "-o", str(wgs), "--crs", "EPSG:4326"])
    assert res.exit_code == 0, res.output
    meta_l, geoms_l, rows_l = _table(local)
    meta_w, geoms_w, rows_w = _table(wgs)
    assert pyproj.CRS(meta_l["crs"]).to_epsg() == 6674
    assert pyproj.CRS(meta_w["crs"]).to_epsg() == 4326
    assert "crs" not in json.loads(wgs.read_text())  # RFC 7946: WGS 84 lon/lat, no crs member
    assert len(rows_l) == len(rows_w) == 4 and all(r["roof_type"] is None for r in rows_l)
    tr = pyproj.Transformer.from_crs(6674, 4326, always_xy=True)
    for gl, gw in zip(geoms_l, geoms_w, strict=True):
        lon, lat = tr.transform(gl.centroid.x, gl.centroid.y)
        assert 135.3 < gw.centroid.x < 135.5 and 34.6 < gw.centroid.y < 34.7
        assert (gw.centroid.x, gw.centroid.y) == pytest.approx((lon, lat), abs=1e-7)


def test_geojson_to_stdout(samples) -> None:
    res = CliRunner().invoke(main, ["export", str(samples / SAMPLE), "--format", "geojson",
                                    "-q"], catch_exceptions=False)
    assert res.exit_code == 0
    doc = json.loads(res.stdout)
    assert doc["type"] == "FeatureCollection" and len(doc["features"]) == 4


def _real(vertices: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """glTF y-up vertices back to easting, northing, height."""
    x, y, z = vertices.T
    return np.column_stack([x + origin[0], -z + origin[1], y + origin[2]])


def test_glb_round_trip(generated, tmp_path) -> None:
    out = tmp_path / "gen.glb"
    res = _run(["export", str(generated), "-o", str(out)])
    assert res.exit_code == 0, res.output
    scene = trimesh.load(out)
    assert scene.metadata["cw_crs"] == "EPSG:10167"
    origin = np.array(scene.metadata["cw_origin"])
    features = {f.id: f for f in open_buildings([generated])}
    assert set(scene.geometry) == set(features)
    for bid, geom in scene.geometry.items():
        mesh = mesh_from_feature(select_lod(features[bid]), min_lod=1)
        assert len(geom.faces) == len(mesh.faces)
        back = _real(np.asarray(geom.vertices), origin)
        assert back.min(axis=0) == pytest.approx(mesh.vertices.min(axis=0), abs=2e-3)
        assert back.max(axis=0) == pytest.approx(mesh.vertices.max(axis=0), abs=2e-3)
        assert geom.metadata["cw_method"] == "procedural" and geom.metadata["id"] == bid
    # the generated 2.0 solid is what is exported, not the imported LoD2 beside it
    f = next(iter(features.values()))
    assert {str(g["lod"]) for g in f.root["geometry"]} >= {"2", "2.0"}
    assert [str(g["lod"]) for g in select_lod(f).root["geometry"]] == ["2.0"]


def test_obj_round_trip(generated, tmp_path) -> None:
    out = tmp_path / "gen.obj"
    assert _run(["export", str(generated), "-o", str(out), "--lod", "2.0"]).exit_code == 0
    features = list(open_buildings([generated]))
    meshes = [mesh_from_feature(select_lod(f, "2.0"), min_lod=1) for f in features]
    text = out.read_text()
    assert [ln[2:] for ln in text.splitlines() if ln.startswith("o ")] == [f.id for f in features]
    back = trimesh.load(out, force="mesh", process=False)
    assert len(back.faces) == sum(len(m.faces) for m in meshes)
    allv = np.concatenate([m.vertices for m in meshes])
    assert back.vertices.min(axis=0) == pytest.approx(allv.min(axis=0), abs=1e-3)
    assert back.vertices.max(axis=0) == pytest.approx(allv.max(axis=0), abs=1e-3)


def test_bad_input_and_usage_exit_2_and_write_nothing(samples, tmp_path) -> None:
    bad = tmp_path / "broken.city.json"
    bad.write_text('{"type": "CityJSON", "version": "2.0", "CityObjects": ')
    for fmt in ("gpkg", "glb"):
        out = tmp_path / f"x.{fmt}"
        res = _run(["export", str(bad), "-o", str(out)])
        assert res.exit_code == 2, res.output
        lines = [ln for ln in res.output.splitlines() if ln.strip()]
        assert len(lines) == 1 and "broken.city.json" in lines[0], res.output
        assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
    keep = tmp_path / "lonlat.city.json"  # imported with --crs keep: EPSG:6697 degrees
    assert _run(["import", str(samples / "52397519_bldg_6697_op.gml"), "--crs", "keep", "-o",
                 str(keep), "-q"]).exit_code == 0
    for fmt in ("gpkg", "glb"):
        res = _run(["export", str(keep), "-o", str(tmp_path / f"ll.{fmt}")])
        assert res.exit_code == 2 and "geographic" in res.output and "lonlat" in res.output
        assert not (tmp_path / f"ll.{fmt}").exists()
    res = _run(["export", str(samples / SAMPLE), "-o", str(tmp_path / "x.shp")])
    assert res.exit_code == 2 and "--format" in res.output
    res = _run(["export", str(samples / SAMPLE), "-o", str(tmp_path / "x.glb"), "--crs",
                "EPSG:4326"])
    assert res.exit_code == 2 and not (tmp_path / "x.glb").exists()
    res = _run(["export", str(samples / SAMPLE), "-o", str(tmp_path / "x.gpkg"), "--crs",
                "EPSG:99999999"])
    assert res.exit_code == 2 and "unknown CRS" in res.output


def test_outputs_are_safe_targets(samples, tmp_path) -> None:
    """-o onto a directory or onto the input is refused (exit 2, one line naming it); a
    symlink is written through; no temp folder is left behind."""
    src = tmp_path / SAMPLE
    src.write_bytes((samples / SAMPLE).read_bytes())
    res = _run(["export", str(src), "-o", str(tmp_path), "--format", "gpkg"])
    assert res.exit_code == 2 and "is a directory" in res.output and str(tmp_path) in res.output
    res = _run(["export", str(src), "-o", str(src), "--format", "geojson"])
    assert res.exit_code == 2 and "is the input file" in res.output
    assert src.read_bytes() == (samples / SAMPLE).read_bytes()
    real, link = tmp_path / "real.gpkg", tmp_path / "link.gpkg"
    real.write_text("old")
    link.symlink_to(real)
    assert _run(["export", str(src), "-o", str(link), "-q"]).exit_code == 0
    assert link.is_symlink() and len(_table(real)[2]) == 4
    assert not list(tmp_path.rglob("*.part"))


def test_a_failed_write_by_name_leaves_nothing(tmp_path) -> None:
    """atomic_path (what GDAL writes into): a failure after the library wrote its file
    leaves neither the target nor the hidden temp folder; success renames it into place."""
    from cityweaver.io.atomic import atomic_path

    target = tmp_path / "out.gpkg"
    with pytest.raises(RuntimeError), atomic_path(target, ".gpkg") as tmp:
        tmp.write_bytes(b"half a GeoPackage")
        (tmp.parent / "out.gpkg-journal").write_bytes(b"x")  # what SQLite leaves beside it
        raise RuntimeError("GDAL failed")
    assert list(tmp_path.iterdir()) == []
    with atomic_path(target, ".gpkg") as tmp:
        assert tmp.suffix == ".gpkg" and not tmp.exists()
        tmp.write_bytes(b"whole")
    assert target.read_bytes() == b"whole" and list(tmp_path.iterdir()) == [target]


def test_attribute_columns_get_one_type_each(samples, tmp_path) -> None:
    """A column whose values mix kinds is text; booleans and integers keep their type with
    nulls where a building lacks the attribute; objects and lists are JSON text."""
    doc = json.loads((samples / SAMPLE).read_text())
    ids = list(doc["CityObjects"])
    values = {"mixed": [3, "x"], "flag": [True, None], "count": [7, None],
              "nested": [{"a": 1}, [1, 2]]}
    for k, oid in enumerate(ids[:2]):
        attrs = doc["CityObjects"][oid]["attributes"]
        for name, vals in values.items():
            if vals[k] is not None:
                attrs[name] = vals[k]
    src = tmp_path / "mixed.city.json"
    src.write_text(json.dumps(doc))
    out = tmp_path / "mixed.gpkg"
    assert _run(["export", str(src), "-o", str(out), "-q"]).exit_code == 0
    meta, _, rows = _table(out)
    types = dict(zip(meta["fields"], meta["dtypes"], strict=True))
    assert types["mixed"] == "object" and types["flag"] == "bool" and types["count"] == "int64"
    by_id = {r["id"]: r for r in rows}
    first, second, third = (by_id[i] for i in ids[:3])
    assert (first["mixed"], second["mixed"]) == ("3", "x")
    assert first["flag"] is True or first["flag"] == 1
    # pyogrio reads a null of a bool / int field as NaN (the field's type is in meta above)
    assert all(v is None or np.isnan(v) for v in (second["flag"], third["count"]))
    assert first["count"] == 7
    assert json.loads(first["nested"]) == {"a": 1} and json.loads(second["nested"]) == [1, 2]
