"""GML geometry → CityJSON boundaries: ring encodings, orientation, shells (property tests)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from cityweaver.io.citygml import read_citygml

HEAD = """<?xml version="1.0" encoding="UTF-8"?>
<core:CityModel xmlns:core="http://www.opengis.net/citygml/2.0"
 xmlns:bldg="http://www.opengis.net/citygml/building/2.0" xmlns:gml="http://www.opengis.net/gml"
 xmlns:xlink="http://www.w3.org/1999/xlink">
<gml:boundedBy><gml:Envelope srsName="EPSG:25832"><gml:lowerCorner>0 0 0</gml:lowerCorner>
<gml:upperCorner>1 1 1</gml:upperCorner></gml:Envelope></gml:boundedBy>
"""
CUBE = [  # outward-facing unit cube faces (counter-clockwise seen from outside)
    [(0, 0, 0), (0, 1, 0), (1, 1, 0), (1, 0, 0)],
    [(0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)],
    [(0, 0, 0), (1, 0, 0), (1, 0, 1), (0, 0, 1)],
    [(1, 0, 0), (1, 1, 0), (1, 1, 1), (1, 0, 1)],
    [(1, 1, 0), (0, 1, 0), (0, 1, 1), (1, 1, 1)],
    [(0, 1, 0), (0, 0, 0), (0, 0, 1), (0, 1, 1)],
]
TYPES = ["GroundSurface", "RoofSurface", "WallSurface", "WallSurface", "WallSurface",
         "WallSurface"]


def poslist(ring, origin=(500000.0, 5700000.0, 50.0), style: str = "posList") -> str:
    pts = [tuple(o + c for o, c in zip(origin, p, strict=True)) for p in ring + ring[:1]]
    if style == "posList":
        return "<gml:posList>" + " ".join(f"{v!r}" for p in pts for v in p) + "</gml:posList>"
    return "".join("<gml:pos>" + " ".join(map(repr, p)) + "</gml:pos>" for p in pts)


def cube_gml(faces=CUBE, style: str = "posList", xlink: bool = True) -> str:
    bounded = "".join(
        f'<bldg:boundedBy><bldg:{t} gml:id="s{i}"><bldg:lod2MultiSurface><gml:MultiSurface>'
        f'<gml:surfaceMember><gml:Polygon gml:id="p{i}"><gml:exterior><gml:LinearRing>'
        f'{poslist(f, style=style)}</gml:LinearRing></gml:exterior></gml:Polygon>'
        f'</gml:surfaceMember></gml:MultiSurface></bldg:lod2MultiSurface></bldg:{t}>'
        f'</bldg:boundedBy>' for i, (f, t) in enumerate(zip(faces, TYPES, strict=False)))
    solid = ""
    if xlink:
        members = "".join(f'<gml:surfaceMember xlink:href="#p{i}"/>' for i in range(len(faces)))
        solid = (f"<bldg:lod2Solid><gml:Solid><gml:exterior><gml:CompositeSurface>{members}"
                 f"</gml:CompositeSurface></gml:exterior></gml:Solid></bldg:lod2Solid>")
    return (HEAD + '<core:cityObjectMember><bldg:Building gml:id="cube">' + solid + bounded
            + "</bldg:Building></core:cityObjectMember></core:CityModel>\n")


def read(tmp_path: Path, text: str, **kw):
    f = tmp_path / "cube.gml"
    f.write_text(text, encoding="utf-8")
    stream = read_citygml([str(f)], **kw)
    return list(stream), stream.stats


def test_closed_cube_solid_with_semantics(tmp_path: Path) -> None:
    (feat,), stats = read(tmp_path, cube_gml())
    (g,) = feat.root["geometry"]
    assert g["type"] == "Solid" and g["lod"] == "2" and len(g["boundaries"][0]) == 6
    types = [g["semantics"]["surfaces"][v]["type"] for v in g["semantics"]["values"][0]]
    assert types == TYPES
    assert stats["open_shells"] == 0 and stats["duplicate_points"] == 0
    assert feat.vertices[:, 0].min() == 500000.0  # projected input kept as it is


def test_open_shell_and_duplicate_point_are_counted_not_fixed(tmp_path: Path) -> None:
    faces = [list(f) for f in CUBE[:5]]  # one wall missing → open
    faces[0] = [faces[0][0], faces[0][0], *faces[0][1:]]  # a repeated point
    (feat,), stats = read(tmp_path, cube_gml(faces))
    assert stats["open_shells"] == 1 and stats["duplicate_points"] == 1
    assert len(feat.root["geometry"][0]["boundaries"][0][0][0]) == 5  # kept as it was


def test_without_solid_the_boundary_surfaces_make_a_multisurface(tmp_path: Path) -> None:
    (feat,), _ = read(tmp_path, cube_gml(xlink=False))
    (g,) = feat.root["geometry"]
    assert g["type"] == "MultiSurface" and len(g["boundaries"]) == 6
    assert {s["type"] for s in g["semantics"]["surfaces"]} == set(TYPES)


def test_gml_pos_equals_poslist(tmp_path: Path) -> None:
    (a,), _ = read(tmp_path, cube_gml(style="posList"))
    (b,), _ = read(tmp_path, cube_gml(style="pos"))
    assert np.array_equal(a.vertices, b.vertices)
    assert a.root["geometry"] == b.root["geometry"]


def test_unresolved_xlink_is_counted(tmp_path: Path) -> None:
    text = cube_gml().replace('xlink:href="#p5"', 'xlink:href="#nowhere"')
    (feat,), stats = read(tmp_path, text)
    assert stats["unresolved_xlinks"] == 1
    assert len(feat.root["geometry"][0]["boundaries"][0]) == 5


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3), st.floats(-50, 500)),
                min_size=3, max_size=12, unique=True))
def test_ring_coordinates_round_trip(tmp_path_factory, pts) -> None:
    """Any ring survives GML → Feature exactly (closing point dropped, order kept)."""
    ring = [tuple(p) for p in pts]
    text = (HEAD + '<core:cityObjectMember><bldg:Building gml:id="b"><bldg:lod2MultiSurface>'
            '<gml:MultiSurface><gml:surfaceMember><gml:Polygon><gml:exterior><gml:LinearRing>'
            + poslist(ring, origin=(0.0, 0.0, 0.0)) +
            '</gml:LinearRing></gml:exterior></gml:Polygon></gml:surfaceMember>'
            '</gml:MultiSurface></bldg:lod2MultiSurface></bldg:Building></core:cityObjectMember>'
            '</core:CityModel>')
    (feat,), _ = read(tmp_path_factory.mktemp("ring"), text)
    (g,) = feat.root["geometry"]
    got = feat.vertices[g["boundaries"][0][0]]
    assert np.array_equal(got, np.array(ring, dtype=float))


def test_shell_checker_batches_count_like_one_by_one(corpus: Path) -> None:
    """Counting open shells per batch of buildings gives the per-building answer."""
    from cityweaver.io.citygml import reader

    path = str(corpus / "citygml-de/nrw/LoD2_32_326_5726_1_NW.gml")
    counts = []
    for batch in (1, 10**9):
        original = reader.ShellChecker.__init__.__defaults__
        reader.ShellChecker.__init__.__defaults__ = (batch,)
        try:
            stream = read_citygml([path])
            list(stream)
        finally:
            reader.ShellChecker.__init__.__defaults__ = original
        counts.append((stream.stats["open_shells"], stream.stats["duplicate_points"]))
    assert counts[0] == counts[1]
    assert counts[0][0] > 0  # this tile has shells with T-junctions (edges used once)


@settings(max_examples=25, deadline=None)
@given(face=st.integers(0, 5), at=st.integers(0, 14),
       bad=st.sampled_from(["x", "1,5", "3e", "--1", "0x1", "1.2.3", "nan x", "inf x"]))
def test_a_bad_number_in_any_ring_is_an_error(tmp_path_factory, face: int, at: int,
                                              bad: str) -> None:
    """Whichever ring and position holds it, a bad token is the one-line error, never a
    shorter ring: all of a solid's rings are parsed by one call, checked afterwards."""
    import pytest

    from cityweaver.errors import InputError

    text = cube_gml()
    rings = text.split("<gml:posList>")
    nums = rings[face + 1].split("</gml:posList>", 1)
    tokens = nums[0].split()
    tokens[at] = bad
    rings[face + 1] = " ".join(tokens) + "</gml:posList>" + nums[1]
    with pytest.raises(InputError, match="bad number in <posList>|not finite"):
        read(tmp_path_factory.mktemp("bad"), "<gml:posList>".join(rings))
