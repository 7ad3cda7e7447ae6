"""The CityJSON / CityJSONSeq writer's bytes equal plain ``json.dumps`` of the same content.

The writer encodes with orjson where that gives the same bytes and falls back to ``json``
elsewhere; these tests rebuild each output with a straightforward reference (``np.unique`` over
rows, per-ring remapping, ``json.dumps``) and compare bytes, on real PLATEAU buildings and on
hypothesis-made features whose attributes hold everything json can write (exponent floats,
nan, huge ints, numpy scalars, tuples, non-ASCII and control characters).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cityweaver.io.citygml import read_citygml
from cityweaver.io.cityjson import CityJSONWriter, write_stream
from cityweaver.io.cityjson.writer import unique_rows
from cityweaver.io.features import Feature


def dumps(value: object) -> str:
    return json.dumps(value, ensure_ascii=False, separators=(",", ":"))


def remap(boundaries: list, inverse: np.ndarray) -> list:
    """Reference remapping: a list of ints is a ring, anything else nests further."""
    if boundaries and isinstance(boundaries[0], int):
        return [int(inverse[i]) for i in boundaries]
    return [remap(b, inverse) for b in boundaries]


def reference(feature: Feature, header: dict, offset: int) -> tuple[dict, list]:
    """(CityObjects, vertices) of one feature as the writer must write them."""
    tr = np.array(header["transform"]["translate"])
    scale = np.array(header["transform"]["scale"])
    ints = np.round((feature.vertices - tr) / scale).astype(np.int64)
    if len(ints):
        uniq, inverse = np.unique(ints, axis=0, return_inverse=True)
    else:
        uniq, inverse = ints, np.zeros(0, dtype=np.int64)
    inverse = np.asarray(inverse).reshape(-1) + offset
    objects = {}
    for oid, obj in feature.city_objects.items():
        obj = dict(obj)
        if obj.get("geometry"):
            obj["geometry"] = [{**g, "boundaries": remap(g["boundaries"], inverse)}
                               for g in obj["geometry"]]
        objects[oid] = obj
    return objects, uniq.tolist()


def check_outputs(features: list[Feature], tmp_path: Path, epsg: int | None = None) -> None:
    """Seq lines and the whole CityJSON document equal their json.dumps references."""
    seq, doc = tmp_path / "out.city.jsonl", tmp_path / "out.city.json"
    for target, is_seq in ((seq, True), (doc, False)):
        with CityJSONWriter(str(target), seq=is_seq, epsg=epsg) as w:
            for f in features:
                w.write(f)
    lines = seq.read_text(encoding="utf-8").split("\n")[:-1]  # not splitlines(): U+0085
    header = json.loads(lines[0])
    for f, line in zip(features, lines[1:], strict=True):
        objects, verts = reference(f, header, 0)
        assert line == dumps({"type": "CityJSONFeature", "id": f.id, "CityObjects": objects,
                              "vertices": verts})
    text = doc.read_text(encoding="utf-8")
    whole = json.loads(text)
    objects, verts = {}, []
    for f in features:
        o, v = reference(f, whole, len(verts))
        objects.update(o)
        verts += v
    head = {k: v for k, v in whole.items() if k not in ("CityObjects", "vertices")}
    assert text == dumps({**head, "CityObjects": objects, "vertices": verts}) + "\n"


@pytest.mark.parametrize("lod", ["highest", "all"])
def test_real_buildings_equal_json_dumps(samples: Path, tmp_path: Path, lod: str) -> None:
    stream = read_citygml([str(samples / "52350301_bldg_6697_op.gml")], lod=lod)
    features = list(stream)
    assert len(features) == 80
    check_outputs(features, tmp_path, epsg=stream.epsg)


def test_write_stream_to_a_file_equals_the_reference(samples: Path, tmp_path: Path) -> None:
    """write_stream (header from the stream, no flush per line to a file) as the CLI uses it."""
    stream = read_citygml([str(samples / "51357382_bldg_6697_op.gml")])
    out = tmp_path / "a.city.jsonl"
    assert write_stream(stream, str(out), seq=True) == 4
    lines = out.read_text(encoding="utf-8").split("\n")[:-1]
    header = json.loads(lines[0])
    assert header["metadata"]["referenceSystem"].endswith("/10167")
    features = list(read_citygml([str(samples / "51357382_bldg_6697_op.gml")]))
    for f, line in zip(features, lines[1:], strict=True):
        objects, verts = reference(f, header, 0)
        assert line == dumps({"type": "CityJSONFeature", "id": f.id, "CityObjects": objects,
                              "vertices": verts})


scalars = (st.none() | st.booleans() | st.integers(-(2**70), 2**70)
           | st.floats(allow_nan=False, allow_infinity=False)  # NaN/inf: refused, below
           | st.floats(min_value=-1e-3, max_value=1e-3) | st.floats(min_value=1e15, max_value=1e17)
           | st.text(st.characters(blacklist_categories=("Cs",)), max_size=8)
           | st.builds(np.float64, st.floats(-1e6, 1e6)))
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=3)
                      | st.tuples(inner, inner)
                      | st.dictionaries(st.text(max_size=4), inner, max_size=3), max_leaves=8)


@st.composite
def features(draw: st.DrawFn) -> Feature:
    n = draw(st.integers(3, 30))
    span = draw(st.sampled_from([50.0, 5000.0]))  # 5 km: wider than the packed key's 2**21 mm
    verts = np.array(draw(st.lists(st.tuples(*[st.floats(-span, span)] * 3),
                                   min_size=n, max_size=n))) + (40000.0, -120000.0, 10.0)
    ring = st.lists(st.integers(0, n - 1), min_size=3, max_size=6)
    surfaces = draw(st.lists(st.lists(ring, min_size=1, max_size=2), min_size=1, max_size=4))
    geom: dict = {"type": "MultiSurface", "lod": "2", "boundaries": surfaces}
    if draw(st.booleans()):
        geom["semantics"] = {"surfaces": [{"type": "RoofSurface", "x": draw(values)}],
                             "values": [draw(st.sampled_from([0, None])) for _ in surfaces]}
    root: dict = {"type": "Building", "attributes": draw(st.dictionaries(
        st.text(max_size=6), values, max_size=4)), "geometry": [geom]}
    fid = draw(st.text(min_size=1, max_size=6))
    return Feature(fid, {fid: root}, verts)


@settings(max_examples=60, deadline=None)
@given(st.lists(features(), min_size=1, max_size=3, unique_by=lambda f: f.id))
def test_any_attributes_equal_json_dumps(tmp_path_factory, feats: list[Feature]) -> None:
    check_outputs(feats, tmp_path_factory.mktemp("w"), epsg=6677)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), [1.0, float("-inf")],
                                 {"k": np.float64("nan")}])
@pytest.mark.parametrize("seq", [False, True])
def test_non_finite_attributes_are_refused_and_nothing_is_written(tmp_path, bad, seq):
    """JSON has no NaN/Infinity (json.dumps would write the invalid token NaN): an error
    naming the object, and no output file."""
    from cityweaver.errors import InputError
    from cityweaver.io.cityjson.writer import CityJSONWriter

    verts = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0]])
    f = Feature("b1", {"b1": {"type": "Building", "attributes": {"h": bad}, "geometry": [
        {"type": "MultiSurface", "lod": "2", "boundaries": [[[0, 1, 2]]]}]}}, verts)
    out = tmp_path / "o.city.json"
    with (pytest.raises(InputError, match="b1: a value is not a finite number"),
          CityJSONWriter(str(out), seq=seq, epsg=6677) as w):
        w.write(f)
    assert list(tmp_path.iterdir()) == []


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(*[st.integers(-(2**22), 2**22)] * 3), min_size=1, max_size=40),
       st.integers(0, 3))
def test_unique_rows_equals_numpy_unique(rows: list, repeat: int) -> None:
    ints = np.array(rows * (repeat + 1), dtype=np.int64)
    uniq, inverse = unique_rows(ints)
    ref, ref_inv = np.unique(ints, axis=0, return_inverse=True)
    assert np.array_equal(uniq, ref)
    assert np.array_equal(inverse, np.asarray(ref_inv).reshape(-1))
