"""The fast reader (document cut into runs of whole members, each parsed by ``fromstring``)
gives what the whole-document ``iterparse`` reader gives, and hands over to it, with the same
results and error lines, wherever a run cannot be cut or parsed."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cityweaver.errors import InputError
from cityweaver.io.citygml import read_citygml

OSAKA = "plateau/27100_osaka-shi/52350302_bldg_6697_op.gml"  # 4 MB: four runs, appearance
MEMBER_END = b"</core:cityObjectMember>"


def features(path: Path, lod: str = "highest") -> tuple[list, dict]:
    stream = read_citygml([str(path)], lod=lod)
    out = [(f.id, json.dumps(f.city_objects, sort_keys=True), f.vertices.tobytes())
           for f in stream]
    stats = {k: v for k, v in stream.stats.items() if k != "bytes"}
    return out, stats


def member_end(data: bytes, k: int) -> int:
    """Offset just after the k-th member's end tag."""
    pos = 0
    for _ in range(k):
        pos = data.index(MEMBER_END, pos) + len(MEMBER_END)
    return pos


@pytest.fixture(scope="module")
def osaka(corpus: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[bytes, tuple]:
    """The file's bytes, and its features read from a copy (no code lists beside it, as
    beside the variants below)."""
    data = (corpus / OSAKA).read_bytes()
    copy = tmp_path_factory.mktemp("osaka") / "o.gml"
    copy.write_bytes(data)
    return data, features(copy)


def test_comments_that_hide_member_end_tags(osaka: tuple, tmp_path: Path) -> None:
    """A member end tag inside a comment at the end of every member from the 100th on: the
    run cut there does not parse, so the rest is read by iterparse; the features are the
    same (comments are dropped)."""
    data, (want, stats) = osaka
    at = member_end(data, 99)
    fake = b"<!-- " + MEMBER_END + b" -->" + MEMBER_END
    f = tmp_path / "c.gml"
    f.write_bytes(data[:at] + data[at:].replace(MEMBER_END, fake))
    got, got_stats = features(f)
    assert len(got) == len(want) == 183
    assert got == want
    assert got_stats == stats


def test_members_with_text_and_whitespace_between(osaka: tuple, tmp_path: Path) -> None:
    data, (want, stats) = osaka
    at = member_end(data, 120)
    f = tmp_path / "t.gml"
    f.write_bytes(data[:at] + b"\n\r\n\t  \n" + data[at:])
    assert features(f) == (want, stats)


def test_malformed_late_in_the_file_gives_the_documents_line(osaka: tuple,
                                                           tmp_path: Path) -> None:
    """An error in a run far from the file's start still names the file's own line."""
    data, _ = osaka
    at = data.index(b"<bldg:measuredHeight", member_end(data, 160))
    line = data[:at].count(b"\n") + 1
    f = tmp_path / "m.gml"
    f.write_bytes(data[:at] + b"<bldg:x a=1/>" + data[at:])  # unquoted: an error right there
    with pytest.raises(InputError, match="malformed XML") as err:
        features(f)
    assert f"{f}:{line}:" in str(err.value)


def test_truncated_file_is_malformed(osaka: tuple, tmp_path: Path) -> None:
    data, _ = osaka
    f = tmp_path / "cut.gml"
    f.write_bytes(data[:member_end(data, 150) + 40])
    with pytest.raises(InputError, match="malformed XML"):
        features(f)


def test_shift_jis_document(osaka: tuple, tmp_path: Path) -> None:
    """A document in another (ASCII-compatible) encoding is left to iterparse whole."""
    data, (want, stats) = osaka
    text = data.decode("utf-8").replace("encoding='UTF-8'", "encoding='Shift_JIS'", 1)
    f = tmp_path / "sjis.gml"
    f.write_bytes(text.encode("shift_jis"))
    assert features(f) == (want, stats)


def test_lod_all_and_many_runs_agree_with_member_count(corpus: Path) -> None:
    got, stats = features(corpus / OSAKA, lod="all")
    assert stats["buildings"] == len(got) == 183
    assert all(np.isfinite(np.frombuffer(v)).all() for _, _, v in got)


def test_root_in_the_default_namespace(osaka: tuple, tmp_path: Path) -> None:
    data, (want, stats) = osaka
    data = data.replace(b"<core:CityModel ", b'<CityModel xmlns="http://www.opengis.net/'
                        b'citygml/2.0" ', 1).replace(b"</core:CityModel>", b"</CityModel>")
    f = tmp_path / "default.gml"
    f.write_bytes(data)
    assert features(f) == (want, stats)
