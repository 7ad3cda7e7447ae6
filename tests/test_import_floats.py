"""posList numbers read through orjson are the very doubles ``np.fromstring`` (strtod) gives.

The reader's fast path (:func:`cityweaver.io.citygml.geometry._json_numbers`) hands plain
single-space-separated numbers to orjson and declines everything JSON would read differently;
these tests compare it bit for bit with ``np.fromstring`` on real coordinates and on
hypothesis-made texts in every spelling GML allows (signs, ``-0``, ``.5``, ``1.``, exponents,
odd whitespace), and check that a declined text is still parsed, by the general path.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from cityweaver.io.citygml.geometry import _json_numbers, _parse_all


def reference(texts: list[str]) -> np.ndarray:
    """What the reader's general path parses: texts joined by nan, one nan at the end."""
    return np.fromstring(" nan ".join(texts) + " nan", dtype=np.float64, sep=" ")


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and np.array_equal(a.view(np.int64), b.view(np.int64))


def test_real_coordinates_equal_fromstring(corpus: Path) -> None:
    """PLATEAU (lat lon h, 15-17 digits) and NRW (UTM metres) posLists, bit for bit."""
    files = [corpus / "plateau" / "27100_osaka-shi" / "52350302_bldg_6697_op.gml",
             min((corpus / "citygml-de").rglob("*.gml"), key=lambda f: f.stat().st_size)]
    for f in files:
        texts = re.findall(r"<gml:posList[^>]*>([^<]*)</gml:posList>",
                           f.read_text(encoding="utf-8-sig"))
        assert len(texts) >= 10
        for i in range(0, len(texts), 20):
            chunk = texts[i:i + 20]
            got = _json_numbers(chunk)
            assert got is not None  # the real data takes the fast path
            assert same_bits(got, reference(chunk))


number = st.one_of(
    st.floats(allow_nan=False, allow_infinity=False).map(repr),
    st.floats(-1e7, 1e7).map(lambda v: f"{v:.{abs(hash(v)) % 19}f}"),
    st.integers(-(2**70), 2**70).map(str),
    st.sampled_from(["-0", "0", "-0.0", "+1.5", ".5", "1.", "1e5", "1E+05", "-2.5e-310",
                     "00.1", "1e400", "12345678901234567890123", "0.1e-5"]),
)
sep = st.sampled_from([" ", " ", " ", "  ", "\n", "\t", " \n  "])


@st.composite
def poslist_text(draw: st.DrawFn) -> str:
    nums = draw(st.lists(number, min_size=0, max_size=9))
    text = "".join(n + draw(sep) for n in nums)
    return draw(st.sampled_from(["", " ", "\n"])) + text


@settings(max_examples=300, deadline=None)
@given(st.lists(poslist_text(), min_size=1, max_size=4))
def test_fast_path_equals_fromstring_or_declines(texts: list[str]) -> None:
    got = _json_numbers(texts)
    try:
        ref = reference(texts)
    except ValueError:  # a text strtod refuses: the fast path must not accept it either
        assert got is None
        return
    if got is not None:
        assert same_bits(got, ref)


def test_declined_texts_are_still_parsed() -> None:
    """``-0`` (JSON would drop its sign) goes to np.fromstring, and keeps it."""
    from lxml import etree

    gml = "http://www.opengis.net/gml"
    poly = etree.fromstring(
        f'<gml:Polygon xmlns:gml="{gml}"><gml:exterior><gml:LinearRing><gml:posList>'
        "-0 1 2 3 4 5 6 7 8 -0 1 2</gml:posList></gml:LinearRing></gml:exterior>"
        "</gml:Polygon>")
    lists = [list(poly.iter(f"{{{gml}}}posList"))]
    assert _json_numbers([lists[0][0].text]) is None
    (ring,), = _parse_all(lists)
    assert ring.tolist() == [-0.0, 1, 2, 3, 4, 5, 6, 7, 8, -0.0, 1, 2]
    assert np.signbit(ring[0])
