"""The paper's experiment (Table 1) on held-out areas of our corpus, with baselines and ablations.

For each held-out area: the ground truth's LoD2 is stripped to what a user has (a LoD0
footprint per Building / BuildingPart and ``measuredHeight``), stand-in ortho tiles are
rendered from the ground truth (``cityweaver render-ortho``), every method generates LoD2.0
from the stripped input, and ``cityweaver evaluate`` measures RMSE and BMQI against the ground
truth. Methods:

    model (full)                 shipped model, images, BMQI loop (generate defaults)
    model, unified vocabulary    a checkpoint trained with the MeshXL-style unified vocabulary
    model, no image              shipped model without --images
    model, one round             shipped model, --max-rounds 1 --candidates 1 (no BMQI loop)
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
the dataset the model was trained on (its ``config.json`` records the path and manifest
sha256) when that dataset is here and unchanged; otherwise the split ``cityweaver dataset``
makes by default (``cityweaver.data.dataset.assign_splits``, train share 0.9, by area = PLATEAU mesh
code or source file) over the corpus's LoD2 folders. From those, every PLATEAU area and the
first area of each other source are used (conformance fixtures excluded), ``--max-buildings``
buildings with LoD2 per area (file order).

    python bench/experiment.py -o bench/out/experiment            # everything available
    python bench/experiment.py --unified-model RUN_DIR --jobs 2 -o /tmp/exp   # 2 free cores
    python bench/experiment.py --methods procedural,lod1 --max-buildings 10 -o /tmp/exp

Writes OUT/experiment.md (the table, with date, command, model hash and the paper's numbers
for comparison), OUT/experiment.json, OUT/reports/<method>.json and OUT/figures/*.png.
"""

from __future__ import annotations

import argparse
import copy
import json
import shlex
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np

from cityweaver import evaluate as ev
from cityweaver.io.cityjson import write_stream
from cityweaver.io.features import Feature, ListStream
from cityweaver.errors import InputError

CORPUS = ROOT.parent / "shared" / "corpus"
LOD2_FOLDERS = ("plateau", "cityjson", "citygml-de", "citygml-nl")
EXCLUDED_SOURCES = ("conformance",)
TRAIN_SHARE = 0.9
BUILDING_TYPES = ("Building", "BuildingPart")

METHODS = ("model (full)", "model, unified vocabulary", "model, no image", "model, one round",
           "procedural", "lod1")
BASELINE = "procedural"  # what a row measured on a subset is compared with, on that subset
# cheap methods first, so the time they leave passes on to the model rows
RUN_ORDER = ("lod1", "procedural", "model, one round", "model (full)", "model, no image",
             "model, unified vocabulary")
SHORT = {"full": "model (full)", "unified": "model, unified vocabulary",
         "noimage": "model, no image", "oneround": "model, one round",
         "procedural": "procedural", "lod1": "lod1"}

PAPER = """| method (paper, Kyoto, 3 areas of 400 m²) | RMSE (m) a / b / c | BMQI a / b / c |
|---|---|---|
| MeshXL | 0.35 / 0.41 / 0.36 | 0.79 / 0.69 / 0.65 |
| BldgWeaver | 0.25 / 0.27 / 0.25 | 0.86 / 0.86 / 0.92 |
| paper's method | 0.22 / 0.25 / 0.23 | 0.99 / 0.96 / 0.98 |"""


def log(msg: str) -> None:
    print(f"experiment: {msg}", file=sys.stderr, flush=True)


# --------------------------------------------------------------------------- held-out areas


def val_files_from_manifest(manifest: Path) -> list[str]:
    """Files the dataset manifest put in the validation split (with at least one sample)."""
    data = json.loads(manifest.read_text(encoding="utf-8"))
    out = []
    for entry in data.get("sources", []):
        if not isinstance(entry, dict) or entry.get("split") != "val":
            continue
        if not entry.get("samples", 1):
            continue
        f = Path(entry.get("file", ""))
        for cand in (f, ROOT / f, manifest.parent / f):
            if cand.is_file():
                out.append(str(cand))
                break
    return out


def training_manifest(model: Path) -> tuple[Path | None, str]:
    """The dataset manifest a checkpoint was trained on: the copy shipped beside the weights
    (``dataset_manifest.json``) or the dataset folder its config.json names, whichever is here
    with the sha256 the config records."""
    import hashlib

    cfg_path = model / "config.json"
    if not cfg_path.is_file():
        return None, f"no {_rel(cfg_path)}"
    ds = json.loads(cfg_path.read_text(encoding="utf-8")).get("dataset") or {}
    cands = [model / "dataset_manifest.json"]
    if ds.get("path"):
        cands.append(Path(ds["path"]) / "manifest.json")
    for manifest in cands:
        if not manifest.is_file():
            continue
        digest = hashlib.sha256(manifest.read_bytes()).hexdigest()
        if ds.get("manifest_sha256") in (None, digest):
            return manifest, f"the model's training dataset ({_rel(manifest)})"
    return None, "the model's training dataset manifest is not here (or its sha256 differs)"


def val_files_default(corpus: Path) -> list[str]:
    """The validation files of ``cityweaver dataset``'s default split over the corpus."""
    from cityweaver.data.dataset import area_of, assign_splits, expand_inputs

    files = expand_inputs([corpus / f for f in LOD2_FOLDERS if (corpus / f).is_dir()])
    splits = assign_splits(files, TRAIN_SHARE)
    return [f for f in files if splits[area_of(f)] == "val"]


def pick_areas(files: list[str], max_areas: int | None) -> list[str]:
    """Every PLATEAU file, then the first file of every other source (conformance excluded)."""
    from cityweaver.data.dataset import source_label

    chosen, seen = [], set()
    for f in files:
        src = source_label(f)
        if src in EXCLUDED_SOURCES or (src != "PLATEAU" and src in seen):
            continue
        seen.add(src)
        chosen.append(f)
    return chosen[:max_areas] if max_areas else chosen


# --------------------------------------------------------------------------- stripping


def _footprint_surface(fp: Any, z: float, base: int) -> tuple[list, list[np.ndarray]]:
    """MultiSurface boundaries of a footprint at height z (one surface per polygon)."""
    from shapely.geometry.polygon import orient

    surfaces, verts, n = [], [], base
    for poly in ev._polygons(fp):
        poly = orient(poly, 1.0)
        rings = []
        for ring in [poly.exterior, *poly.interiors]:
            xy = ev._ring_coords(ring)
            verts.append(np.c_[xy, np.full(len(xy), z)])
            rings.append(list(range(n, n + len(xy))))
            n += len(xy)
        surfaces.append(rings)
    return surfaces, verts


def strip_feature(feature: Feature) -> Feature | None:
    """The building as a user without LoD2 has it: LoD0 footprints plus measuredHeight.

    Per Building / BuildingPart with LoD2 geometry: its footprint (from its own LoD2 mesh) at
    its lowest z, and ``measuredHeight`` = its LoD2 height span; every other geometry and every
    other child (installations) is dropped. None when no object has LoD2 or the top-level
    object is not a Building.
    """
    from cityweaver.geometry import footprint, mesh_from_geometry, pick_geometry

    if feature.root.get("type") != "Building":  # e.g. 3DBAG's test-edited "BuildingZ"
        return None
    objects: dict[str, dict] = {}
    verts: list[np.ndarray] = []
    for oid, obj in feature.city_objects.items():
        if obj.get("type") not in BUILDING_TYPES:
            continue
        new = {k: v for k, v in obj.items() if k not in ("geometry", "children", "parents")}
        new["attributes"] = dict(obj.get("attributes") or {})
        gi = pick_geometry(obj, 2)
        if gi is not None:
            mesh = mesh_from_geometry(obj["geometry"][gi], feature.vertices)
            if len(mesh.faces):
                z = mesh.vertices[:, 2]
                surfaces, v = _footprint_surface(footprint(mesh), float(z.min()),
                                                 sum(len(x) for x in verts))
                if surfaces:
                    verts += v
                    new["geometry"] = [{"type": "MultiSurface", "lod": "0",
                                        "boundaries": surfaces}]
                    new["attributes"]["measuredHeight"] = round(float(np.ptp(z)), 3)
        objects[oid] = new
    if not any(o.get("geometry") for o in objects.values()):
        return None
    for oid, obj in feature.city_objects.items():  # keep the Building/BuildingPart hierarchy
        if oid in objects:
            kids = [c for c in obj.get("children") or [] if c in objects]
            if kids:
                objects[oid]["children"] = kids
            parents = [p for p in obj.get("parents") or [] if p in objects]
            if parents:
                objects[oid]["parents"] = parents
    return Feature(feature.id, objects, np.concatenate(verts))


# --------------------------------------------------------------------------- one area


@dataclass
class Piece:
    """Up to ``--chunk`` stripped buildings of one area in their own input file: the unit a
    method generates in one `cityweaver generate` call, so that a method short of time still
    delivers the pieces it finished."""

    area: str
    index: int
    input: Path
    buildings: int


@dataclass
class Area:
    name: str
    source: str
    truth: Path
    input: Path
    stripped: list[Feature]
    epsg: int | None
    refs: dict[str, ev.Reference]
    pieces: list[Piece]


def _string_lods(feature: Feature) -> None:
    """CityJSON 1.x writes ``lod`` as a number; 2.0 requires a string (the copy must validate)."""
    for obj in feature.city_objects.values():
        for g in obj.get("geometry") or []:
            if isinstance(g.get("lod"), (int, float)):
                g["lod"] = format(g["lod"], "g")


def write_pieces(name: str, stripped: list[Feature], epsg: int | None, out: Path,
                 chunk: int) -> list[Piece]:
    """The stripped input in files of ``chunk`` buildings (file order), under OUT/input/pieces."""
    folder = out / "input" / "pieces"
    folder.mkdir(parents=True, exist_ok=True)
    pieces = []
    for k, start in enumerate(range(0, len(stripped), chunk)):
        part = copy.deepcopy(stripped[start:start + chunk])
        path = folder / f"{name}-{k:03d}.city.json"
        write_stream(ListStream(part, epsg=epsg), str(path))
        pieces.append(Piece(name, k, path, len(part)))
    return pieces


def prepare_area(path: str, out: Path, max_buildings: int, chunk: int = 8) -> Area | None:
    """Ground truth (first ``max_buildings`` LoD2 buildings) and its stripped copy, on disk
    (whole, and in pieces of ``chunk`` buildings for generation)."""
    from cityweaver.io.inputs import open_buildings

    name = ev.area_name(path)
    stream = open_buildings([path])
    truth, stripped = [], []
    for f in stream:
        s = strip_feature(f)
        if s is None:
            continue
        truth.append(f)
        stripped.append(s)
        if len(truth) >= max_buildings:
            break
    if not truth:
        log(f"{name}: no LoD2 building, skipped")
        return None
    for f in truth:
        _string_lods(f)
    (out / "truth").mkdir(parents=True, exist_ok=True)
    (out / "input").mkdir(parents=True, exist_ok=True)
    tpath = out / "truth" / f"{name}.city.json"
    write_stream(ListStream(truth, epsg=stream.epsg), str(tpath))
    ipath = out / "input" / f"{name}.city.json"
    write_stream(ListStream(copy.deepcopy(stripped), epsg=stream.epsg), str(ipath))
    refs, _ = ev.load_references([tpath])
    pieces = write_pieces(name, stripped, stream.epsg, out, chunk)
    return Area(name, path, tpath, ipath, stripped, stream.epsg, refs, pieces)


def render_tiles(areas: list[Area], out: Path) -> tuple[Path | None, str]:
    """Stand-in ortho tiles of every area's ground truth; (folder, note)."""
    try:
        from cityweaver.imagery.render import render_ortho
    except ImportError as e:
        return None, f"render-ortho not available ({e})"
    tiles = out / "tiles"
    t0 = time.perf_counter()
    try:
        summary = render_ortho([a.truth for a in areas], tiles)
    except InputError as e:
        return None, f"render-ortho failed: {e}"
    return tiles, f"{summary.buildings} buildings rendered in {time.perf_counter() - t0:.0f} s"


# --------------------------------------------------------------------------- methods


@dataclass
class Run:
    """What one method produced over all areas: evaluation or reason, and generation facts.

    ``done`` / ``total``: buildings generated within the method's time budget / attempted, per
    area (a row that ran out of time is measured on the ``done`` ones and says so)."""

    evaluation: ev.Evaluation | str
    seconds: float = 0.0
    fallbacks: int = 0
    generated: int = 0
    model: dict[str, str] | None = None
    cpu_seconds: float = 0.0
    done: dict[str, int] = field(default_factory=dict)
    total: dict[str, int] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)

    def coverage(self, area: str | None = None) -> str:
        """"all" or "k of n" buildings generated within the budget (an area's, or overall)."""
        k = self.done.get(area, 0) if area else sum(self.done.values())
        n = self.total.get(area, 0) if area else sum(self.total.values())
        return "all" if k == n else f"{k} of {n}"


def method_settings(name: str, args: argparse.Namespace, tiles: Path | None
                    ) -> dict[str, Any] | str:
    """`cityweaver generate` settings of a method, or why it cannot run."""
    if name == "procedural":
        return {"method": "procedural"}
    if name == "lod1":
        return {"method": "lod1"}
    model = args.model
    if name == "model, unified vocabulary":
        if args.unified_model is None:
            return "no unified-vocabulary checkpoint (train one with the unified tokenizer " \
                   "and pass --unified-model)"
        model = args.unified_model
    settings: dict[str, Any] = {"method": "model", "model": model, "images": tiles}
    if name in ("model (full)", "model, unified vocabulary", "model, one round") and not tiles:
        return "no ortho tiles to condition on"
    if name == "model, no image":
        settings["images"] = None
    if name == "model, one round":
        settings["max_rounds"], settings["candidates"] = 1, 1
    return settings


class MethodFailed(Exception):
    """A method could not produce output for a piece (reason in the message)."""


class OutOfBudget(MethodFailed):
    """The method's time budget ran out before or while a piece was generated."""


def generate_cmd(piece: Piece, settings: dict[str, Any], target: Path) -> list[str]:
    """The `cityweaver generate` command line of one method on one piece's stripped input."""
    cmd = [sys.executable, "-m", "cityweaver", "generate", str(piece.input), "-o", str(target),
           "--method", settings["method"], "-q"]
    if settings.get("model"):
        cmd += ["--model", str(settings["model"])]
    if settings.get("images"):
        cmd += ["--images", str(settings["images"])]
    for key in ("max_rounds", "candidates"):
        if key in settings:
            cmd += [f"--{key.replace('_', '-')}", str(settings[key])]
    return cmd


@dataclass
class PieceResult:
    piece: Piece
    features: list[Feature] | None = None
    fallbacks: int = 0
    model: dict | None = None
    error: MethodFailed | None = None


def generate_piece(piece: Piece, settings: dict[str, Any], target: Path, deadline: float
                   ) -> PieceResult:
    """Run `cityweaver generate` on one piece (a subprocess, stopped at ``deadline`` so a
    method too slow for its budget is cut off instead of stalling the experiment); the
    generated features, how many objects fell back to the procedural baseline, the model id."""
    import subprocess

    from cityweaver.io.cityjson.reader import CityJSONStream

    left = deadline - time.perf_counter()
    if left <= 0:
        return PieceResult(piece, error=OutOfBudget("not started"))
    try:
        res = subprocess.run(generate_cmd(piece, settings, target), capture_output=True,
                             text=True, timeout=left, cwd=ROOT, check=False)
    except subprocess.TimeoutExpired:
        return PieceResult(piece, error=OutOfBudget("stopped at the deadline"))
    if res.returncode not in (0, 1) or not target.is_file():
        last = (res.stderr.strip().splitlines() or ["no output"])[-1]
        return PieceResult(piece, error=MethodFailed(f"generate exited {res.returncode}: {last}"))
    stream = CityJSONStream(target)
    feats = list(stream)
    fallbacks = sum(bool(o.get("attributes", {}).get("cw_fallback"))
                    for f in feats for o in f.city_objects.values())
    return PieceResult(piece, feats, fallbacks, stream.metadata.get("cw_model"))


def round_robin(areas: list[Area]) -> list[Piece]:
    """Piece 0 of every area, then piece 1 of every area, …: whatever a budget allows is
    spread over all areas, and it is the same buildings for every method."""
    depth = max((len(a.pieces) for a in areas), default=0)
    return [a.pieces[k] for k in range(depth) for a in areas if k < len(a.pieces)]


def children_cpu() -> float:
    """CPU seconds (user + system) of the finished child processes so far."""
    import resource

    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def run_pieces(pieces: list[Piece], settings: dict[str, Any], folder: Path, prefix: str,
               deadline: float, jobs: int) -> list[PieceResult]:
    """Generate the pieces in order, ``jobs`` at a time, none started or kept past
    ``deadline``."""
    from concurrent.futures import ThreadPoolExecutor

    folder.mkdir(parents=True, exist_ok=True)

    def one(p: Piece) -> PieceResult:
        return generate_piece(p, settings, folder / f"{prefix}-{p.area}-{p.index:03d}.city.json",
                              deadline)

    with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
        return list(pool.map(one, pieces))


def run_method(name: str, areas: list[Area], settings: dict[str, Any] | str, samples: int,
               out: Path, budget: float, jobs: int = 1) -> Run:
    """Generate every area with one method (within ``budget`` seconds in all), then evaluate
    what was generated in time; the rest is counted as missing, not dropped."""
    if isinstance(settings, str):
        return Run(settings)
    t0, cpu0 = time.perf_counter(), children_cpu()
    results = run_pieces(round_robin(areas), settings, out / "generated", _slug(name),
                         t0 + budget, jobs)
    run = Run("", time.perf_counter() - t0, cpu_seconds=children_cpu() - cpu0)
    rank = {a.name: i for i, a in enumerate(areas)}
    results.sort(key=lambda r: (rank[r.piece.area], r.piece.index))  # rows in file order
    pairs = []
    for r in results:
        run.total[r.piece.area] = run.total.get(r.piece.area, 0) + r.piece.buildings
        if r.features is None:
            continue
        run.done[r.piece.area] = run.done.get(r.piece.area, 0) + r.piece.buildings
        run.fallbacks += r.fallbacks
        run.model = r.model or run.model
        pairs += [(r.piece.area, f) for f in r.features]
    run.problems = _problems(results, budget)
    if not pairs:
        run.evaluation = "; ".join(run.problems) or "nothing generated"
        return run
    refs = {k: r for a in areas for k, r in a.refs.items()}
    evaluation = ev.evaluate_features(pairs, refs, name, samples)
    evaluation.generated = [str(out / "generated")]
    evaluation.ground_truth = [str(a.truth) for a in areas]
    run.evaluation, run.generated = evaluation, len(pairs)
    return run


def _problems(results: list[PieceResult], budget: float) -> list[str]:
    """Why some buildings are missing: out of time (how many), or the pieces' own errors."""
    out = []
    if any(isinstance(r.error, OutOfBudget) for r in results):
        done = sum(r.piece.buildings for r in results if r.features is not None)
        total = sum(r.piece.buildings for r in results)
        out.append(f"{done} of {total} buildings generated within the {budget:.0f} s "
                   "time budget")
    errors = sorted({str(r.error) for r in results
                     if r.error is not None and not isinstance(r.error, OutOfBudget)})
    return out + errors


def _rel(path: str | Path) -> str:
    """A path as seen from the repository root (shorter, and the same on every machine)."""
    import os

    return os.path.relpath(path, ROOT)


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() else "-" for c in text).strip("-")


# --------------------------------------------------------------------------- report


def _cell(stat: dict | None, fmt: str = "{:.3f}") -> str:
    if not stat or stat.get("mean") is None:
        return "–"
    return f"{fmt.format(stat['mean'])} / {fmt.format(stat['median'])}"


def results_table(runs: dict[str, Run], areas: list[Area]) -> str:
    """Method x area: RMSE and BMQI (mean / median), like Table 1, plus what else matters."""
    head = ["method", "area", "pairs / GT", "RMSE (m)", "BMQI", "BMQI GT", "valid",
            "fallback (objects)", "gen. s", "within budget"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, run in runs.items():
        if isinstance(run.evaluation, str):
            lines.append(f"| {name} | all | – | not available | – | – | – | – | "
                         f"{run.evaluation} | – |")
            continue
        summary = run.evaluation.summary()
        for key in [a.name for a in areas] + ["overall"]:
            s = summary.get(key)
            if s is None:
                continue
            last = key == "overall"
            lines.append("| " + " | ".join([
                name, f"**{key}**" if last else key, f"{s['pairs']} / {s['ground_truth_lod2']}",
                _cell(s.get("rmse")), _cell(s.get("bmqi_generated")),
                _cell(s.get("bmqi_ground_truth")), _cell(s.get("valid_generated"), "{:.0%}"),
                (f"{run.fallbacks}" if last else ""),
                (f"{run.seconds:.0f}" if last else ""),
                run.coverage(None if last else key)]) + " |")
    return "\n".join(lines)


def baseline_on_same(run: Run, baseline: Run | None) -> str:
    """The baseline's RMSE over exactly the buildings ``run`` was measured on: what a row that
    ran out of time (measured on a subset) is to be compared with."""
    if baseline is None or isinstance(baseline.evaluation, str):
        return "–"
    assert not isinstance(run.evaluation, str)
    ids = {r["id"] for r in run.evaluation.pairs()}
    rows = [r for r in baseline.evaluation.pairs() if r["id"] in ids]
    return _cell(ev.summarise(rows).get("rmse"))


def overall_table(runs: dict[str, Run]) -> str:
    """One row per method over all areas: the table to quote (README), like Table 1's rows."""
    head = ["method", "buildings", "RMSE (m) mean / median", "BMQI mean / median", "valid",
            "model fallbacks (objects)", "generation s", "generation CPU s",
            f"{BASELINE} RMSE on the same buildings", "within budget"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, run in runs.items():
        if isinstance(run.evaluation, str):
            lines.append(f"| {name} | – | not available: {run.evaluation} | – | – | – | "
                         f"{run.seconds:.0f} | {run.cpu_seconds:.0f} | – | – |")
            continue
        s = run.evaluation.summary()["overall"]
        lines.append("| " + " | ".join([
            name, f"{s['pairs']} / {s['ground_truth_lod2']}", _cell(s.get("rmse")),
            _cell(s.get("bmqi_generated")), _cell(s.get("valid_generated"), "{:.0%}"),
            str(run.fallbacks), f"{run.seconds:.0f}", f"{run.cpu_seconds:.0f}",
            baseline_on_same(run, runs.get(BASELINE)), run.coverage()]) + " |")
    gt = next((r.evaluation.summary()["overall"] for r in runs.values()
               if not isinstance(r.evaluation, str)), None)
    if gt is not None:
        lines.append(f"| (ground truth itself) | {gt['ground_truth_lod2']} | 0 | "
                     f"{_cell(gt.get('bmqi_ground_truth'))} | "
                     f"{_cell(gt.get('valid_ground_truth'), '{:.0%}')} | – | – | – | – | – |")
    return "\n".join(lines)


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
        f"- areas: {', '.join(f'{a.name} ({len(a.refs)} buildings, {_rel(a.source)})' for a in areas)}",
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
    ev.write_text(out / "experiment.md", text)
    data = {"areas": [{"name": a.name, "source": a.source, "buildings": len(a.refs)}
                      for a in areas],
            "notes": notes, "command": command, "model": model, "models": models,
            "methods": {n: (r.evaluation if isinstance(r.evaluation, str) else
                            {"summary": r.evaluation.summary(), "seconds": r.seconds,
                             "cpu_seconds": r.cpu_seconds, "fallbacks": r.fallbacks,
                             "within_budget": {"done": r.done, "total": r.total},
                             "problems": r.problems})
                        for n, r in runs.items()}}
    ev.write_text(out / "experiment.json",
                  json.dumps(ev._jsonable(data), indent=1, ensure_ascii=False) + "\n")
    for n, r in runs.items():
        if not isinstance(r.evaluation, str):
            ev.write_json(out / "reports" / f"{_slug(n)}.json", r.evaluation)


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
    p.add_argument("--model", type=Path, default=None, help="default: the shipped model")
    p.add_argument("--unified-model", type=Path, default=None)
    p.add_argument("--methods", default="all",
                   help="comma list of full,unified,noimage,oneround,procedural,lod1")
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
        from cityweaver.generate import DEFAULT_MODEL

        manifest, what = training_manifest(Path(args.model or DEFAULT_MODEL))
        why = "" if manifest else f" ({what})"
    if manifest is not None and manifest.is_file():
        files = val_files_from_manifest(manifest)
        if files:
            return pick_areas(files, args.max_areas), f"validation areas of {what}"
        why = f" ({_rel(manifest)} lists no validation file here)"
    files = val_files_default(args.corpus)
    return (pick_areas(files, args.max_areas),
            (f"validation areas of the default dataset split (train share {TRAIN_SHARE}) "
             f"over {_rel(args.corpus)}{why}"))


def budget_note(args: argparse.Namespace) -> str:
    cap = "" if args.method_budget is None else f", at most {args.method_budget:.0f} s each"
    return (f"time: {args.budget:.0f} s of generation shared by the methods{cap} (cheapest "
            f"first, time a method leaves unused passes on to the next); generate calls of up "
            f"to {args.chunk} buildings, {args.jobs} at a time, taken round-robin over the areas, so a "
            "method out of time has the first buildings of every area, the same buildings for "
            "every method; its row says 'k of n' under 'within budget' and is measured on those, "
            f"beside the {BASELINE} RMSE on the same buildings")


def run_methods(wanted: list[str], areas: list[Area], args: argparse.Namespace,
                tiles: Path | None, out: Path) -> dict[str, Run]:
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
             ("input: LoD2 stripped to a LoD0 footprint per Building/BuildingPart plus "
             "measuredHeight (the LoD2 height span)")]
    areas = []
    for f in files:
        try:
            a = prepare_area(f, out, args.max_buildings, args.chunk)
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
    tiles, note = (None, "ortho tiles not rendered (--no-render)") if args.no_render \
        else render_tiles(areas, out)
    notes.append(f"images: {note}")
    log(note)
    wanted = METHODS if args.methods == "all" else [SHORT[m.strip()]
                                                     for m in args.methods.split(",")]
    notes.append(budget_note(args))
    runs = run_methods(wanted, areas, args, tiles, out)
    figures: list[str] = []
    done = {n: r.evaluation for n, r in runs.items() if not isinstance(r.evaluation, str)}
    if done and not args.no_figures:
        from cityweaver.evaluate import plots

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
