"""`cityweaver evaluate` on real buildings: ground truth against itself and against LoD1.

The LoD1 baselines are built here from each real building's footprint and maximum height, so
the expected behaviour is known: zero distance to itself, and a distance to its LoD1 extrusion
that grows with how much roof the extrusion flattens away.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image
from scipy.stats import spearmanr

from cityweaver.cli import main
from cityweaver.geo.areas import area_name
from cityweaver.geometry import footprint, mesh_from_feature
from cityweaver.geometry.extrude import prism_feature
from cityweaver.io.cityjson import write_stream
from cityweaver.io.cityjson.schema import validate_file
from cityweaver.io.features import Feature, ListStream
from cityweaver.io.inputs import open_buildings

DELFSHAVEN = "cityjson/rotterdam/3-20-DELFSHAVEN.city.json"
OSAKA = "plateau/27100_osaka-shi/52350302_bldg_6697_op.gml"
SAMPLES = "256"  # per surface; enough for these checks, keeps the tests fast


def read(path: Path, every: int = 1) -> tuple[list[Feature], int | None]:
    stream = open_buildings([path])
    feats = [f for i, f in enumerate(stream) if i % every == 0]
    return feats, stream.epsg


def write(features: list[Feature], epsg: int | None, path: Path) -> Path:
    write_stream(ListStream(features, epsg=epsg), str(path))
    assert validate_file(path) == []
    return path


def lod1_of(features: list[Feature]) -> list[Feature]:
    """Each LoD2 building's footprint extruded from its lowest to its highest point."""
    out = []
    for f in features:
        mesh = mesh_from_feature(f, min_lod=2)
        if mesh is None:
            continue
        z = mesh.vertices[:, 2]
        out.append(prism_feature(f.id, footprint(mesh), float(z.min()), float(z.max())))
    return out


def run(*args: str) -> tuple[int, str, str]:
    res = CliRunner().invoke(main, ["evaluate", *args])
    if res.exception and not isinstance(res.exception, SystemExit):
        raise res.exception
    return res.exit_code, res.stdout, res.stderr


@pytest.fixture(scope="module")
def delfshaven(corpus: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Every 10th Delfshaven building as ground truth, and their LoD1 extrusions."""
    d = tmp_path_factory.mktemp("delfshaven")
    feats, epsg = read(corpus / DELFSHAVEN, every=10)
    gt = write(feats, epsg, d / "3-20-DELFSHAVEN.city.json")  # area name as the source
    lod1 = write(lod1_of(feats), epsg, d / "lod1.city.json")
    return {"dir": d, "gt": gt, "lod1": lod1, "features": feats, "epsg": epsg}


def report(path: Path) -> dict:
    data = json.loads(path.read_text(encoding="utf-8"))
    return {"summary": data["summary"], "rows": {r["id"]: r for r in data["buildings"]},
            "data": data}


def test_ground_truth_against_itself(delfshaven: dict) -> None:
    from cityweaver.quality import bmqi

    out = delfshaven["dir"] / "self.json"
    code, stdout, stderr = run(str(delfshaven["gt"]), str(delfshaven["gt"]), "--json", str(out),
                               "--samples", SAMPLES)
    assert code == 0, stderr
    r = report(out)
    rows = list(r["rows"].values())
    assert len(rows) == len(delfshaven["features"]) > 50
    assert all(row["status"] == "ok" for row in rows)
    assert max(row["rmse"] for row in rows) < 1e-6
    assert max(row["hausdorff"] for row in rows) < 1e-6
    assert max(abs(row["volume_diff"]) for row in rows) < 1e-6
    for f in delfshaven["features"][:10]:  # the ground truth's own BMQI, computed directly
        mesh = mesh_from_feature(f, min_lod=2)
        expected = bmqi.score(mesh, footprint(mesh)).bmqi
        assert r["rows"][f.id]["bmqi_generated"] == pytest.approx(expected)
        assert r["rows"][f.id]["bmqi_ground_truth"] == pytest.approx(expected)
    assert all(row["valid_generated"] == row["valid_ground_truth"] for row in rows)
    overall = r["summary"]["overall"]
    assert overall["rmse"]["mean"] < 1e-6
    assert overall["bmqi_generated"] == overall["bmqi_ground_truth"]
    assert "area" in stdout or stdout == ""  # the Markdown goes to --report or stdout only


def test_lod1_error_grows_with_roof_height(delfshaven: dict) -> None:
    out = delfshaven["dir"] / "lod1.json"
    md = delfshaven["dir"] / "lod1.md"
    code, _, stderr = run(str(delfshaven["lod1"]), str(delfshaven["gt"]), "--json", str(out),
                          "--report", str(md), "--samples", SAMPLES)
    assert code == 0, stderr
    rows = [r for r in report(out)["rows"].values() if r["status"] == "ok"]
    assert len(rows) > 50
    relief = np.array([r["roof_relief_ground_truth"] for r in rows])
    rmse = np.array([r["rmse"] for r in rows])
    assert rmse.min() >= 0 and np.mean(rmse > 0.01) > 0.8
    assert rmse[relief > 1].min() > 0.05
    assert spearmanr(relief, rmse)[0] > 0.4
    flat, steep = rmse[relief < 0.1], rmse[relief > 5]
    assert len(flat) > 5 and len(steep) > 5 and steep.mean() > 2 * flat.mean()
    text = md.read_text(encoding="utf-8")
    assert "| 3-20-DELFSHAVEN |" in text and "**overall**" in text and "RMSE (m)" in text


def test_plateau_lod1_by_mesh_code(corpus: Path, tmp_path: Path) -> None:
    """PLATEAU CityGML read directly as ground truth; the area is the file's mesh code."""
    gml = corpus / OSAKA
    feats, epsg = read(gml)
    lod1 = write(lod1_of(feats), epsg, tmp_path / "lod1.city.json")
    out = tmp_path / "r.json"
    code, _, stderr = run(str(lod1), str(gml), "--json", str(out), "--samples", SAMPLES)
    assert code == 0, stderr
    r = report(out)
    area = r["summary"]["52350302"]
    assert area_name(gml) == "52350302"
    n_lod2 = sum(mesh_from_feature(f, min_lod=2) is not None for f in feats)
    assert area["ground_truth"] == len(feats) and area["ground_truth_lod2"] == n_lod2
    assert area["pairs"] == n_lod2 > 50
    assert area["status"]["no_mesh_ground_truth"] == len(feats) - n_lod2
    rows = [x for x in r["rows"].values() if x["status"] == "ok"]
    assert spearmanr([x["roof_relief_ground_truth"] for x in rows],
                     [x["rmse"] for x in rows])[0] > 0.8


def test_missing_buildings_are_counted_and_plots_written(delfshaven: dict, tmp_path: Path
                                                         ) -> None:
    from cityweaver.evaluate.plots import SIZES

    lod1 = lod1_of(delfshaven["features"])
    extra = lod1[0]
    extra = Feature("not-in-truth", {"not-in-truth": extra.root}, extra.vertices)
    gen = write(lod1[3:] + [extra], delfshaven["epsg"], tmp_path / "gen.city.json")
    out, figs = tmp_path / "r.json", tmp_path / "figs"
    code, _, stderr = run(str(gen), str(delfshaven["gt"]), "--json", str(out), "--plots",
                          str(figs), "--samples", "64", "--method", "lod1 test")
    assert code == 0, stderr
    r = report(out)
    st = r["summary"]["overall"]["status"]
    assert st["missing_generated"] == 3 and st["missing_ground_truth"] == 1
    assert r["summary"]["overall"]["pairs"] == len(lod1) - 3
    assert r["data"]["method"] == "lod1 test"
    pngs = sorted(figs.glob("*.png"))
    names = {p.name for p in pngs}
    assert {"rmse-histogram.png", "renders-lod1_test.png",
            "map-lod1_test-3-20-DELFSHAVEN.png"} <= names
    for p in pngs:
        kind = "histogram" if "histogram" in p.name else p.name.split("-")[0]
        kind = {"renders": "renders", "map": "map"}.get(kind, kind)
        with Image.open(p) as im:
            assert im.size == SIZES[kind]
            colours = im.convert("RGB").getcolors(maxcolors=1 << 20)
            assert colours is not None and len(colours) > 20  # drawn, not a blank canvas


def test_bad_inputs_are_one_line_errors(delfshaven: dict, tmp_path: Path) -> None:
    code, _, err = run(str(tmp_path / "nope.city.json"), str(delfshaven["gt"]))
    assert code == 2 and err.startswith("cityweaver: error:") and err.count("\n") == 1
    bad = tmp_path / "bad.city.json"
    bad.write_text('{"type": "CityJSON", "version": "2.0", ', encoding="utf-8")
    code, _, err = run(str(bad), str(delfshaven["gt"]))
    assert code == 2 and "bad.city.json" in err
    other = write(delfshaven["features"][:2], 6677, tmp_path / "other_crs.city.json")
    code, _, err = run(str(other), str(delfshaven["gt"]))
    assert code == 2 and "EPSG:6677" in err


def test_import_generate_evaluate_pipeline(samples: Path, tmp_path: Path) -> None:
    """The user's path: import PLATEAU, generate LoD1 from it, evaluate against the import.

    generate keeps the input's LoD2 next to its lod "2.0" solid; evaluate must score the
    generated solid, not the copied ground truth (which would give RMSE 0).
    """
    truth, gen, out = tmp_path / "truth.city.json", tmp_path / "lod1.city.json", tmp_path / "r.json"
    runner = CliRunner()
    res = runner.invoke(main, ["import", str(samples / "52350301_bldg_6697_op.gml"),
                               "-o", str(truth)])
    assert res.exit_code == 0, res.stderr
    res = runner.invoke(main, ["generate", str(truth), "--method", "lod1", "-o", str(gen), "-q"])
    assert res.exit_code == 0, res.stderr
    code, _, stderr = run(str(gen), str(truth), "--json", str(out), "--samples", "128")
    assert code == 0, stderr
    r = report(out)
    overall = r["summary"]["overall"]
    assert overall["pairs"] == overall["ground_truth_lod2"] == 80
    rmse = np.array([x["rmse"] for x in r["rows"].values()])
    assert np.mean(rmse > 1e-3) > 0.5 and overall["rmse"]["mean"] > 0.05
    assert r["data"]["method"] == "lod1"  # from the generated buildings' cw_method


def test_roof_types_are_reported_against_nrw_roof_type_codes(corpus, tmp_path):
    """evaluate's roof columns: the ground truth against itself agrees on flat/pitched and on
    every typed roof; the procedural baseline, which writes hips and gables on small flat
    buildings, does not; RMSE is split by the ground truth's roof."""
    from cityweaver.evaluate.matching import evaluate_features, load_references
    from cityweaver.evaluate.report import markdown_report
    from cityweaver.io.inputs import open_buildings

    truth = corpus / "citygml-de" / "nrw" / "LoD2_32_280_5657_1_NW.gml"
    refs, _ = load_references([truth])
    out = tmp_path / "proc.city.json"
    res = CliRunner().invoke(main, ["generate", str(truth), "--method", "procedural",
                                    "--replace-lods", "-o", str(out), "-q"])
    assert res.exit_code == 0
    ev = evaluate_features([("a", f) for f in open_buildings([out])], refs, "procedural")
    roofs = ev.summary()["overall"]["roofs"]
    assert roofs["typed_pairs"] > 50
    assert 0.2 < roofs["flat_pitched_agreement"] < 0.95
    assert set(roofs["rmse_by_ground_truth"]) == {"flat", "pitched"}
    assert sum(roofs["written"].values()) == ev.summary()["overall"]["pairs"]
    assert "## Roofs" in markdown_report(ev)
    # the ground truth itself: its flat/pitched is its own, so agreement is complete
    self_ev = evaluate_features([("a", f) for f in open_buildings([truth])], refs, "truth")
    assert self_ev.summary()["overall"]["roofs"]["flat_pitched_agreement"] == 1.0
