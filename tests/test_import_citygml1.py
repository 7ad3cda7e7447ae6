"""CityGML 1.0 beyond PLATEAU: NRW (AdV profile, UTM32 + DHHN2016) and Den Haag (EPSG:28992)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from lxml import etree
from pyproj import Transformer

from cityweaver.io.citygml import read_citygml
from cityweaver.io.cityjson import read_cityjson, write_stream
from cityweaver.io.cityjson.schema import validate_file

GML = "http://www.opengis.net/gml"
# a small, a mid-sized and a part-rich NRW tile; the whole folder is in bench/import.py
NRW = ["LoD2_32_324_5729_1_NW.gml", "LoD2_32_326_5726_1_NW.gml", "LoD2_32_364_5635_1_NW.gml"]


def gml_counts(path: Path) -> tuple[int, int]:
    tree = etree.parse(str(path), etree.XMLParser(resolve_entities=False, no_network=True))
    return (int(tree.xpath("count(//*[local-name()='Building'])")),
            int(tree.xpath("count(//*[local-name()='BuildingPart'])")))


def convert(path: Path, out: Path, **kw) -> tuple[object, dict]:
    stream = read_citygml([str(path)], **kw)
    write_stream(stream, str(out))
    assert validate_file(out) == []
    return stream, json.loads(out.read_text(encoding="utf-8"))


@pytest.mark.parametrize("name", NRW)
def test_nrw_tiles(corpus: Path, tmp_path: Path, name: str) -> None:
    path = corpus / "citygml-de/nrw" / name
    stream, doc = convert(path, tmp_path / "o.city.json")
    b, p = gml_counts(path)
    types = [o["type"] for o in doc["CityObjects"].values()]
    assert (types.count("Building"), types.count("BuildingPart")) == (b, p)
    assert stream.epsg == 25832  # projected metric input kept as it is
    assert doc["metadata"]["cw_import"]["heightCRS"] == "EPSG:7837"  # DHHN2016
    solids = [g for o in doc["CityObjects"].values() for g in o.get("geometry", [])]
    assert solids and all(g["type"] == "Solid" and g["lod"] == "2" for g in solids)
    assert all("semantics" in g for g in solids)
    attrs = [o.get("attributes", {}) for o in doc["CityObjects"].values()
             if o["type"] == "Building"]
    assert all(str(a.get("Gemeindeschluessel", "05")).startswith("05") for a in attrs)


@pytest.mark.parametrize("name", ["DenHaag_1BwBP.gml", "dh_1.gml"])
def test_den_haag(corpus: Path, tmp_path: Path, name: str) -> None:
    path = corpus / "citygml-nl/denhaag" / name
    stream, doc = convert(path, tmp_path / "o.city.json")
    types = [o["type"] for o in doc["CityObjects"].values()]
    assert (types.count("Building"), types.count("BuildingPart")) == gml_counts(path) == (1, 6)
    assert stream.epsg == 28992
    root = next(o for o in doc["CityObjects"].values() if o["type"] == "Building")
    assert len(root["children"]) == 6


def test_nrw_position_against_pyproj(corpus: Path, tmp_path: Path) -> None:
    """Reproject an NRW building to ETRS89 / UTM 33 and compare with pyproj on the raw GML."""
    path = corpus / "citygml-de/nrw/LoD2_32_324_5729_1_NW.gml"
    tree = etree.parse(str(path))
    bldg = tree.xpath("//*[local-name()='Building']")[0]
    pts = np.array(" ".join(p.text for p in bldg.xpath(
        ".//*[local-name()='boundedBy']//*[local-name()='posList']")).split(), float).reshape(-1, 3)
    x, y = Transformer.from_crs("EPSG:25832", "EPSG:25833", always_xy=True).transform(
        pts[:, 0], pts[:, 1])
    expected = np.column_stack([x, y, pts[:, 2]])
    out = tmp_path / "utm33.city.json"
    stream, _ = convert(path, out, crs="EPSG:25833")
    assert stream.epsg == 25833
    got = next(f for f in read_cityjson(out) if f.id == bldg.get(f"{{{GML}}}id")).vertices
    d = np.abs(expected[:, None, :] - got[None, :, :]).max(axis=2).min(axis=1)
    assert d.max() < 0.0011


def test_gml_pos_rings_and_unknown_srs_override(corpus: Path, tmp_path: Path) -> None:
    """Den Haag rings are lists of gml:pos; with the override the numbers pass unchanged."""
    path = corpus / "citygml-nl/denhaag/dh_1.gml"
    f = next(iter(read_citygml([str(path)], crs_override="EPSG:7415")))
    assert f.vertices.shape[1] == 3 and len(f.vertices) > 50
    assert 78000 < f.vertices[:, 0].min() < 81000 and 456000 < f.vertices[:, 1].min() < 459000
