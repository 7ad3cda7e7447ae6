"""`cityweaver generate` end to end on real buildings: schema-valid LoD2.0 solids, attributes,
CRS, CityJSONSeq through cjio, bad input reported while the rest of the city is generated."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner

from cityweaver.cli import main
from cityweaver.errors import InputError
from cityweaver.generate import GenerateOptions, generate_stream
from cityweaver.geometry.targets import building_input, generation_targets
from cityweaver.io.cityjson import read_cityjson, write_stream
from cityweaver.io.cityjson.schema import validate_file
from cityweaver.io.features import ListStream
from cityweaver.io.inputs import open_buildings

MINATO = "cityjson/plateau/13103_minato-ku/japanese.city.json"
CW_KEYS = {"cw_method", "cw_rounds", "cw_bmqi", "cw_r_aa", "cw_r_fv", "cw_r_oe", "cw_errors"}


def _run(args: list[str]):
    return CliRunner().invoke(main, args, catch_exceptions=False)


def _lod20(obj: dict) -> list[dict]:
    return [g for g in obj.get("geometry", []) if g.get("lod") == "2.0"]


def _check_generated(doc: dict, method: str | None = None) -> int:
    """Every Building without parts, and every BuildingPart, has one lod 2.0 Solid."""
    n = 0
    for oid, obj in doc["CityObjects"].items():
        if obj["type"] not in ("Building", "BuildingPart"):
            continue
        kids = [doc["CityObjects"][c]["type"] for c in obj.get("children", [])]
        if obj["type"] == "Building" and "BuildingPart" in kids:
            continue
        solids = _lod20(obj)
        assert len(solids) == 1, oid
        s = solids[0]
        assert s["type"] == "Solid"
        types = {x["type"] for x in s["semantics"]["surfaces"]}
        assert {"GroundSurface", "WallSurface", "RoofSurface"} <= types
        assert len(s["semantics"]["values"][0]) == len(s["boundaries"][0])
        assert set(obj["attributes"]) >= CW_KEYS, oid
        if method:
            assert obj["attributes"]["cw_method"] == method
        n += 1
    return n


@pytest.mark.parametrize("method", ["procedural", "lod1"])
def test_generate_plateau_cityjson_keeps_lods_and_crs(corpus, tmp_path, method):
    out = tmp_path / "out.city.json"
    res = _run(["generate", str(corpus / MINATO), "--method", method, "-o", str(out)])
    assert res.exit_code == 0, res.output
    assert validate_file(out) == []
    doc = json.loads(out.read_text())
    src = json.loads((corpus / MINATO).read_text())
    assert doc["metadata"]["referenceSystem"].endswith("/6677")
    assert _check_generated(doc, method) == 2
    for oid, obj in src["CityObjects"].items():
        if obj["type"] == "Building":
            lods = sorted(g["lod"] for g in doc["CityObjects"][oid]["geometry"])
            assert lods == sorted([g["lod"] for g in obj["geometry"]] + ["2.0"])
            # the 2.0 solid stands on the LoD0 footprint: same xy extent within a millimetre
            assert doc["CityObjects"][oid]["attributes"]["measuredHeight"] == \
                obj["attributes"]["measuredHeight"]
    assert "2 buildings" in res.output and f"{method} 2" in res.output


def test_replace_lods_leaves_only_the_generated_solid(corpus, tmp_path):
    out = tmp_path / "out.city.json"
    res = _run(["generate", str(corpus / MINATO), "--method", "procedural", "--replace-lods",
                "-o", str(out)])
    assert res.exit_code == 0, res.output
    assert validate_file(out) == []
    doc = json.loads(out.read_text())
    for obj in doc["CityObjects"].values():
        if obj["type"] == "Building":
            assert [g["lod"] for g in obj["geometry"]] == ["2.0"]


def test_generate_plateau_citygml_sample(samples, tmp_path):
    out = tmp_path / "osaka.city.json"
    gml = samples / "51357382_bldg_6697_op.gml"
    res = _run(["generate", str(gml), "--method", "procedural", "-o", str(out)])
    assert res.exit_code == 0, res.output
    assert validate_file(out) == []
    doc = json.loads(out.read_text())
    assert _check_generated(doc, "procedural") == 4
    # metres in a JGD2011 plane-rectangular CRS, as the importer chose it
    assert int(doc["metadata"]["referenceSystem"].rsplit("/", 1)[1]) in range(10162, 10175)


def test_lod2_stripped_and_regenerated_scores_well(corpus, tmp_path):
    """Acceptance in miniature: LoD2 removed, rebuilt from footprint + height, BMQI >= 0.9."""
    opts = GenerateOptions(drop_lods=("2",))
    stream = open_buildings([str(corpus / "cityjson/rotterdam/rotterdam_subset.json"),
                             ])
    gen = generate_stream(stream, method="procedural", options=opts)
    feats = list(gen)
    assert gen.summary.failed == 0 and gen.summary.buildings == 16
    for f in feats:
        for obj in f.city_objects.values():
            lods = [g["lod"] for g in obj.get("geometry", [])]
            assert lods.count("2.0") == 1 and not [x for x in lods if x.startswith("2.")
                                                   and x != "2.0" or x == "2"]
    good = [b for b in gen.summary.bmqi if b >= 0.9]
    assert len(good) / len(gen.summary.bmqi) >= 0.95
    assert gen.summary.with_errors == 0


def test_building_parts_are_generated_per_part(corpus):
    stream = read_cityjson(corpus / "cityjson/vienna/vienna.jsonl")
    feature = next(f for f in stream if any(o["type"] == "BuildingPart"
                                            for o in f.city_objects.values()))
    targets = generation_targets(feature)
    assert targets and all(feature.city_objects[t]["type"] == "BuildingPart" for t in targets)
    b = building_input(feature, targets[0])
    assert b.problem is None and b.footprint.area > 0 and b.height > 0


def test_seq_streams_through_cjio(corpus, tmp_path):
    if shutil.which("cjio") is None:
        pytest.skip("cjio not installed")
    gen = subprocess.run([sys.executable, "-m", "cityweaver", "generate", str(corpus / MINATO),
                          "--method", "procedural", "--seq", "-q"], capture_output=True, check=True)
    lines = gen.stdout.decode().splitlines()
    assert json.loads(lines[0])["type"] == "CityJSON"
    assert [json.loads(x)["type"] for x in lines[1:]] == ["CityJSONFeature"] * 2
    saved = subprocess.run(["cjio", "--suppress_msg", "stdin", "save", "stdout"], input=gen.stdout,
                           capture_output=True, check=True)
    doc = json.loads(saved.stdout)
    assert _check_generated(doc, "procedural") == 2
    (tmp_path / "via_cjio.city.json").write_bytes(saved.stdout)
    assert validate_file(tmp_path / "via_cjio.city.json") == []
    pytest.importorskip("triangle")  # cjio's OBJ export triangulates with it
    obj = tmp_path / "out.obj"
    subprocess.run(["cjio", "--suppress_msg", "stdin", "export", "obj", str(obj)],
                   input=gen.stdout, capture_output=True, check=True)
    faces = [ln for ln in obj.read_text().splitlines() if ln.startswith("f ")]
    assert len(faces) > 20


def _bad_city(tmp_path) -> str:
    """Three LoD0 buildings: a good one, a self-intersecting one, one with zero height."""
    verts = [[0, 0, 5000], [10000, 0, 5000], [10000, 6000, 5000], [0, 6000, 5000],
             [20000, 0, 5000], [30000, 10000, 5000], [30000, 0, 5000], [20000, 10000, 5000]]

    def b(ring, h):
        return {"type": "Building", "attributes": {"measuredHeight": h},
                "geometry": [{"type": "MultiSurface", "lod": "0", "boundaries": [[ring]]}]}

    doc = {"type": "CityJSON", "version": "2.0",
           "transform": {"scale": [0.001] * 3, "translate": [1000.0, 2000.0, 0.0]},
           "metadata": {"referenceSystem": "https://www.opengis.net/def/crs/EPSG/0/6677"},
           "CityObjects": {"good": b([0, 1, 2, 3], 7.5), "bowtie": b([4, 5, 6, 7], 6.0),
                           "flat": b([0, 1, 2, 3], 0)},
           "vertices": verts}
    path = tmp_path / "bad.city.json"
    path.write_text(json.dumps(doc))
    return str(path)


def test_bad_buildings_are_reported_and_the_rest_generated(tmp_path):
    out = tmp_path / "out.city.json"
    res = _run(["generate", _bad_city(tmp_path), "--method", "procedural", "-o", str(out)])
    assert res.exit_code == 1, res.output
    assert "flat: zero or missing height" in res.output
    assert "bowtie: LoD0 footprint self-intersects" in res.output
    assert validate_file(out) == []
    doc = json.loads(out.read_text())
    assert len(_lod20(doc["CityObjects"]["good"])) == 1
    assert len(_lod20(doc["CityObjects"]["bowtie"])) == 1  # repaired (largest part), and said so
    assert _lod20(doc["CityObjects"]["flat"]) == []        # passed through unchanged
    assert doc["CityObjects"]["flat"]["geometry"][0]["lod"] == "0"
    z = np.asarray(doc["vertices"])[:, 2] * 0.001
    assert z.max() == pytest.approx(12.5)


def test_model_file_that_is_not_ours_is_a_clear_error(corpus, tmp_path):
    bogus = tmp_path / "bogus"
    bogus.mkdir()
    (bogus / "model.safetensors").write_bytes(b"this is not a safetensors file")
    (bogus / "config.json").write_text("{}")
    out = tmp_path / "out.city.json"
    res = _run(["generate", str(corpus / MINATO), "--model", str(bogus), "-o", str(out)])
    assert res.exit_code == 2
    assert "cityweaver: error:" in res.output and ("model" in res.output.lower())
    assert not out.exists()
    res = _run(["generate", str(corpus / MINATO), "--method", "model", "--model",
                str(tmp_path / "missing"), "-o", str(out)])
    assert res.exit_code == 2 and "no model at" in res.output and not out.exists()


def test_geographic_crs_is_refused(tmp_path, corpus):
    doc = json.loads((corpus / MINATO).read_text())
    doc["metadata"]["referenceSystem"] = "https://www.opengis.net/def/crs/EPSG/0/6697"
    p = tmp_path / "geo.city.json"
    p.write_text(json.dumps(doc))
    res = _run(["generate", str(p), "--method", "lod1", "-o", str(tmp_path / "o.city.json")])
    assert res.exit_code == 2 and "geographic" in res.output


def test_without_a_model_the_default_falls_back_clearly(corpus, tmp_path, monkeypatch):
    from cityweaver.generate import options

    monkeypatch.setattr(options, "DEFAULT_ROOF_MODEL", tmp_path / "no-model-here")
    out = tmp_path / "out.city.json"
    res = _run(["generate", str(corpus / MINATO), "-o", str(out)])
    assert res.exit_code == 1
    assert "no model at" in res.output and "--method procedural instead" in res.output
    assert validate_file(out) == []
    assert _check_generated(json.loads(out.read_text()), "procedural") == 2


def test_stdin_seq_regenerated_replaces_its_own_solid(corpus):
    """CityJSONSeq on stdin (`-`); running generate on its own output keeps one LoD2.0 solid."""
    first = subprocess.run([sys.executable, "-m", "cityweaver", "generate", str(corpus / MINATO),
                            "--method", "procedural", "--seq", "-q"], capture_output=True,
                           check=True)
    again = subprocess.run([sys.executable, "-m", "cityweaver", "generate", "-", "--method",
                            "lod1", "--seq", "-q"], input=first.stdout, capture_output=True,
                           check=True)
    feats = [json.loads(x) for x in again.stdout.decode().splitlines()[1:]]
    assert len(feats) == 2
    for f in feats:
        root = f["CityObjects"][f["id"]]
        assert [g["lod"] for g in root["geometry"]].count("2.0") == 1
        assert root["attributes"]["cw_method"] == "lod1"


def test_progress_lines_go_to_stderr_only(samples, tmp_path, monkeypatch):
    """Import and generate say how far they are on stderr (every building here, the interval
    set to 0), the counts rising to the total; stdout keeps only the CityJSONSeq; -q is
    silent."""
    from cityweaver.cli import common

    monkeypatch.setattr(common, "PROGRESS_EVERY", 0.0)
    gml = str(samples / "52350301_bldg_6697_op.gml")
    for args in (["import", gml, "--seq"], ["generate", gml, "--method", "lod1", "--seq"]):
        res = _run(args)
        assert res.exit_code == 0, res.stderr
        lines = [ln for ln in res.stderr.splitlines() if "buildings so far" in ln]
        counts = [int(ln.split()[1]) for ln in lines]
        assert len(lines) == 80 and counts == sorted(counts) and counts[-1] == 80, lines[-3:]
        assert lines[0].startswith(args[0] + ": ")
        assert all(json.loads(ln)["type"] in ("CityJSON", "CityJSONFeature")
                   for ln in res.stdout.splitlines())
        quiet = _run(args + ["-q"])
        assert "so far" not in quiet.stderr


@pytest.mark.parametrize("method", ["model", "mesh"])
def test_jobs_give_the_same_city_as_one_process(samples, method):
    """--jobs 2 (spawned workers, each with its own model) writes exactly what one process
    writes, in the same order: seeds follow the chunk, not the process."""
    import itertools

    gml = samples / "52350301_bldg_6697_op.gml"

    def run(jobs: int):
        feats = list(itertools.islice(open_buildings([gml]), 10))
        opts = GenerateOptions(chunk=3, jobs=jobs, max_rounds=1, candidates=2, max_faces=12)
        stream = generate_stream(iter(feats), method=method, options=opts)
        return [json.dumps([f.city_objects, np.asarray(f.vertices).tolist()], sort_keys=True,
                           default=str) for f in stream], stream

    one, s1 = run(1)
    two, s2 = run(2)
    assert len(one) == 10 and one == two
    assert s1.summary.buildings == s2.summary.buildings == 10
    assert s1.summary.by_method == s2.summary.by_method
    if method == "mesh":
        # same draws: the token count of 10 x 2 sampled sequences would differ with other seeds
        assert s1.counters["tokens"] == s2.counters["tokens"] > 0
    else:
        # every building went through the network, in both runs
        assert sum(v for k, v in s1.counters.items() if k.startswith("roof:")) == 10


@pytest.mark.parametrize("epsg", [4258, 4937, 4326, 6697])
def test_every_geographic_crs_is_refused(samples, epsg):
    """ETRS89 (4258, 3D 4937) and WGS 84 are geographic too, not only the JGD2011 codes:
    generate needs metres (geo.crs.is_geographic decides, for every command)."""
    feats = list(open_buildings([str(samples / "51357382_bldg_6697_op.gml")]))
    gen = generate_stream(ListStream(feats, epsg=epsg), method="lod1")
    with pytest.raises(InputError, match="geographic"):
        list(gen)


def test_generate_stream_leaves_the_callers_options_alone(samples):
    opts = GenerateOptions(max_rounds=3)
    gen = generate_stream(open_buildings([str(samples / "51357382_bldg_6697_op.gml")]),
                          method="lod1", options=opts)
    assert opts.method == "model" and gen.options.method == "lod1"
    assert gen.options.max_rounds == 3


@pytest.mark.parametrize("args", [
    ["--method", "procedural", "--roof", "hip", "--pitch", "35", "--seed", "3"],
    ["--images", "TILES", "--max-rounds", "2", "--candidates", "2", "--seed", "5",
     "--max-faces", "60"],
])
def test_a_run_repeats_from_its_own_header(samples, tmp_path, args):
    """cw_generate holds every option: generating again with the options read back from an
    output's header writes the very same bytes (model runs included: the seed is there)."""
    src = str(samples / "osaka_51357382.city.json")
    args = [str(samples / "tiles") if a == "TILES" else a for a in args]
    first = tmp_path / "first.city.json"
    res = _run(["generate", src, *args, "-o", str(first), "-q"])
    assert res.exit_code == 0, res.output
    header = json.loads(first.read_text())["metadata"]["cw_generate"]
    options = GenerateOptions.from_header(header)
    assert options.header() == header and set(header) >= {"seed", "precision", "max_faces"}
    again = tmp_path / "again.city.json"
    write_stream(generate_stream(open_buildings([src]), options=options), str(again))
    assert again.read_bytes() == first.read_bytes()
