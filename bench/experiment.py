"""The paper's experiment (Table 1) on held-out areas of our corpus, with baselines and ablations.

For each held-out area: the ground truth's LoD2 is stripped to what a user has (its LoD0 / LoD1
geometry and attributes, ``measuredHeight`` as the data give it: ``--height attribute``; or the
first experiments' protocol, a LoD0 footprint and the LoD2 height span: ``--height span``),
stand-in ortho tiles are rendered from the ground truth (``cityweaver render-ortho``) twice, in
the ``train`` style family (seeded per tile) and in the ``unseen`` style no model was trained
on, every method generates LoD2.0 from the stripped input, and ``cityweaver evaluate`` measures
RMSE, BMQI and roof types against the ground truth. Methods:

    model                        the roof model (generate's default), train-style tiles
    model, no image              the roof model without --images
    model, no attributes         the roof model with --ignore-attributes (the image alone)
    model, unseen style          the roof model on the unseen-style tiles
    mesh                         the paper's triangle-token model (--method mesh), BMQI loop
    mesh, unified vocabulary     a mesh checkpoint trained with the MeshXL-style vocabulary
    procedural                   --method procedural (straight-skeleton roofs)
    lod1                         --method lod1 (footprint extruded to the height)

A method that cannot run here (no checkpoint, missing module) is a "not available" row with
the reason; nothing is substituted for it. Buildings where the model fell back to the
procedural baseline are counted in the table's "fallback" column.

Time: generation of all methods together gets ``--budget`` seconds (wall clock, default 3000,
so that preparation, evaluation and figures keep the whole run within an hour). Methods run
cheapest first and each gets the time left divided by the methods left, so what the baselines
leave unused goes to the model rows. Each area's stripped input is cut into pieces of
``--chunk`` buildings (one `cityweaver generate` call each, ``--jobs`` at a time), taken
round-robin over the areas; a method that runs out of time keeps the pieces it finished — the
first buildings of every area, the same ones for every method — and its row says "k of n"
buildings within budget, is measured on those k and counts the rest as missing.

Held-out areas: the validation areas of the dataset manifest given with ``--dataset``, else of
the dataset the roof model was trained on (the copy of its manifest shipped beside the weights,
or the dataset its ``config.json`` names, with the sha256 it records); otherwise the split
``cityweaver dataset`` makes by default (``cityweaver.data.splits.assign_splits``, train share
0.8, by area = PLATEAU mesh code or source file) over the corpus's LoD2 folders. From those,
every area (``--all-areas``, the acceptance run) or every PLATEAU area and the first area of
each other source (conformance fixtures excluded), ``--max-buildings`` buildings with LoD2 per
area (file order).

    python bench/experiment.py -o bench/out/experiment            # everything available
    python bench/experiment.py --all-areas --max-buildings 100000 --chunk 200 \\
        --methods model,noimage,unseen,procedural,lod1 -o /tmp/exp   # the acceptance run
    python bench/experiment.py --methods procedural,lod1 --max-buildings 10 -o /tmp/exp

Writes OUT/experiment.md (the table, with date, command, model hash and the paper's numbers
for comparison), OUT/experiment.json, OUT/reports/<method>.json and OUT/figures/*.png.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from cityweaver.data.splits import assign_splits  # noqa: E402
from cityweaver.errors import InputError  # noqa: E402
from cityweaver.evaluate import plots  # noqa: E402
from cityweaver.evaluate.experiment import (  # noqa: E402  (what the tests call as exp.*)
    BASELINE,
    PAPER,
    Area,
    Run,
    baseline_on_same,
    overall_table,
    pick_areas,
    prepare_area,
    results_table,
    roof_table,
    round_robin,
    run_method,
    slug,
    training_manifest,
    val_files_from_manifest,
)
from cityweaver.evaluate.report import cell, write_json, write_text  # noqa: E402
from cityweaver.generate import DEFAULT_ROOF_MODEL  # noqa: E402
from cityweaver.geo.areas import area_of  # noqa: E402
from cityweaver.imagery.render import render_ortho  # noqa: E402
from cityweaver.io.files import expand_inputs  # noqa: E402
from cityweaver.io.jsonable import jsonable  # noqa: E402

__all__ = ["baseline_on_same", "cell", "overall_table", "prepare_area", "results_table",
           "roof_table", "round_robin", "run_method"]

CORPUS = ROOT.parent / "shared" / "corpus"
LOD2_FOLDERS = ("plateau", "cityjson", "citygml-de", "citygml-nl")
EXCLUDED_SOURCES = ("conformance",)
TRAIN_SHARE = 0.8

METHODS = ("model", "model, no attributes", "model, no image", "model, unseen style", "mesh",
           "mesh, unified vocabulary", "procedural", "lod1")
# cheap methods first, so the time they leave passes on to the slow (mesh) rows
RUN_ORDER = ("lod1", "procedural", "model", "model, no attributes", "model, no image",
             "model, unseen style", "mesh",
             "mesh, unified vocabulary")
SHORT = {"model": "model", "noattr": "model, no attributes", "noimage": "model, no image",
         "unseen": "model, unseen style",
         "mesh": "mesh", "unified": "mesh, unified vocabulary", "procedural": "procedural",
         "lod1": "lod1"}



def log(msg: str) -> None:
    print(f"experiment: {msg}", file=sys.stderr, flush=True)


# --------------------------------------------------------------------------- held-out areas


def val_files_default(corpus: Path) -> list[str]:
    """The validation files of ``cityweaver dataset``'s default split over the corpus."""
    files = expand_inputs([corpus / f for f in LOD2_FOLDERS if (corpus / f).is_dir()])
    splits = assign_splits(files, TRAIN_SHARE)
    return [f for f in files if splits[area_of(f)] == "val"]


def render_tiles(areas: list[Area], out: Path, style: str, seed: int, gsd: float = 0.25
                 ) -> tuple[Path | None, str]:
    """Stand-in ortho tiles of every area's ground truth in a style family; (folder, note)."""
    tiles = out / f"tiles-{style}"
    t0 = time.perf_counter()
    try:
        summary = render_ortho([a.truth for a in areas], tiles, gsd=gsd, style=style, seed=seed)
    except InputError as e:
        return None, f"render-ortho ({style}) failed: {e}"
    return tiles, (f"{style} style: {summary.buildings} buildings rendered at {gsd} m in "
                   f"{time.perf_counter() - t0:.0f} s (seed {seed})")


# --------------------------------------------------------------------------- methods


def method_settings(name: str, args: argparse.Namespace, tiles: dict[str, Path | None]
                    ) -> dict[str, Any] | str:
    """`cityweaver generate` settings of a method, or why it cannot run."""
    if name in ("procedural", "lod1"):
        return {"method": name}
    if name.startswith("mesh"):
        model = args.mesh_model
        if name == "mesh, unified vocabulary":
            if args.unified_model is None:
                return "no unified-vocabulary checkpoint (train one with the unified " \
                       "tokenizer and pass --unified-model)"
            model = args.unified_model
        if not tiles["train"]:
            return "no ortho tiles to condition on"
        return {"method": "mesh", "model": model, "images": tiles["train"]}
    settings: dict[str, Any] = {"method": "model", "model": args.model,
                                "images": tiles["unseen" if "unseen" in name else "train"]}
    if name == "model, no attributes":
        settings["ignore_attributes"] = True
    if name == "model, no image":
        settings["images"] = None
    elif not settings["images"]:
        return "no ortho tiles to condition on"
    return settings


def _rel(path: str | Path) -> str:
    """A path as seen from the repository root (shorter, and the same on every machine)."""
    return os.path.relpath(path, ROOT)


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() else "-" for c in text).strip("-")


# --------------------------------------------------------------------------- report


def write_report(runs: dict[str, Run], areas: list[Area], out: Path, notes: list[str],
                 figures: list[str], command: str, seconds: float) -> None:
    models = {n: r.model for n, r in runs.items() if r.model}
    model = next(iter(models.values()), None)
    text = "\n".join([
        "# cityweaver experiment: generated LoD2 against held-out ground truth",
        "",
        (f"- date: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; total "
        f"{seconds / 60:.1f} min on CPU"),
        f"- command: `{command}`",
        f"- model: {model['name']} sha256 {model['sha256']}" if model else
        "- model: none available",
        *[f"- {n}: model {m['name']} sha256 {m['sha256']}" for n, m in models.items()
          if m != model],
        "- areas: " + ", ".join(f"{a.name} ({len(a.refs)} buildings, {_rel(a.source)})"
                                for a in areas),
        *[f"- {n}" for n in notes],
        ("- cells: mean / median per building; RMSE over area-uniform surface samples in both "
        "directions (see `cityweaver evaluate`); BMQI of the generated building with the "
        "ground-truth footprint; 'fallback' = buildings where the model produced no closed "
        "solid and the procedural baseline was used."),
        "",
        "## All areas",
        "",
        overall_table(runs),
        "",
        "## Per source, flat and pitched ground truth",
        "",
        ("Mean per-building RMSE; in brackets the ratio to LoD1 extrusion on the same buildings "
         "(flat: LoD1's own RMSE). Pitched: over 30 % of the ground truth's roof area tilts "
         "more than 5°. Type accuracy over the buildings whose ground truth has a roof type "
         "(NRW's AdV roofType: flat, shed, gable, hip, other)."),
        "",
        roof_table(runs, areas),
        "",
        "## Per area",
        "",
        results_table(runs, areas),
        "",
        "For comparison only (different data, areas and training set):",
        "",
        PAPER,
        "",
        *[f"![{Path(f).stem}](figures/{Path(f).name})" for f in figures],
        "",
    ])
    write_text(out / "experiment.md", text)
    data = {"areas": [{"name": a.name, "source": a.source, "buildings": len(a.refs)}
                      for a in areas],
            "notes": notes, "command": command, "model": model, "models": models,
            "methods": {n: (r.evaluation if isinstance(r.evaluation, str) else
                            {"summary": r.evaluation.summary(), "seconds": r.seconds,
                             "cpu_seconds": r.cpu_seconds, "fallbacks": r.fallbacks,
                             "within_budget": {"done": r.done, "total": r.total},
                             "problems": r.problems})
                        for n, r in runs.items()}}
    write_text(out / "experiment.json",
                  json.dumps(jsonable(data), indent=1, ensure_ascii=False) + "\n")
    for n, r in runs.items():
        if not isinstance(r.evaluation, str):
            write_json(out / "reports" / f"{slug(n)}.json", r.evaluation)


# --------------------------------------------------------------------------- main


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("-o", "--out", type=Path, default=ROOT / "bench" / "out" / "experiment")
    p.add_argument("--corpus", type=Path, default=CORPUS)
    p.add_argument("--dataset", type=Path, default=None,
                   help="dataset folder whose manifest's validation areas are held out")
    p.add_argument("--areas", nargs="*", default=None,
                   help="ground-truth files to use instead of the held-out split")
    p.add_argument("--max-areas", type=int, default=None)
    p.add_argument("--max-buildings", type=int, default=40)
    p.add_argument("--samples", type=int, default=1024, help="points per surface")
    p.add_argument("--model", type=Path, default=None, help="default: the shipped roof model")
    p.add_argument("--mesh-model", type=Path, default=None,
                   help="default: the shipped triangle-token model")
    p.add_argument("--unified-model", type=Path, default=None)
    p.add_argument("--methods", default="all",
                   help="comma list of model,noattr,noimage,unseen,mesh,unified,procedural,lod1")
    p.add_argument("--height", choices=("attribute", "span"), default="attribute",
                   help="what height the stripped input carries (see the module docstring)")
    p.add_argument("--all-areas", action="store_true",
                   help="every held-out area, not one per non-PLATEAU source")
    p.add_argument("--seed", type=int, default=0, help="of the rendered tiles' styles")
    p.add_argument("--gsd", type=float, default=0.25, help="metres per pixel of the tiles")
    p.add_argument("--budget", type=float, default=3000.0,
                   help="seconds of generation for all methods together (wall clock), shared "
                        "as they run: cheapest first, each gets what is left over the methods "
                        "left; a method out of time reports the buildings it finished")
    p.add_argument("--method-budget", type=float, default=None,
                   help="at most this many seconds of generation per method")
    p.add_argument("--chunk", type=int, default=8,
                   help="buildings per `cityweaver generate` call (the unit kept when time "
                        "runs out; larger batches sample faster)")
    p.add_argument("--jobs", type=int, default=1,
                   help="generate calls run in parallel (one CPU thread each)")
    p.add_argument("--no-render", action="store_true", help="skip the ortho tiles")
    p.add_argument("--tiles-from", type=Path, default=None, metavar="OUT",
                   help="use the tiles-train / tiles-unseen folders an earlier run with the "
                        "same areas, --gsd and --seed wrote to OUT instead of rendering again")
    p.add_argument("--no-figures", action="store_true")
    return p.parse_args(argv)


def held_out(args: argparse.Namespace) -> tuple[list[str], str]:
    """Ground-truth files to evaluate on, and how they were chosen (for the report)."""
    if args.areas:
        return list(args.areas), "areas given on the command line"
    why = ""
    if args.dataset:
        manifest, what = args.dataset / "manifest.json", _rel(args.dataset)
    else:
        manifest, what = training_manifest(Path(args.model or DEFAULT_ROOF_MODEL))
        why = "" if manifest else f" ({what})"
    if manifest is not None and manifest.is_file():
        files = val_files_from_manifest(manifest, ROOT)
        if files:
            return (_choose(files, args), f"validation areas of {what}")
        why = f" ({_rel(manifest)} lists no validation file here)"
    files = val_files_default(args.corpus)
    return (_choose(files, args),
            (f"validation areas of the default dataset split (train share {TRAIN_SHARE}) "
             f"over {_rel(args.corpus)}{why}"))


def _choose(files: list[str], args: argparse.Namespace) -> list[str]:
    if args.all_areas:
        keep = [f for f in files if not any(x in f for x in EXCLUDED_SOURCES)]
        return keep[:args.max_areas] if args.max_areas else keep
    return pick_areas(files, args.max_areas, EXCLUDED_SOURCES)


def budget_note(args: argparse.Namespace) -> str:
    cap = "" if args.method_budget is None else f", at most {args.method_budget:.0f} s each"
    return (f"time: {args.budget:.0f} s of generation shared by the methods{cap} (cheapest "
            f"first, time a method leaves unused passes on to the next); generate calls of up "
            f"to {args.chunk} buildings, {args.jobs} at a time, taken round-robin over the areas, "
            "so a "
            "method out of time has the first buildings of every area, the same buildings for "
            "every method; its row says 'k of n' under 'within budget' and is measured on those, "
            f"beside the {BASELINE} RMSE on the same buildings")


def run_methods(wanted: list[str], areas: list[Area], args: argparse.Namespace,
                tiles: dict[str, Path | None], out: Path) -> dict[str, Run]:
    """Run the methods cheapest first (RUN_ORDER), sharing ``--budget``; table order kept."""
    order = sorted(wanted, key=RUN_ORDER.index)
    runs: dict[str, Run] = {}
    left = args.budget
    for i, name in enumerate(order):
        share = left / (len(order) - i)
        if args.method_budget is not None:
            share = min(share, args.method_budget)
        r = run_method(name, areas, method_settings(name, args, tiles), args.samples, out,
                       share, args.jobs)
        left = max(0.0, left - r.seconds)
        runs[name] = r
        log(f"{name}: " + (r.evaluation if isinstance(r.evaluation, str) else
                           f"{r.generated} generated in {r.seconds:.0f} s "
                           f"({r.cpu_seconds:.0f} CPU s), {r.coverage()} buildings within "
                           f"its {share:.0f} s"))
    return {n: runs[n] for n in wanted}


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    t0 = time.perf_counter()
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    files, how = held_out(args)
    log(f"{len(files)} held-out areas ({how})")
    notes = [f"held-out: {how}; up to {args.max_buildings} LoD2 buildings per area",
             ("input: LoD2 stripped, LoD0/LoD1 and attributes kept, measuredHeight as the data "
              "give it (the LoD2 height span only where it is missing)"
              if args.height == "attribute" else
              "input: LoD2 stripped to a LoD0 footprint per Building/BuildingPart plus "
              "measuredHeight = the LoD2 height span")]
    areas = []
    for f in files:
        try:
            a = prepare_area(f, out, args.max_buildings, args.chunk, args.height)
        except InputError as e:
            log(f"{f}: unreadable, skipped ({e})")
            notes.append(f"skipped {f}: {e}")
            continue
        if a is not None:
            areas.append(a)
            log(f"{a.name}: {len(a.refs)} buildings")
    if not areas:
        log("no usable area")
        return 2
    wanted = METHODS if args.methods == "all" else [SHORT[m.strip()]
                                                     for m in args.methods.split(",")]
    tiles: dict[str, Path | None] = {"train": None, "unseen": None}
    for style in ("train", "unseen"):
        needed = any(("unseen" in m) == (style == "unseen") and m not in ("procedural", "lod1",
                                                                          "model, no image")
                     for m in wanted)
        if args.no_render or not needed:
            continue
        earlier = args.tiles_from / f"tiles-{style}" if args.tiles_from else None
        if earlier is not None and earlier.is_dir():
            tiles[style], note = earlier, f"{style} style: the tiles of {_rel(earlier)}"
        else:
            tiles[style], note = render_tiles(areas, out, style, args.seed, args.gsd)
        notes.append(f"images: {note}")
        log(note)
    notes.append(budget_note(args))
    runs = run_methods(wanted, areas, args, tiles, out)
    figures: list[str] = []
    done = {n: r.evaluation for n, r in runs.items() if not isinstance(r.evaluation, str)}
    if done and not args.no_figures:
        first = next(iter(done))
        figures = plots.evaluation_figures(done, out / "figures", maps_for=[first])
    command = "python bench/experiment.py " + " ".join(shlex.quote(a) for a in
                                                       (argv if argv is not None else sys.argv[1:]))
    write_report(runs, areas, out, notes, figures, command, time.perf_counter() - t0)
    log(f"wrote {out / 'experiment.md'} in {(time.perf_counter() - t0) / 60:.1f} min")
    print(overall_table(runs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
