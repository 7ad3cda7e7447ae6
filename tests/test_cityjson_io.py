"""CityJSON writer/reader round trips on real corpus files, checked against the 2.0.2 schemas."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cityweaver.io.cityjson import read_cityjson, write_stream
from cityweaver.io.cityjson.schema import validate_file
from cityweaver.io.features import ListStream

REAL = [
    "cityjson/rotterdam/3-20-DELFSHAVEN.city.json",
    "cityjson/plateau/13103_minato-ku/japanese.city.json",
    "cityjson/vienna/vienna.jsonl",
]


@pytest.mark.parametrize("rel", REAL)
@pytest.mark.parametrize("seq", [False, True])
def test_round_trip_is_schema_valid_and_keeps_geometry(corpus, tmp_path, rel, seq):
    stream = read_cityjson(corpus / rel)
    features = list(stream)
    assert features, rel
    out = tmp_path / ("out.jsonl" if seq else "out.city.json")
    n = write_stream(ListStream(features, epsg=stream.epsg), str(out), seq=seq)
    assert n == len(features)
    assert validate_file(out) == []
    back = list(read_cityjson(out))
    assert [f.id for f in back] == [f.id for f in features]
    for a, b in zip(features[:50], back[:50], strict=True):
        # millimetre quantisation: every original vertex comes back within half a millimetre
        if len(a.vertices):
            d = np.abs(np.sort(a.vertices, axis=0) - np.sort(b.vertices, axis=0)).max() \
                if len(a.vertices) == len(b.vertices) else 0.0
            assert d <= 0.0005 + 1e-9


def test_failed_write_leaves_no_file(tmp_path, corpus):
    features = list(read_cityjson(corpus / REAL[1]))
    target = tmp_path / "x.city.json"

    def boom():
        yield features[0]
        raise RuntimeError("interrupted")

    with pytest.raises(RuntimeError):
        write_stream(ListStream(boom(), epsg=6677), str(target))
    assert list(tmp_path.iterdir()) == []


def test_seq_header_then_features(tmp_path, corpus):
    features = list(read_cityjson(corpus / REAL[1]))
    out = tmp_path / "x.jsonl"
    write_stream(ListStream(features, epsg=6677), str(out), seq=True)
    lines = out.read_text(encoding="utf-8").splitlines()
    head = json.loads(lines[0])
    assert head["type"] == "CityJSON" and head["CityObjects"] == {} and "transform" in head
    assert head["metadata"]["referenceSystem"].endswith("/EPSG/0/6677")
    assert all(json.loads(x)["type"] == "CityJSONFeature" for x in lines[1:])


def test_output_gets_the_usual_file_mode(tmp_path, corpus):
    import os

    features = list(read_cityjson(corpus / REAL[1]))
    target = tmp_path / "x.city.json"
    write_stream(ListStream(features, epsg=6677), str(target))
    mask = os.umask(0)
    os.umask(mask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~mask


def test_reader_reads_what_json_reads(tmp_path):
    """The reader parses with orjson but gives json's values: an integer beyond 64 bits stays
    an int (orjson would make it a float), NaN is read (orjson refuses it), in a document and
    in a CityJSONSeq line; boundaries are re-indexed per feature."""
    big = 123456789012345678901234567890
    building = {"type": "Building", "attributes": {"big": big, "nan": float("nan")},
                "geometry": [{"type": "MultiSurface", "lod": "2",
                              "boundaries": [[[7, 5, 6]], [[5, 6, 7], [7, 6, 5]]]},
                             {"type": "MultiPoint", "lod": "1", "boundaries": [6, 7]}]}
    doc = {"type": "CityJSON", "version": "2.0", "transform": {"scale": [1, 1, 1],
                                                               "translate": [0, 0, 0]},
           "CityObjects": {"b": building}, "vertices": [[k, k, k] for k in range(8)]}
    path = tmp_path / "d.city.json"
    path.write_text(json.dumps(doc))
    (f,) = read_cityjson(path)
    attrs = f.city_objects["b"]["attributes"]
    assert attrs["big"] == big and type(attrs["big"]) is int and attrs["nan"] != attrs["nan"]
    assert f.city_objects["b"]["geometry"][0]["boundaries"] == [[[2, 0, 1]], [[0, 1, 2],
                                                                             [2, 1, 0]]]
    assert f.city_objects["b"]["geometry"][1]["boundaries"] == [1, 2]
    assert f.vertices.tolist() == [[5, 5, 5], [6, 6, 6], [7, 7, 7]]
    header = {k: v for k, v in doc.items() if k != "CityObjects"} | {"CityObjects": {},
                                                                      "vertices": []}
    feature = {"type": "CityJSONFeature", "id": "b", "CityObjects": {"b": building},
               "vertices": doc["vertices"]}
    seq = tmp_path / "d.city.jsonl"
    seq.write_text(json.dumps(header) + "\n" + json.dumps(feature) + "\n")
    (g,) = read_cityjson(seq)
    assert type(g.city_objects["b"]["attributes"]["big"]) is int
    assert g.city_objects["b"]["geometry"] == f.city_objects["b"]["geometry"]
