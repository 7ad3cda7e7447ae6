"""JIS X 0410 mesh codes against known cells, round trips, and the corpus' own file names."""

from __future__ import annotations

import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cityweaver.errors import InputError
from cityweaver.geo import meshcode


def test_known_codes() -> None:
    # Tokyo station (35.681236 N, 139.767125 E) is in 3rd-order mesh 53394611
    assert meshcode.from_latlon(35.681236, 139.767125) == "53394611"
    assert meshcode.from_latlon(35.681236, 139.767125, 4) == "5339"
    assert meshcode.from_latlon(35.681236, 139.767125, 6) == "533946"
    b = meshcode.bounds("53394525")
    assert b.south == pytest.approx(35 + 41 / 60)  # 35°41'00"
    assert b.west == pytest.approx(139 + 41.25 / 60)  # 139°41'15"
    assert b.north - b.south == pytest.approx(30 / 3600)
    assert b.east - b.west == pytest.approx(45 / 3600)
    one = meshcode.bounds("5339")
    assert (one.south, one.west) == (pytest.approx(53 / 1.5), 139.0)
    # half mesh: 1 = SW, 4 = NE
    sw, ne = meshcode.bounds("533946111"), meshcode.bounds("533946114")
    assert sw.south == pytest.approx(meshcode.bounds("53394611").south)
    assert ne.north == pytest.approx(meshcode.bounds("53394611").north)
    assert ne.east == pytest.approx(meshcode.bounds("53394611").east)


def test_bad_codes() -> None:
    for bad in ("533", "53394", "53394811", "533946115", "abcd1234"):
        assert not meshcode.is_meshcode(bad)
    with pytest.raises(InputError):
        meshcode.bounds("53398")
    assert meshcode.code_from_name("53394525.png") == "53394525"
    assert meshcode.code_from_name("52350302_bldg_6697_op.gml") == "52350302"
    assert meshcode.code_from_name("LoD2_32_280_5652_1_NW.gml") is None
    assert meshcode.code_from_name("12345.png") is None


@settings(max_examples=300, deadline=None)
@given(st.floats(20.0, 46.0), st.floats(122.0, 154.0), st.sampled_from(meshcode.LENGTHS))
def test_roundtrip(lat: float, lon: float, digits: int) -> None:
    code = meshcode.from_latlon(lat, lon, digits)
    assert len(code) == digits
    b = meshcode.bounds(code)
    tol = 1e-9
    assert b.south - tol <= lat <= b.north + tol and b.west - tol <= lon <= b.east + tol
    assert meshcode.from_latlon(*b.center, digits) == code
    # prefixes are the coarser cells
    for d in meshcode.LENGTHS:
        if d < digits:
            assert meshcode.from_latlon(lat, lon, d) == code[:d]


def test_corpus_files_lie_in_their_cells(corpus) -> None:
    """Each PLATEAU file's first coordinate is inside the mesh cell its name gives."""
    checked = 0
    for path in sorted((corpus / "plateau").rglob("*.gml")):
        code = meshcode.code_from_name(path.name)
        if code is None or "citygml3" in path.parts:
            continue
        with open(path, encoding="utf-8") as fh:
            head = fh.read(400_000)
        m = re.search(r"<gml:posList[^>]*>\s*([-\d.]+)\s+([-\d.]+)", head)
        if not m:
            continue
        lat, lon = float(m.group(1)), float(m.group(2))
        b = meshcode.bounds(code)
        pad = 0.3 * (b.north - b.south)  # buildings on a cell edge may straddle it
        assert b.south - pad <= lat <= b.north + pad, path
        assert b.west - pad <= lon <= b.east + pad, path
        checked += 1
    assert checked >= 10
