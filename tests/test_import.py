"""`cityweaver import` on real PLATEAU CityGML 2.0: counts, geometry, semantics, CRS, CLI."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from lxml import etree
from pyproj import Transformer

from cityweaver.cli import main
from cityweaver.io.citygml import read_citygml
from cityweaver.io.cityjson import read_cityjson, write_stream
from cityweaver.io.cityjson.schema import validate_file

XLINK = "{http://www.w3.org/1999/xlink}href"
GML = "http://www.opengis.net/gml"


def gml_counts(path: Path) -> tuple[int, int]:
    """Buildings and BuildingParts as a full (non-streaming) lxml parse sees them."""
    tree = etree.parse(str(path), etree.XMLParser(resolve_entities=False, no_network=True))
    b = tree.xpath("count(//*[local-name()='Building'])")
    p = tree.xpath("count(//*[local-name()='BuildingPart'])")
    return int(b), int(p)


def import_file(path: Path, out: Path, **kw) -> tuple[object, dict]:
    stream = read_citygml([str(path)], **kw)
    write_stream(stream, str(out))
    assert validate_file(out) == []
    return stream, json.loads(out.read_text(encoding="utf-8"))


def run_cli(*args: str) -> tuple[int, str, str]:
    res = CliRunner().invoke(main, ["import", *args])
    return res.exit_code, res.stdout, res.stderr


# ---- whole-file behaviour on the samples --------------------------------------------------------

@pytest.mark.parametrize("name, epsg", [("51357382_bldg_6697_op.gml", 10167),  # Osaka: zone VI
                                        ("52350301_bldg_6697_op.gml", 10167),
                                        ("52397519_bldg_6697_op.gml", 10170)])  # Yokosuka: IX
def test_samples_counts_schema_and_lod2_solids(samples: Path, tmp_path: Path, name: str,
                                               epsg: int) -> None:
    stream, doc = import_file(samples / name, tmp_path / "out.city.json")
    buildings, parts = gml_counts(samples / name)
    types = [o["type"] for o in doc["CityObjects"].values()]
    assert types.count("Building") == buildings == stream.stats["buildings"]
    assert types.count("BuildingPart") == parts == stream.stats["parts"]
    lod2 = [g for o in doc["CityObjects"].values() for g in o.get("geometry", [])
            if g["lod"] == "2"]
    assert lod2 and all(g["type"] == "Solid" and "semantics" in g for g in lod2)
    kinds = {s["type"] for g in lod2 for s in g["semantics"]["surfaces"]}
    assert {"RoofSurface", "WallSurface", "GroundSurface"} <= kinds
    assert doc["metadata"]["referenceSystem"].endswith(f"/{epsg}")


def test_xlink_surfaces_resolve_to_the_boundary_polygons(samples: Path) -> None:
    """Every lod2Solid surfaceMember of Yokosuka is an xlink; each must become a surface."""
    path = samples / "52397519_bldg_6697_op.gml"
    tree = etree.parse(str(path))
    hrefs = {}
    for solid in tree.iter("{http://www.opengis.net/citygml/building/2.0}lod2Solid"):
        owner = solid.getparent().get(f"{{{GML}}}id")
        hrefs[owner] = [m.get(XLINK) for m in solid.iter(f"{{{GML}}}surfaceMember")]
    assert hrefs and all(all(h.startswith("#") for h in v) for v in hrefs.values())
    feats = {oid: obj for f in read_citygml([str(path)]) for oid, obj in f.city_objects.items()}
    for owner, members in hrefs.items():
        solid = next(g for g in feats[owner]["geometry"] if g["type"] == "Solid")
        assert len(solid["boundaries"][0]) == len(members)
        assert None not in solid["semantics"]["values"][0]


def test_building_parts_are_children(samples: Path) -> None:
    feats = list(read_citygml([str(samples / "52397519_bldg_6697_op.gml")]))
    with_parts = [f for f in feats if len(f.city_objects) > 1]
    assert len(with_parts) == 1
    f = with_parts[0]
    kids = f.root["children"]
    assert len(kids) == 2
    for k in kids:
        assert f.city_objects[k]["type"] == "BuildingPart"
        assert f.city_objects[k]["parents"] == [f.id]


def test_position_matches_pyproj(samples: Path, tmp_path: Path) -> None:
    """Every LoD2 vertex of a known Osaka building lands where pyproj puts its GML point."""
    path = samples / "51357382_bldg_6697_op.gml"
    tree = etree.parse(str(path))
    bldg = tree.xpath("//*[local-name()='Building']")[0]
    bid = bldg.get(f"{{{GML}}}id")
    pts = np.array(" ".join(p.text for p in bldg.xpath(
        ".//*[local-name()='boundedBy']//*[local-name()='posList']")).split(), float).reshape(-1, 3)
    # EPSG:6674 is JGD2011 / zone VI in EPSG axis order: (northing, easting) from (lat, lon)
    north, east = Transformer.from_crs("EPSG:6668", "EPSG:6674").transform(pts[:, 0], pts[:, 1])
    expected = np.column_stack([east, north, pts[:, 2]])
    out = tmp_path / "o.city.json"
    import_file(path, out)
    feature = next(f for f in read_cityjson(out) if f.id == bid)
    got = feature.vertices
    d = np.abs(expected[:, None, :] - got[None, :, :]).max(axis=2).min(axis=1)
    assert d.max() < 0.0011  # millimetre quantisation
    assert 10000 < np.mean(-expected[:, 1]) < 200000  # Osaka is south of the zone VI origin


def test_crs_keep_gives_lon_lat(samples: Path, tmp_path: Path) -> None:
    out = tmp_path / "k.city.json"
    stream, doc = import_file(samples / "51357382_bldg_6697_op.gml", out, crs="keep")
    assert stream.epsg == 6697
    lo = doc["metadata"]["geographicalExtent"]
    assert 135 < lo[0] < 136 and 34 < lo[1] < 35


def test_lod_options(samples: Path) -> None:
    path = str(samples / "52397519_bldg_6697_op.gml")
    lods_all = {g["lod"] for f in read_citygml([path], lod="all") for _, g in f.geometries()}
    assert lods_all == {"0", "1", "2"}
    only1 = [g for f in read_citygml([path], lod="1") for _, g in f.geometries()]
    assert only1 and all(g["lod"] == "1" and g["type"] == "Solid" for g in only1)
    highest = {oid: [g["lod"] for g in obj["geometry"]]
               for f in read_citygml([path]) for oid, obj in f.city_objects.items()}
    assert all(len(set(v)) <= 1 for v in highest.values())
    assert sum(v == ["2"] for v in highest.values()) == 3


# ---- attributes ------------------------------------------------------------------------

def test_uro_attributes_and_no_value(corpus: Path) -> None:
    path = corpus / "plateau/35215_shunan-shi/51311568_bldg_6697_op.gml"
    f = next(iter(read_citygml([str(path)])))
    a = f.root["attributes"]
    assert a["uro:buildingIDAttribute"]["uro:buildingID"] == "35215-bldg-48920"
    assert a["uro:buildingDetailAttribute"]["uro:totalFloorArea"] is None  # -9999
    assert a["storeysAboveGround"] is None  # PLATEAU 9999 = unknown
    risks = a["uro:bldgDisasterRiskAttribute"]
    assert {r["type"] for r in risks} == {"uro:RiverFloodingRiskAttribute",
                                          "uro:LandSlideRiskAttribute"}


def test_uro14_forms_are_normalised(corpus: Path) -> None:
    path = corpus / "plateau/13104_shinjuku-ku/53394525_bldg_6697_2_op.gml"
    f = next(iter(read_citygml([str(path)])))
    a = f.root["attributes"]
    assert a["uro:buildingDetailAttribute"]["uro:city"] == "13104"  # uro 1.4 buildingDetails
    assert isinstance(a["uro:keyValuePairAttribute"], list)  # uro 1.4 extendedAttribute
    assert [o["type"] for o in f.city_objects.values()].count("BuildingInstallation") == 3


CODELIST = """<?xml version="1.0" encoding="UTF-8"?>
<gml:Dictionary xmlns:gml="http://www.opengis.net/gml" gml:id="Building_usage">
  <gml:name>Building_usage</gml:name>
  <gml:dictionaryEntry><gml:Definition gml:id="id401">
    <gml:description>業務施設</gml:description><gml:name>401</gml:name>
  </gml:Definition></gml:dictionaryEntry>
  <gml:dictionaryEntry><gml:Definition gml:id="id422">
    <gml:description>文教厚生施設</gml:description><gml:name>422</gml:name>
  </gml:Definition></gml:dictionaryEntry>
</gml:Dictionary>
"""


def _dataset_zip(samples: Path, tmp_path: Path) -> Path:
    z = tmp_path / "14201_yokosuka-shi_2020_citygml_1_op.zip"
    with zipfile.ZipFile(z, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.write(samples / "52397519_bldg_6697_op.gml", "ds/udx/bldg/52397519_bldg_6697_op.gml")
        zf.writestr("ds/codelists/Building_usage.xml", CODELIST)
        zf.writestr("ds/udx/tran/ignored.gml", "<not-read/>")
    return z


def test_zip_read_in_place_with_codelists(samples: Path, tmp_path: Path) -> None:
    z = _dataset_zip(samples, tmp_path)
    stream = read_citygml([str(z)])
    feats = list(stream)
    assert stream.stats["files"] == 1 and len(feats) == 13
    a = feats[0].root["attributes"]
    assert a["usage"] == "文教厚生施設" and a["usage_code"] == "422"
    assert stream.stats["attributes_decoded"] >= 1
    assert not list(tmp_path.glob("ds"))  # nothing unpacked


def test_folder_with_codelists_beside_udx(samples: Path, tmp_path: Path) -> None:
    (tmp_path / "ds/udx/bldg").mkdir(parents=True)
    (tmp_path / "ds/codelists").mkdir()
    shutil.copy(samples / "52397519_bldg_6697_op.gml", tmp_path / "ds/udx/bldg/")
    (tmp_path / "ds/codelists/Building_usage.xml").write_text(CODELIST, encoding="utf-8")
    feats = list(read_citygml([str(tmp_path / "ds")]))
    assert feats[0].root["attributes"]["usage"] == "文教厚生施設"


# ---- CLI -------------------------------------------------------------------------------

def test_cli_output_file_and_summary(samples: Path, tmp_path: Path) -> None:
    out = tmp_path / "osaka.city.json"
    code, stdout, stderr = run_cli(str(samples / "52350301_bldg_6697_op.gml"), "-o", str(out))
    assert code == 0 and stdout == ""
    assert "buildings 80" in stderr and "LoD2 80" in stderr and "EPSG:10167" in stderr
    assert validate_file(out) == []


def test_cli_seq_to_stdout(samples: Path, tmp_path: Path) -> None:
    code, stdout, stderr = run_cli(str(samples / "52397519_bldg_6697_op.gml"), "--seq", "-q")
    assert code == 0 and stderr == ""
    lines = stdout.splitlines()
    assert json.loads(lines[0])["type"] == "CityJSON"
    assert len(lines) == 1 + 13
    out = tmp_path / "s.city.jsonl"
    out.write_text(stdout, encoding="utf-8")
    assert validate_file(out) == []


def test_cli_bad_crs_option(samples: Path) -> None:
    code, _, stderr = run_cli(str(samples / "51357382_bldg_6697_op.gml"), "--crs", "EPSG:0")
    assert code == 2 and "unknown CRS" in stderr


def test_cjio_reads_the_seq_output(samples: Path, tmp_path: Path) -> None:
    if shutil.which("cjio") is None:
        pytest.skip("cjio not installed")
    sample = samples / "52397519_bldg_6697_op.gml"
    out = tmp_path / "x.city.json"
    cmd = (f'"{sys.executable}" -m cityweaver import "{sample}" --seq -q '
           f'| cjio --suppress_msg stdin save stdout > "{out}"')
    subprocess.run(cmd, shell=True, check=True, timeout=120)
    doc = json.loads(out.read_text(encoding="utf-8"))
    assert sum(o["type"] == "Building" for o in doc["CityObjects"].values()) == 13
    info = subprocess.run(["cjio", str(out), "info"], capture_output=True, text=True,
                          timeout=120, check=True)
    assert "EPSG = 10170" in info.stdout and "Building (13)" in info.stdout


def test_several_inputs_share_the_first_inputs_crs(samples: Path, tmp_path: Path) -> None:
    """Osaka (zone VI) then Yokosuka: one output CRS for all, chosen from the first input."""
    from cityweaver.io.inputs import open_buildings

    stream = open_buildings([str(samples / "51357382_bldg_6697_op.gml"),
                             str(samples / "52397519_bldg_6697_op.gml")], lod="2")
    out = tmp_path / "both.city.json"
    write_stream(stream, str(out))
    assert validate_file(out) == []
    doc = json.loads(out.read_text(encoding="utf-8"))
    assert stream.epsg == 10167
    assert sum(o["type"] == "Building" for o in doc["CityObjects"].values()) == 4 + 13
    assert stream.stats["files"] == 2


def test_interior_rings_are_kept(corpus: Path) -> None:
    """An Osaka roof polygon with two gml:interior rings becomes one surface of three rings."""
    path = corpus / "plateau/27100_osaka-shi/51357371_bldg_6697_op.gml"
    stream = read_citygml([str(path)])
    rings = sorted(len(s) for f in stream for _, g in f.geometries()
                   for shell in g["boundaries"] for s in shell if len(s) > 1)
    assert rings == [2, 3]
    assert stream.stats["lods"] == {"1": 3, "2": 9}
    assert stream.current_source == str(path)
