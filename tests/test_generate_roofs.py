"""``generate --method model``: the roof model on real buildings, and the two defects of #16."""

from __future__ import annotations

import json

import numpy as np
from click.testing import CliRunner

from cityweaver.cli import main
from cityweaver.generate import DEFAULT_ROOF_MODEL
from cityweaver.geometry import mesh_from_feature
from cityweaver.geometry.roof_primitives import KINDS
from cityweaver.io.cityjson.schema import validate_file
from cityweaver.io.inputs import open_buildings
from cityweaver.quality.validate import validate_feature

SAMPLE = "osaka_51357382.city.json"


def _run(args):
    return CliRunner().invoke(main, args, catch_exceptions=False)


def test_the_readme_main_job(samples, tmp_path):
    """The README's second command: every sample building gets a closed, valid LoD2.0 solid
    from the shipped roof model, with its roof type and the model's hash in the output."""
    out = tmp_path / "out.city.json"
    res = _run(["generate", str(samples / SAMPLE), "--images", str(samples / "tiles"),
                "-o", str(out)])
    assert res.exit_code == 0, res.output
    assert validate_file(out) == []
    doc = json.loads(out.read_text())
    assert doc["metadata"]["cw_model"]["name"] == DEFAULT_ROOF_MODEL.name
    for oid, obj in doc["CityObjects"].items():
        a = obj["attributes"]
        assert a["cw_method"] == "model" and a["cw_errors"] == [] and a["cw_bmqi"] >= 0.9, oid
        assert a["cw_roof_type"] in KINDS
        assert any(g["lod"] == "2.0" and g["type"] == "Solid" for g in obj["geometry"])
    for feature in open_buildings([out]):
        assert validate_feature(feature).errors == []
    assert "roofs written:" in res.output


def test_walls_stand_exactly_on_the_cleaned_footprint(samples, tmp_path):
    """Roofs first: the generated floor is the footprint (as the LoD1 baseline cleans it)."""
    from cityweaver.geometry.footprint import clean_footprint, footprint
    from cityweaver.geometry.targets import building_input

    out = tmp_path / "out.city.json"
    assert _run(["generate", str(samples / SAMPLE), "--images", str(samples / "tiles"),
                 "--replace-lods", "-o", str(out)]).exit_code == 0
    inputs = {f.id: f for f in open_buildings([samples / SAMPLE])}
    for f in open_buildings([out]):
        fp = clean_footprint(building_input(inputs[f.id], f.id).usable()[0])
        gen = footprint(mesh_from_feature(f, min_lod=2))
        assert gen.symmetric_difference(fp).area < 1e-3 * fp.length


def _with_a_bad_building(samples, tmp_path) -> str:
    """The sample plus a building whose footprint is a 3 cm sliver: no solid can stand on it."""
    doc = json.loads((samples / SAMPLE).read_text())
    scale = doc["transform"]["scale"]
    base = len(doc["vertices"])
    x0, y0, z0 = doc["vertices"][0]
    doc["vertices"] += [[x0, y0, z0], [x0 + 10000, y0, z0], [x0 + 10000, y0 + 30, z0],
                        [x0, y0 + 30, z0]]
    assert scale[0] == 0.001
    doc["CityObjects"]["sliver"] = {
        "type": "Building", "attributes": {"measuredHeight": 5.0},
        "geometry": [{"type": "MultiSurface", "lod": "0",
                      "boundaries": [[[base, base + 1, base + 2, base + 3]]]},
                     {"type": "Solid", "lod": "2", "boundaries": [[[[base, base + 3, base + 2,
                                                                     base + 1]]]]}]}
    p = tmp_path / "with_sliver.city.json"
    p.write_text(json.dumps(doc))
    return str(p)


def test_a_building_that_cannot_be_generated_loses_its_input_lod2(samples, tmp_path):
    """Defect 2 of #16: it is written without its LoD2 (even without --replace-lods), with
    cw_method "failed" and the reason, counted as failed (exit 1); the others are generated."""
    out = tmp_path / "out.city.json"
    res = _run(["generate", _with_a_bad_building(samples, tmp_path), "--images",
                str(samples / "tiles"), "-o", str(out)])
    assert res.exit_code == 1
    assert validate_file(out) == []
    doc = json.loads(out.read_text())
    bad = doc["CityObjects"]["sliver"]
    assert bad["attributes"]["cw_method"] == "failed" and bad["attributes"]["cw_failure"]
    assert all(g["lod"] not in ("2", "2.0") for g in bad.get("geometry", []))
    others = [o for k, o in doc["CityObjects"].items() if k != "sliver"]
    assert all(o["attributes"]["cw_method"] == "model" for o in others)
    assert "1 failed" in res.output


def test_one_bad_footprint_does_not_stop_the_mesh_models_chunk(samples, tmp_path):
    """Defect 1 of #16: the sliver used to raise inside the sampling round and send every
    building of its chunk to the procedural fallback; now the others are still sampled."""
    out = tmp_path / "out.city.json"
    res = _run(["generate", _with_a_bad_building(samples, tmp_path), "--method", "mesh",
                "--images", str(samples / "tiles"), "--max-rounds", "2", "-o", str(out)])
    assert res.exit_code == 1, res.output
    assert "sampling failed" not in res.output
    doc = json.loads(out.read_text())
    methods = [o["attributes"]["cw_method"] for k, o in doc["CityObjects"].items()
               if k != "sliver"]
    assert "mesh" in methods  # the shipped mesh model writes these sample buildings itself
    assert doc["CityObjects"]["sliver"]["attributes"]["cw_method"] == "failed"


def test_no_image_still_generates_and_says_so(samples, tmp_path):
    out = tmp_path / "out.city.json"
    res = _run(["generate", str(samples / SAMPLE), "-o", str(out)])
    assert res.exit_code == 0 and "no-image input" in res.output
    doc = json.loads(out.read_text())
    assert all(o["attributes"]["cw_errors"] == [] for o in doc["CityObjects"].values())


def test_roof_model_on_a_real_nrw_tile_beats_lod1_on_pitched_roofs(corpus, tmp_path):
    """A held-out NRW tile, stripped of LoD2 (its measuredHeight kept), rendered in a train
    style: the roof model's pitched roofs are closer to the truth than LoD1 boxes, its flat
    roofs no worse than LoD1 by more than 2 cm, and every solid is valid."""
    from cityweaver.evaluate.matching import evaluate_features, load_references
    from cityweaver.geometry.strip import strip_lod2
    from cityweaver.imagery.render import render_ortho
    from cityweaver.io.cityjson import write_stream
    from cityweaver.io.features import ListStream

    truth = corpus / "citygml-de" / "nrw" / "LoD2_32_328_5722_1_NW.gml"  # a validation area
    stream = open_buildings([truth])
    stripped = [s for s in (strip_lod2(f) for f in stream) if s is not None]
    inp = tmp_path / "in.city.json"
    write_stream(ListStream(stripped, epsg=stream.epsg), str(inp))
    render_ortho([truth], tmp_path / "tiles", style="train", seed=1)
    refs, _ = load_references([truth])
    rmse = {}
    for method in ("model", "lod1"):
        out = tmp_path / f"{method}.city.json"
        res = _run(["generate", str(inp), "--method", method, "--images",
                    str(tmp_path / "tiles"), "-o", str(out), "-q"])
        assert res.exit_code == 0
        ev = evaluate_features([("a", f) for f in open_buildings([out])], refs, method)
        rows = ev.pairs()
        assert all(r["valid_generated"] for r in rows)
        rmse[method] = {p: np.mean([r["rmse"] for r in rows if r["pitched_ground_truth"] == p])
                        for p in (False, True)}
    assert rmse["model"][True] < 0.6 * rmse["lod1"][True]
    assert rmse["model"][False] <= rmse["lod1"][False] + 0.02


def _model_with_choice(tmp_path, choice) -> str:
    """A copy of the shipped roof model whose config.json sets ``choice``."""
    import shutil

    folder = tmp_path / "model"
    shutil.copytree(DEFAULT_ROOF_MODEL, folder)
    cfg = json.loads((folder / "config.json").read_text())
    cfg["choice"] = choice
    (folder / "config.json").write_text(json.dumps(cfg))
    return str(folder)


def test_the_models_choice_decides_flat_against_pitched(samples, tmp_path):
    """config.json's ``choice.flat_above`` hands the flat/pitched call to the kind head: at 0
    every roof is flat (p(flat) > 0 here); at 1 a roof is flat only where no pitched structure
    fits the footprint at all, so no more are flat than by default (a real Osaka mesh, no
    image). The choice is recorded in the output's cw_model, and every solid stays valid."""
    flat = {}
    for flat_above in (None, 0.0, 1.0):
        out = tmp_path / f"out{flat_above}.city.json"
        choice = {} if flat_above is None else {"flat_above": flat_above}
        model = _model_with_choice(tmp_path / str(flat_above), choice)
        res = _run(["generate", str(samples / "52350301_bldg_6697_op.gml"), "--model", model,
                    "-o", str(out)])
        assert res.exit_code == 0, res.output
        doc = json.loads(out.read_text())
        assert doc["metadata"]["cw_model"]["choice"] == {"likelihood_weight": 0.1, **choice}
        kinds = [a["cw_roof_type"] for o in doc["CityObjects"].values()
                 if (a := o["attributes"]).get("cw_method") == "model"]
        assert len(kinds) > 50
        flat[flat_above] = kinds.count("flat")
        for feature in open_buildings([out]):
            assert validate_feature(feature).errors == []
    assert flat[1.0] <= flat[None] < flat[0.0] == len(kinds)


def test_a_bad_choice_in_the_model_config_is_a_one_line_error(samples, tmp_path):
    model = _model_with_choice(tmp_path, {"flat_above": 1.5})
    res = _run(["generate", str(samples / SAMPLE), "--method", "model", "--model", model,
                "-o", str(tmp_path / "out.city.json")])
    assert res.exit_code == 2
    assert "choice.flat_above 1.5 is not in [0, 1]" in res.output
    assert not (tmp_path / "out.city.json").exists()


def test_the_inputs_roof_type_attribute_is_weighed_with_the_image(corpus, tmp_path):
    """A held-out NRW tile, stripped of LoD2, its AdV roofType codes kept, and no image (where
    the image cannot tell): with the shipped model's attribute prior the flat/pitched call
    agrees with the ground truth on at least 95 % of the buildings and more often than with
    --ignore-attributes; every building coded 3100 (gable) gets a pitched roof, every one
    coded 1000 (flat) a flat one; each output records what was used, and stays valid."""
    from cityweaver.evaluate.matching import evaluate_features, load_references
    from cityweaver.geometry.strip import strip_lod2
    from cityweaver.io.cityjson import write_stream
    from cityweaver.io.features import ListStream

    truth = corpus / "citygml-de" / "nrw" / "LoD2_32_368_5641_1_NW.gml"  # a validation area
    stream = open_buildings([truth])
    stripped = [s for s in (strip_lod2(f) for f in stream) if s is not None]
    inp = tmp_path / "in.city.json"
    write_stream(ListStream(stripped, epsg=stream.epsg), str(inp))
    refs, _ = load_references([truth])
    agreement, pitched_gables = {}, {}
    for flag, used in (([], ["roofType"]), (["--ignore-attributes"], "ignored")):
        out = tmp_path / f"out{len(flag)}.city.json"
        res = _run(["generate", str(inp), "--method", "model", "-o", str(out), *flag])
        assert res.exit_code == 0, res.output
        doc = json.loads(out.read_text())
        assert doc["metadata"]["cw_model"]["choice"]["attributes"] == used
        assert doc["metadata"]["cw_generate"]["use_attributes"] == (not flag)
        code = {oid: str(o["attributes"].get("roofType")) for oid, o in
                doc["CityObjects"].items() if o["attributes"].get("cw_method") == "model"}
        kind = {oid: doc["CityObjects"][oid]["attributes"]["cw_roof_type"] for oid in code}
        assert list(code.values()).count("3100") >= 20
        pitched_gables[used if flag else "used"] = [kind[o] != "flat" for o in code
                                                    if code[o] == "3100"]
        if not flag:
            assert all(kind[o] == "flat" for o in code if code[o] == "1000")
        rows = evaluate_features([("a", f) for f in open_buildings([out])], refs, "m").pairs()
        assert all(r["valid_generated"] for r in rows)
        agreement[bool(flag)] = np.mean([r["pitched_generated"] == r["pitched_ground_truth"]
                                         for r in rows])
    assert all(pitched_gables["used"])
    assert agreement[False] >= 0.95 and agreement[False] > agreement[True]


def test_l_shaped_plans_get_two_wing_roofs_that_validate(corpus, tmp_path):
    """Real Matsumoto buildings (a training mesh), stripped of LoD2, no image: where the
    ranking keeps a two-wing roof (footprints with a concave corner) it is written as such
    (``cw_roof_structure``, counted in the summary), and each of them is a valid solid by
    ``cityweaver validate``'s checks; every model-made building says its structure."""
    from itertools import islice

    from cityweaver.geometry.strip import strip_lod2
    from cityweaver.io.cityjson import write_stream
    from cityweaver.io.features import ListStream

    stream = open_buildings([corpus / "plateau/20202_matsumoto-shi/54372786_bldg_6697_op.zip"])
    stripped = [s for s in (strip_lod2(f) for f in islice(stream, 200)) if s is not None]
    inp, out = tmp_path / "in.city.json", tmp_path / "out.city.json"
    write_stream(ListStream(stripped, epsg=stream.epsg), str(inp))
    res = CliRunner().invoke(main, ["generate", str(inp), "-o", str(out)],
                             catch_exceptions=False)
    doc = json.loads(out.read_text())
    made = {oid: o for oid, o in doc["CityObjects"].items()
            if o["attributes"].get("cw_method") == "model"}
    structures = [o["attributes"]["cw_roof_structure"] for o in made.values()]
    assert set(structures) <= {"one shape", "main on base", "two wings"}
    wings = {oid for oid, o in made.items()
             if o["attributes"]["cw_roof_structure"] == "two wings"}
    assert len(wings) >= 3
    assert f"({len(wings)} of them two wings)" in res.output
    checked = 0
    for feature in open_buildings([out]):
        if feature.id in wings:
            report = validate_feature(feature)
            assert report is not None and report.validity, (feature.id, report.codes)
            checked += 1
    assert checked == len(wings)
