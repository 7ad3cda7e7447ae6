"""The paper's experiment (Table 1) on held-out areas: the library half of bench/experiment.py.

For each held-out area, the ground truth's LoD2 is stripped to what a user has (its LoD0 / LoD1
and attributes, :func:`cityweaver.geometry.strip.strip_lod2`), the
stripped input is cut into pieces of ``chunk`` buildings (:func:`prepare_area`), each method
generates the pieces (one ``cityweaver generate`` process each, stopped at its deadline,
:func:`run_method`), and what was generated in time is evaluated against the ground truth; a
method that runs out of time keeps the pieces it finished (taken round-robin over the areas,
so the same buildings for every method) and says "k of n". ``bench/experiment.py`` chooses the
areas and methods, shares the time budget and writes the report.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import resource
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cityweaver import log
from cityweaver.evaluate.matching import Evaluation, Reference, evaluate_features, load_references
from cityweaver.evaluate.metrics import summarise
from cityweaver.evaluate.report import cell
from cityweaver.geo.areas import area_name, source_label
from cityweaver.geometry.strip import strip_lod2
from cityweaver.io.cityjson import write_stream
from cityweaver.io.cityjson.reader import CityJSONStream
from cityweaver.io.features import Feature, ListStream
from cityweaver.io.inputs import open_buildings

BASELINE = "procedural"  # what a row measured on a subset is compared with, on that subset
PAPER = """| method (paper, Kyoto, 3 areas of 400 m²) | RMSE (m) a / b / c | BMQI a / b / c |
|---|---|---|
| MeshXL | 0.35 / 0.41 / 0.36 | 0.79 / 0.69 / 0.65 |
| BldgWeaver | 0.25 / 0.27 / 0.25 | 0.86 / 0.86 / 0.92 |
| paper's method | 0.22 / 0.25 / 0.23 | 0.99 / 0.96 / 0.98 |"""


# --------------------------------------------------------------------------- held-out areas


def val_files_from_manifest(manifest: Path, root: Path | None = None) -> list[str]:
    """Files the dataset manifest put in the validation split (with at least one sample),
    found as written, under ``root`` (default: the working folder) or beside the manifest."""
    data = json.loads(manifest.read_text(encoding="utf-8"))
    out = []
    for entry in data.get("sources", []):
        if not isinstance(entry, dict) or entry.get("split") != "val":
            continue
        if not entry.get("samples", 1):
            continue
        f = Path(entry.get("file", ""))
        for cand in (f, (root or Path.cwd()) / f, manifest.parent / f):
            if cand.is_file():
                out.append(str(cand))
                break
    return out


def training_manifest(model: Path) -> tuple[Path | None, str]:
    """The dataset manifest a checkpoint was trained on: the copy shipped beside the weights
    (``dataset_manifest.json``) or the dataset folder its config.json names, whichever is here
    with the sha256 the config records."""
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


def pick_areas(files: list[str], max_areas: int | None,
               excluded: tuple[str, ...] = ("conformance",)) -> list[str]:
    """Every PLATEAU file, then the first file of every other source (never one of
    ``excluded``, e.g. conformance fixtures)."""
    chosen, seen = [], set()
    for f in files:
        src = source_label(f)
        if src in excluded or (src != "PLATEAU" and src in seen):
            continue
        seen.add(src)
        chosen.append(f)
    return chosen[:max_areas] if max_areas else chosen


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
    refs: dict[str, Reference]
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


def prepare_area(path: str, out: Path, max_buildings: int, chunk: int = 8,
                 height: str = "attribute") -> Area | None:
    """Ground truth (first ``max_buildings`` LoD2 buildings) and its stripped copy
    (:func:`cityweaver.geometry.strip.strip_lod2` with ``height``), on disk (whole, and in
    pieces of ``chunk`` buildings for generation)."""
    name = area_name(path)
    stream = open_buildings([path])
    truth, stripped = [], []
    for f in stream:
        s = strip_lod2(f, height)
        if s is None:
            continue
        truth.append(f)
        stripped.append(s)
        if len(truth) >= max_buildings:
            break
    if not truth:
        log.info(f"experiment: {name}: no LoD2 building, skipped")
        return None
    for f in truth:
        _string_lods(f)
    (out / "truth").mkdir(parents=True, exist_ok=True)
    (out / "input").mkdir(parents=True, exist_ok=True)
    tpath = out / "truth" / f"{name}.city.json"
    write_stream(ListStream(truth, epsg=stream.epsg), str(tpath))
    ipath = out / "input" / f"{name}.city.json"
    write_stream(ListStream(copy.deepcopy(stripped), epsg=stream.epsg), str(ipath))
    refs, _ = load_references([tpath])
    pieces = write_pieces(name, stripped, stream.epsg, out, chunk)
    return Area(name, path, tpath, ipath, stripped, stream.epsg, refs, pieces)


# --------------------------------------------------------------------------- methods


@dataclass
class Run:
    """What one method produced over all areas: evaluation or reason, and generation facts.

    ``done`` / ``total``: buildings generated within the method's time budget / attempted, per
    area (a row that ran out of time is measured on the ``done`` ones and says so)."""

    evaluation: Evaluation | str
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
    for key in ("zoom", "max_rounds", "candidates"):
        if settings.get(key) is not None:
            cmd += [f"--{key.replace('_', '-')}", str(settings[key])]
    if settings.get("ignore_attributes"):
        cmd.append("--ignore-attributes")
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
    left = deadline - time.perf_counter()
    if left <= 0:
        return PieceResult(piece, error=OutOfBudget("not started"))
    try:
        res = subprocess.run(generate_cmd(piece, settings, target), capture_output=True,
                             text=True, timeout=left, check=False)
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
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def run_pieces(pieces: list[Piece], settings: dict[str, Any], folder: Path, prefix: str,
               deadline: float, jobs: int) -> list[PieceResult]:
    """Generate the pieces in order, ``jobs`` at a time, none started or kept past
    ``deadline``."""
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
    results = run_pieces(round_robin(areas), settings, out / "generated", slug(name),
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
    evaluation = evaluate_features(pairs, refs, name, samples)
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


# --------------------------------------------------------------------------- tables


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
                cell(s.get("rmse")), cell(s.get("bmqi_generated")),
                cell(s.get("bmqi_ground_truth")), cell(s.get("valid_generated"), "{:.0%}"),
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
    return cell(summarise(rows).get("rmse"))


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
            name, f"{s['pairs']} / {s['ground_truth_lod2']}", cell(s.get("rmse")),
            cell(s.get("bmqi_generated")), cell(s.get("valid_generated"), "{:.0%}"),
            str(run.fallbacks), f"{run.seconds:.0f}", f"{run.cpu_seconds:.0f}",
            baseline_on_same(run, runs.get(BASELINE)), run.coverage()]) + " |")
    gt = next((r.evaluation.summary()["overall"] for r in runs.values()
               if not isinstance(r.evaluation, str)), None)
    if gt is not None:
        lines.append(f"| (ground truth itself) | {gt['ground_truth_lod2']} | 0 | "
                     f"{cell(gt.get('bmqi_ground_truth'))} | "
                     f"{cell(gt.get('valid_ground_truth'), '{:.0%}')} | – | – | – | – | – |")
    return "\n".join(lines)


def roof_table(runs: dict[str, Run], areas: list[Area], reference: str = "lod1") -> str:
    """Per source and method: mean per-building RMSE overall / on flat / on pitched ground
    truth, each beside its ratio to ``reference`` on the same buildings, flat/pitched
    agreement, roof-type accuracy (where the ground truth has types), BMQI median, validity."""
    src_of = {a.name: source_label(a.source) for a in areas}
    ref = runs.get(reference)
    ref_rows = {} if ref is None or isinstance(ref.evaluation, str) else \
        {r["id"]: r for r in ref.evaluation.pairs()}
    head = ["source", "method", "buildings", "RMSE all (× LoD1)", "RMSE flat GT (LoD1)",
            "RMSE pitched GT (× LoD1)", "flat/pitched agreement", "type accuracy",
            "BMQI median", "valid"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    sources = sorted(set(src_of.values())) + ["all"]
    for src in sources:
        for name, run in runs.items():
            if isinstance(run.evaluation, str):
                continue
            rows = [r for r in run.evaluation.pairs()
                    if src == "all" or src_of.get(r["area"]) == src]
            if not rows:
                continue
            lines.append("| " + " | ".join([src, name, str(len(rows)),
                                             *_rmse_cells(rows, ref_rows),
                                             *_roof_cells(rows)]) + " |")
    return "\n".join(lines)


def _rmse_cells(rows: list[dict[str, Any]], ref: dict[str, dict[str, Any]]) -> list[str]:
    out = []
    for sel, ratio in ((None, True), (False, False), (True, True)):
        part = [r for r in rows if sel is None or r.get("pitched_ground_truth") == sel]
        if not part:
            out.append("–")
            continue
        mean = sum(r["rmse"] for r in part) / len(part)
        base = [ref[r["id"]]["rmse"] for r in part if r["id"] in ref]
        if not base or len(base) < len(part):
            out.append(f"{mean:.3f}")
        elif ratio:
            out.append(f"{mean:.3f} (×{mean / max(sum(base) / len(base), 1e-9):.2f})")
        else:
            out.append(f"{mean:.3f} ({sum(base) / len(base):.3f})")
    return out


def _roof_cells(rows: list[dict[str, Any]]) -> list[str]:
    agree = [r["pitched_ground_truth"] == r["pitched_generated"] for r in rows
             if "pitched_ground_truth" in r]
    typed = [r for r in rows if r.get("class_ground_truth")]
    acc = (f"{sum(r['class_ground_truth'] == r['class_generated'] for r in typed) / len(typed):.0%}"
           f" ({len(typed)})" if typed else "–")
    bmqis = sorted(r["bmqi_generated"] for r in rows if r.get("bmqi_generated") is not None)
    valid = [r["valid_generated"] for r in rows if r.get("valid_generated") is not None]
    return [f"{sum(agree) / len(agree):.0%}" if agree else "–", acc,
            f"{bmqis[len(bmqis) // 2]:.3f}" if bmqis else "–",
            f"{sum(valid) / len(valid):.0%}" if valid else "–"]


def _rel(path: str | Path) -> str:
    """A path as seen from the working folder (shorter, and the same on every machine)."""
    return os.path.relpath(path, Path.cwd())


def slug(text: str) -> str:
    """A name for files: letters and digits, everything else a dash."""
    return "".join(c if c.isalnum() else "-" for c in text).strip("-")
