"""bench/experiment.py end to end on a small real area: table, reports, figures."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

from PIL import Image

ROOT = Path(__file__).resolve().parent.parent


def load_experiment():
    spec = importlib.util.spec_from_file_location("experiment", ROOT / "bench" / "experiment.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["experiment"] = mod  # dataclasses resolve annotations through sys.modules
    spec.loader.exec_module(mod)
    return mod


def test_experiment_on_a_3dbag_tile(corpus: Path, tmp_path: Path) -> None:
    from cityweaver.evaluate.plots import SIZES
    from cityweaver.io.cityjson.schema import validate_file

    exp = load_experiment()
    area = corpus / "cityjson" / "3dbag" / "tile_901_trimmed.jsonl"
    code = exp.main(["-o", str(tmp_path), "--areas", str(area), "--max-buildings", "8",
                     "--methods", "model,procedural,lod1", "--samples", "64", "--no-render"])
    assert code == 0
    text = (tmp_path / "experiment.md").read_text(encoding="utf-8")
    assert "| model | all | – | not available |" in text  # no tiles: never faked
    assert "| procedural | tile_901_trimmed | 8 / 8 |" in text
    assert "| lod1 | **overall** | 8 / 8 |" in text
    assert "paper's method | 0.22 / 0.25 / 0.23" in text
    assert "| (ground truth itself) | 8 | 0 |" in text and "## Per area" in text
    data = json.loads((tmp_path / "experiment.json").read_text(encoding="utf-8"))
    assert isinstance(data["methods"]["model"], str)
    lod1 = data["methods"]["lod1"]["summary"]["overall"]
    proc = data["methods"]["procedural"]["summary"]["overall"]
    assert lod1["pairs"] == proc["pairs"] == 8
    assert lod1["rmse"]["mean"] > 0 and proc["rmse"]["mean"] > 0
    # the stripped input and the ground truth are valid CityJSON, and the input has no LoD2
    # (its LoD0 and LoD1 stay, as a PLATEAU user's LoD1 everywhere does)
    stripped = tmp_path / "input" / "tile_901_trimmed.city.json"
    for p in (stripped, tmp_path / "truth" / "tile_901_trimmed.city.json"):
        assert validate_file(p) == []
    lods = {g["lod"] for o in json.loads(stripped.read_text())["CityObjects"].values()
            for g in o.get("geometry", [])}
    assert "0" in lods and all(float(lod) < 2 for lod in lods)
    figures = sorted((tmp_path / "figures").glob("*.png"))
    assert {f.name for f in figures} == {"rmse-histogram.png", "renders-procedural.png",
                                         "map-procedural-tile_901_trimmed.png"}
    for f in figures:
        kind = {"rmse": "histogram", "renders": "renders", "map": "map"}[f.name.split("-")[0]]
        with Image.open(f) as im:
            assert im.size == SIZES[kind]
            assert len(im.convert("RGB").getcolors(maxcolors=1 << 20) or []) > 20


def test_held_out_areas_come_from_the_dataset_split(samples: Path, tmp_path: Path) -> None:
    from cityweaver.data.build import BuildOptions, build_dataset

    exp = load_experiment()
    files = [samples / "51357382_bldg_6697_op.gml", samples / "52397519_bldg_6697_op.gml"]
    manifest = build_dataset(files, tmp_path / "ds", BuildOptions(split=0.5, progress=False))
    val = {e["file"] for e in manifest["sources"] if e["split"] == "val" and e["samples"]}
    assert len(val) == 1
    args = exp.parse_args(["--dataset", str(tmp_path / "ds")])
    chosen, how = exp.held_out(args)
    assert [str(Path(c).resolve()) for c in chosen] == [str(Path(v).resolve()) for v in val]
    assert "validation areas of" in how


def test_pieces_round_robin_and_partial_rows(corpus: Path, tmp_path: Path) -> None:
    """Areas are split into pieces of --chunk buildings, taken round-robin; a method that
    lacks some pieces (here: one piece's input made unreadable; out of time works the same)
    is measured on the rest and says 'k of n', and a zero budget starts nothing."""
    exp = load_experiment()
    files = [corpus / "cityjson" / "3dbag" / "tile_901_trimmed.jsonl",
             corpus / "cityjson" / "denhaag" / "denhaag_random_5.city.jsonl"]
    areas = [exp.prepare_area(str(f), tmp_path, 5, chunk=2) for f in files]
    assert [len(a.pieces) for a in areas] == [3, 3]
    order = exp.round_robin(areas)
    assert [(p.area, p.index) for p in order] == [(a.name, k) for k in range(3) for a in areas]
    for a in areas:
        assert [p.buildings for p in a.pieces] == [2, 2, 1]
    broken = areas[1].pieces[2]
    whole = broken.input.read_text()
    broken.input.write_text("not json")
    run = exp.run_method("procedural", areas, {"method": "procedural"}, 64, tmp_path, 600.0)
    assert run.coverage() == "9 of 10" and run.coverage(areas[0].name) == "all"
    assert run.coverage(areas[1].name) == "4 of 5"
    assert any("generate exited 2" in p for p in run.problems)
    s = run.evaluation.summary()["overall"]
    assert s["pairs"] == 9 and s["ground_truth_lod2"] == 10
    assert s["status"]["missing_generated"] == 1
    table = exp.overall_table({"procedural": run})
    assert table.splitlines()[2].startswith("| procedural | 9 / 10 |")
    assert table.splitlines()[2].endswith("| 9 of 10 |")
    # the complete baseline measured on the partial row's 9 buildings gives that row's figures
    broken.input.write_text(whole)
    full = exp.run_method("procedural", areas, {"method": "procedural"}, 64, tmp_path, 600.0)
    assert full.coverage() == "all"
    part_rmse = exp.cell(run.evaluation.summary()["overall"]["rmse"])
    assert exp.baseline_on_same(run, full) == part_rmse
    assert exp.cell(full.evaluation.summary()["overall"]["rmse"]) != part_rmse
    late = exp.run_method("procedural", areas, {"method": "procedural"}, 64, tmp_path, 0.0)
    assert late.evaluation == "0 of 10 buildings generated within the 0 s time budget"
    assert late.coverage() == "0 of 10"
