"""Calibrate the roof model's flat/pitched call (``choice.flat_above`` in its config.json) on
areas it was trained on, never on held-out ones.

    python bench/experiment.py --areas TRAINING_FILES... --methods lod1 --gsd 0.3 \\
        --max-buildings 100000 --chunk 300 -o CAL
    python bench/roof_choice.py CAL [--model DIR] [--write]

``CAL`` is a ``bench/experiment.py`` output on training areas: its stripped inputs
(``input/``), its train-style tiles (``tiles-train/``) and one evaluation report
(``reports/*.json``, whose per-building ``pitched_ground_truth`` is ``cityweaver evaluate``'s
definition: over 30 % of the roof area tilts more than 5°). Every area must be a training
area of the model's dataset (its ``dataset_manifest.json``): the bench refuses held-out ones.

For every building the model gets the same inputs as in ``cityweaver generate`` (its
roof-type attributes weighed in as the model's ``choice.attributes`` says); the bench records
p(flat) of its kind head and whether any pitched structure fits the footprint at all.
It then prints the flat/pitched agreement with the ground truth of

- the rank rule (RMSE to the predicted heights + 0.1 × -log p, no gate: the class of the best
  ranked fit, before the validator),
- the kind head gated at each threshold (pitched where p(flat) <= t and a pitched structure
  fits),

overall and per area, and the threshold chosen: the largest one within 0.2 points of the best
agreement (a higher threshold calls fewer roofs pitched). ``--write`` stores it in the
model's config.json as ``choice.flat_above``. Nothing is asserted; this prints measurements.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import defaultdict
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

from cityweaver.generate import DEFAULT_ROOF_MODEL
from cityweaver.generate.methods import create
from cityweaver.generate.options import GenerateOptions
from cityweaver.generate.roofs import RoofMethod, rank
from cityweaver.geo.areas import area_of
from cityweaver.geometry.targets import building_input, generation_targets
from cityweaver.io.inputs import open_buildings
from cityweaver.model.checkpoint import write_json

THRESHOLDS = (0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5, 0.6)
TOLERANCE = 0.002  # agreement within this of the best counts as as good


def held_out_areas(model: Path, sources: list[str]) -> list[str]:
    """The sources whose area the model's dataset did not train on."""
    manifest = json.loads((model / "dataset_manifest.json").read_text())
    split = manifest["split"]["areas"]
    return [s for s in sources if split.get(area_of(s)) != "train"]


def building_rows(cal: Path, method: RoofMethod) -> list[dict[str, Any]]:
    """Per evaluated building: area, ground truth pitched, p(flat), whether a pitched
    structure fits, and whether the rank rule (no gate) calls it pitched."""
    report = json.loads(next(iter(sorted((cal / "reports").glob("*.json")))).read_text())
    truth = {b["id"]: b for b in report["buildings"] if b.get("status") == "ok"}
    ungated = replace(method.choice, flat_above=None)  # its attribute prior kept, no gate
    rows = []
    for path in sorted((cal / "input").glob("*.city.json")):
        stream = open_buildings([path])
        for feature in stream:
            ids = [oid for oid in generation_targets(feature) if oid in truth]
            inputs = [building_input(feature, oid) for oid in ids]
            for oid, b, got in zip(ids, inputs, method.predictions(inputs, stream.epsg),
                                   strict=True):
                if not isinstance(got, tuple):
                    continue
                fp, inp, pred = got
                fits = method.fits(b, fp, inp, pred, ungated)
                if not fits:
                    continue
                best = min(fits, key=lambda f: rank(f, pred, ungated))
                rows.append({"area": truth[oid]["area"],
                             "pitched": bool(truth[oid]["pitched_ground_truth"]),
                             "p_flat": float(pred["kind"][0]),
                             "pitched_fits": any(f.kind != "flat" and math.isfinite(f.rmse)
                                                 for f in fits),
                             "rank_rule": best.kind != "flat"})
    return rows


def gate(threshold: float) -> Any:
    """The kind head's call at ``threshold``: pitched where p(flat) <= it and a pitched
    structure fits (what ``choice.flat_above`` does in generation)."""
    return lambda r: r["p_flat"] <= threshold and r["pitched_fits"]


def agreement(rows: list[dict[str, Any]], call: Any) -> float:
    return sum(call(r) == r["pitched"] for r in rows) / len(rows) if rows else math.nan


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cal", type=Path, help="bench/experiment.py output on training areas")
    ap.add_argument("--model", type=Path, default=DEFAULT_ROOF_MODEL)
    ap.add_argument("--write", action="store_true",
                    help="store the chosen threshold in the model's config.json")
    args = ap.parse_args()
    torch.set_num_threads(1)
    sources = [a["source"] for a in json.loads((args.cal / "experiment.json").read_text())
               ["areas"]]
    bad = held_out_areas(args.model, sources)
    if bad:
        sys.exit(f"roof_choice: not training areas of {args.model}: {', '.join(bad)}")
    method = create(GenerateOptions(method="model", model=str(args.model),
                                    images=str(args.cal / "tiles-train"), threads=1))
    assert isinstance(method, RoofMethod)
    rows = building_rows(args.cal, method)
    areas: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        areas[r["area"]].append(r)
    rules = {"rank rule": lambda r: r["rank_rule"]}
    rules.update({f"head, flat above {t:g}": gate(t) for t in THRESHOLDS})
    names = sorted(areas)
    print(f"{len(rows)} buildings of {len(names)} training areas; flat/pitched agreement")
    print("| rule | all | " + " | ".join(names) + " |")
    print("|---|---:|" + "---:|" * len(names))
    figures = {}
    for name, call in rules.items():
        figures[name] = agreement(rows, call)
        cells = " | ".join(f"{agreement(areas[a], call):.1%}" for a in names)
        print(f"| {name} | {figures[name]:.1%} | {cells} |")
    best = max(v for k, v in figures.items() if k != "rank rule")
    chosen = max(t for t in THRESHOLDS
                 if figures[f"head, flat above {t:g}"] >= best - TOLERANCE)
    print(f"chosen: flat above {chosen:g} ({figures[f'head, flat above {chosen:g}']:.1%}; "
          f"rank rule {figures['rank rule']:.1%})")
    if args.write:
        path = args.model / "config.json"
        cfg = json.loads(path.read_text())
        cfg["choice"] = {**(cfg.get("choice") or {}), "flat_above": chosen}
        write_json(path, cfg)
        print(f"wrote choice.flat_above = {chosen:g} to {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
