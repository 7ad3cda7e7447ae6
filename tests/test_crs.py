"""srsName parsing, the AdV table, JGD2011 zone choice and the x = east / y = north convention."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pyproj import Transformer

from cityweaver.errors import InputError
from cityweaver.geo.crs import (
    ADV_CRS,
    Reprojector,
    choose_target,
    jgd2011_zone,
    parse_epsg_option,
    parse_srs_name,
    zone_epsg,
)


@pytest.mark.parametrize("name, epsg", [
    ("EPSG:6697", 6697),
    ("epsg:28992", 28992),
    ("urn:ogc:def:crs:EPSG::28992", 28992),
    ("urn:ogc:def:crs:EPSG:6.12:25832", 25832),
    ("urn:x-ogc:def:crs:EPSG:7415", 7415),
    ("http://www.opengis.net/def/crs/EPSG/0/6697", 6697),
    ("https://www.opengis.net/def/crs/EPSG/0/25833", 25833),
    ("http://www.opengis.net/gml/srs/epsg.xml#4326", 4326),
])
def test_epsg_spellings(name: str, epsg: int) -> None:
    assert parse_srs_name(name).epsg == epsg


def test_compound_urn_uses_the_epsg_compound_code_when_there_is_one() -> None:
    crs = parse_srs_name("urn:ogc:def:crs,crs:EPSG::28992,crs:EPSG::5709")
    assert (crs.epsg, crs.horizontal, crs.vertical) == (7415, 28992, 5709)
    crs = parse_srs_name("urn:ogc:def:crs,crs:EPSG::25832,crs:EPSG::7837")
    assert (crs.epsg, crs.horizontal, crs.vertical) == (25832, 25832, 7837)


@pytest.mark.parametrize("name, horizontal, vertical", [
    ("urn:adv:crs:ETRS89_UTM32*DE_DHHN2016_NH*GCG2016", 25832, 7837),
    ("urn:adv:crs:ETRS89_UTM33*DE_DHHN2016_NH", 25833, 7837),
    ("urn:adv:crs:ETRS89_UTM32*DE_DHHN92_NH", 25832, 5783),
    ("urn:adv:crs:DE_DHDN_3GK2*DE_DHHN92_NH", 31466, 5783),
    ("urn:adv:crs:DE_DHDN_3GK3", 31467, None),
])
def test_adv_urns(name: str, horizontal: int, vertical: int | None) -> None:
    crs = parse_srs_name(name)
    assert crs.horizontal == horizontal and crs.vertical == vertical
    assert not crs.geographic


def test_adv_table_codes_are_real_epsg_codes() -> None:
    from pyproj import CRS

    for h, v in ADV_CRS.values():
        for code in (h, v):
            if code:
                assert CRS.from_epsg(code).name


@pytest.mark.parametrize("name", ["http://www.opengis.net/def/crs/EPSG/0/669", "EPSG:999999",
                                  "urn:adv:crs:MYSTERY", "WGS84", ""])
def test_unknown_srs_name_is_an_error_naming_it(name: str) -> None:
    with pytest.raises(InputError) as e:
        parse_srs_name(name, "f.gml")
    assert repr(name) in str(e.value) and "--crs-override" in str(e.value)


def test_epsg_option() -> None:
    assert parse_epsg_option("EPSG:6677") == 6677
    with pytest.raises(InputError):
        parse_epsg_option("EPSG:nope")


@pytest.mark.parametrize("lat, lon, pref, zone", [
    (35.68, 139.76, 13, 9),     # Chiyoda, Tokyo
    (34.69, 135.50, 27, 6),     # Osaka
    (36.30, 136.31, 17, 7),     # Kaga, Ishikawa
    (43.06, 141.35, 1, 12),     # Sapporo
    (27.09, 142.19, 13, 14),    # Chichijima, Ogasawara (Tokyo)
    (26.21, 127.68, 47, 15),    # Naha
    (34.05, 131.81, 35, 3),     # Shunan, Yamaguchi
    (35.68, 139.76, None, 9),   # no prefecture: nearest origin
    (34.69, 135.50, None, 6),
])
def test_jgd2011_zone(lat: float, lon: float, pref: int | None, zone: int) -> None:
    assert jgd2011_zone(lat, lon, pref) == zone


def test_zone_codes_are_the_compound_jgd2011_codes() -> None:
    assert [zone_epsg(z) for z in range(1, 14)] == list(range(10162, 10175))
    assert zone_epsg(14) == 6682


def test_choose_target() -> None:
    plateau = parse_srs_name("EPSG:6697")
    assert choose_target(plateau, "auto", (34.69, 135.5), 27) == 10167
    assert choose_target(plateau, "keep", (34.69, 135.5), 27) == 6697
    assert choose_target(plateau, "EPSG:6674", (34.69, 135.5), 27) == 6674
    nrw = parse_srs_name("urn:adv:crs:ETRS89_UTM32*DE_DHHN2016_NH*GCG2016")
    assert choose_target(nrw, "auto", (5729000.0, 324000.0), None) == 25832


@settings(max_examples=40, deadline=None)
@given(lat=st.floats(34.0, 37.5), lon=st.floats(138.5, 141.0), h=st.floats(-10, 800))
def test_reprojection_is_east_north_and_keeps_heights(lat: float, lon: float, h: float) -> None:
    """Same point through pyproj in EPSG axis order (northing, easting) must match x/y swapped."""
    rep = Reprojector(parse_srs_name("EPSG:6697"), 10170)
    out = rep(np.array([[lat, lon, h]]))[0]
    north, east = Transformer.from_crs("EPSG:6668", "EPSG:6677").transform(lat, lon)
    assert out[0] == pytest.approx(east, abs=1e-6)
    assert out[1] == pytest.approx(north, abs=1e-6)
    assert out[2] == pytest.approx(h, abs=1e-9)


def test_keep_gives_lon_lat() -> None:
    rep = Reprojector(parse_srs_name("EPSG:6697"), 6697)
    assert rep(np.array([[35.0, 139.0, 5.0]])).tolist() == [[139.0, 35.0, 5.0]]


@pytest.mark.parametrize("zone", range(1, 20))
def test_zone_pipeline_is_bit_identical_to_pyproj_from_crs(zone: int) -> None:
    """The prebuilt JGD2011 → zone pipeline gives exactly what pyproj's own choice gives."""
    from cityweaver.geo.crs import JGD2011_ZONES, SourceCRS

    lat0, lon0 = JGD2011_ZONES[zone][:2]
    rng = np.random.default_rng(zone)
    lat = lat0 + rng.uniform(-2, 2, 2000)
    lon = lon0 + rng.uniform(-1.5, 1.5, 2000)
    h = rng.uniform(-10, 3000, 2000)
    got = Reprojector(SourceCRS("EPSG:6697", 6697, 6697), zone_epsg(zone))(
        np.column_stack([lat, lon, h]))
    want = Transformer.from_crs(6697, zone_epsg(zone), always_xy=True).transform(lon, lat, h)
    assert np.array_equal(got, np.column_stack(want))
