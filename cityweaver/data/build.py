"""Building a dataset: every LoD2 building of the inputs, tokenised, with its image crop.

Building streams: one building in memory at a time plus one open shard per split, so memory
does not grow with the corpus. The whole dataset is built in a temporary folder beside the
target and renamed into place at the end, so a failed run leaves nothing half-written. The
manifest records every count, skip reason, repair and input file (``docs/ARCHITECTURE.md``
"Datasets"; the layout on disk is :mod:`cityweaver.data.shards`').
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import shutil
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cityweaver import log
from cityweaver.data.samples import (
    MAX_LEN,
    SHELL_NOT_CLOSED,
    VOLUME_RATIO,
    WRONG_ORIENTATION,
    Prepared,
    check_mesh,
    face_cap,
    fatal_codes,
    prepare,
    validation_errors,
    volume_ratio,
)
from cityweaver.data.shards import CITYWEAVER_DATASET_VERSION, SHARD_SIZE, ShardWriter
from cityweaver.data.splits import assign_splits
from cityweaver.data.tokenizer import MeshTokenizer
from cityweaver.errors import InputError
from cityweaver.geo.areas import area_of, source_label
from cityweaver.geometry import mesh_from_feature
from cityweaver.geometry.repair import T_JUNCTION_TOL, repair_feature
from cityweaver.imagery.crop import MIN_COVERAGE, building_crop
from cityweaver.imagery.sources import open_tiles
from cityweaver.imagery.tiles import parse_crs
from cityweaver.io.features import Feature
from cityweaver.io.files import expand_inputs
from cityweaver.io.inputs import open_buildings
from cityweaver.io.names import shareable_name

MAX_SKIP_EXAMPLES = 40  # per skip reason, so that rare reasons are not crowded out
SKIP_REASONS = ("no_lod2", "too_many_faces", "invalid_geometry", "no_footprint", "duplicate")
VALIDATE_MODES = ("shell", "strict", "minimal")


REPAIR_RULE = (
    "buildings skipped as invalid_geometry are repaired where possible "
    "(cityweaver.geometry.repair): T-junctions split (a vertex lying within {tol} m of a "
    "neighbour's unpaired edge is inserted into that edge; no coordinate changes), then each "
    "opening bounded by one loop of unpaired edges closed by "
    "one polygon (the loop reversed: GroundSurface facing down at the base, WallSurface near "
    "vertical, RoofSurface facing up, OuterFloorSurface facing down above the base); kept "
    "only when the repaired building passes the minimal check and the validator finds no "
    "skipping error in it and no polygon error in a repaired geometry")


# ----- building a dataset -------------------------------------------------------------------
@dataclasses.dataclass
class BuildOptions:
    images: str | None = None
    images_crs: str | None = None
    zoom: int | None = None  # XYZ folders: the zoom level read (default: the highest)
    max_faces: int | None = None  # None: as many as fit the model's context (face_cap)
    max_len: int = MAX_LEN  # the context of the model to train (4096 for the base config)
    split: float = 0.9
    bins: int = 128
    mode: str = "axis"
    image_size: int = 64
    margin: float = 0.1
    mask_outside: bool = False
    validate: str = "shell"
    shard_size: int = SHARD_SIZE
    progress: bool = True


class _Build:
    """The state of one dataset build: writers, counters, the manifest being filled."""

    def __init__(self, files: list[str], tmp: Path, opts: BuildOptions):
        self.opts = opts
        self.tok = MeshTokenizer(opts.bins, opts.mode)
        self.splits = assign_splits(files, opts.split)
        self.index = (open_tiles(Path(opts.images), crs=opts.images_crs, zoom=opts.zoom)
                      if opts.images else None)
        self.writers = {s: ShardWriter(tmp / s, opts.image_size, opts.shard_size)
                        for s in ("train", "val")}
        self.counts: dict[str, Counter] = {"train": Counter(), "val": Counter()}
        self.skipped: Counter = Counter()
        self.skip_examples: list[dict[str, str]] = []
        self.files: list[dict[str, Any]] = []
        self.failed_files: list[dict[str, str]] = []
        self.stats: Counter[str] = Counter()
        self.codes_seen: Counter = Counter()
        self.seen: set[tuple[str, str]] = set()  # (area, id): ~100 bytes a building
        self.codes_fatal: Counter = Counter()
        self.validator_note = ""
        self.cap = face_cap(opts.max_faces, opts.max_len)
        self.repair_tried = 0
        self.repair_failed: Counter = Counter()
        self.repair_counts: Counter = Counter()
        self.repair_holes: Counter = Counter()
        self.repair_sources: Counter = Counter()
        self.repair_codes: Counter = Counter()
        self.repaired: list[dict[str, Any]] = []

    def skip(self, reason: str, fid: str, path: str) -> None:
        self.skipped[reason] += 1
        if self.skipped[reason] <= MAX_SKIP_EXAMPLES:
            self.skip_examples.append({"id": fid, "file": shareable_name(path), "reason": reason})

    def run_file(self, path: str) -> None:
        src, area = source_label(path), area_of(path)
        split = self.splits.get(area, "train")
        before = sum(self.counts[split].values())
        seen = 0
        try:
            stream = open_buildings([path])
            for feature in stream:
                seen += 1
                self.building(feature, stream.epsg, src, area, split, path)
        except InputError as e:
            self.failed_files.append({"file": shareable_name(path), "error": str(e)})
            log.warn(f"skipped {e}")
        n = sum(self.counts[split].values()) - before
        self.files.append({"file": shareable_name(path), "source": src, "area": area,
                           "split": split, "buildings": seen, "samples": n})

    def building(self, feature: Any, epsg: int | None, src: str, area: str, split: str,
                 path: str) -> None:
        self.stats["buildings_read"] += 1
        key = (area, feature.id)
        if key in self.seen:  # e.g. two PLATEAU releases of one mesh: keep the first
            return self.skip("duplicate", feature.id, path)
        self.seen.add(key)
        try:
            mesh = mesh_from_feature(feature, min_lod=2)
        except (ValueError, IndexError, KeyError, TypeError):
            return self.skip("invalid_geometry", feature.id, path)
        if mesh is None or not len(mesh.faces):
            return self.skip("no_lod2", feature.id, path)
        prep = self.sample(feature, mesh, src, path)
        if isinstance(prep, str):
            return self.skip(prep, feature.id, path)
        image, has_image = self.image(prep, epsg)
        self.stats["degenerate_dropped"] += prep.dropped
        self.stats["reoriented"] += prep.reoriented
        self.stats["clipped"] += prep.clipped
        self.stats["with_image" if has_image else "without_image"] += 1
        self.writers[split].add(tokens=prep.tokens, prompt_len=prep.prompt_len, box=prep.box,
                                image=image, has_image=has_image, id=feature.id, source=src,
                                area=area, n_faces=prep.n_faces)
        self.counts[split][src] += 1

    def sample(self, feature: Any, mesh: Any, src: str, path: str) -> Prepared | str:
        """The building's sample, or why it is skipped: :func:`check_mesh`, tokens and the
        triangle cap (:func:`prepare`), then the validator (unless ``--validate minimal``),
        then, for a building it rejects, a repair (:meth:`repair`)."""
        reason = check_mesh(mesh)
        prep = prepare(mesh, self.tok, self.cap) if reason is None else reason
        if isinstance(prep, str) or self.opts.validate == "minimal":
            return prep
        errors = self.validator_errors(feature)
        if errors is None:
            return prep
        codes = sorted({int(e["code"]) for e in errors})
        self.codes_seen.update(codes)
        fatal = self.fatal(codes, mesh)
        if not fatal:
            return prep
        fixed = self.repair(feature, errors)
        prep = prepare(fixed[1], self.tok, self.cap) if isinstance(fixed, tuple) else fixed
        if isinstance(prep, str):
            self.codes_fatal.update(fatal)
            self.repair_failed[prep if isinstance(fixed, tuple) else fixed] += 1
            return "invalid_geometry"
        self.record_repair(fixed[0], fatal, src, path)
        return prep

    def record_repair(self, fix: Any, fatal: list[int], src: str, path: str) -> None:
        """Count a repaired building that became a sample, and list it in the manifest."""
        self.repair_counts["buildings"] += 1
        self.repair_counts["t_junction_vertices"] += fix.t_junctions
        self.repair_counts["repaired_holes"] += fix.n_holes
        self.repair_holes.update(fix.holes)
        self.repair_sources[src] += 1
        self.repair_codes.update(fatal)
        self.repaired.append({"id": fix.feature.id, "file": shareable_name(path), "codes": fatal,
                              "t_junction_vertices": fix.t_junctions, "holes": fix.holes})

    def fatal(self, codes: list[int], mesh: Any) -> list[int]:
        """The codes that skip a building in this build's mode.

        A shell oriented inward throughout (negative volume) is wrongly oriented to the
        validator (405), but :func:`prepare` flips it, so 405 alone does not skip it.
        """
        inverted = volume_ratio(mesh) < 0
        return [c for c in fatal_codes(codes, self.opts.validate)
                if not (inverted and c == WRONG_ORIENTATION)]

    def validator_errors(self, feature: Feature) -> list[dict[str, Any]] | None:
        """The validator's errors; None (counted) when it crashes."""
        try:
            return validation_errors(feature)
        except Exception as e:  # noqa: BLE001 - a validator crash must not stop the build
            self.stats["validator_failures"] += 1
            self.validator_note = f"{type(e).__name__}: {e}"[:200]
            return None

    def repair(self, feature: Any, errors: list[dict[str, Any]]) -> str | tuple[Any, Any]:
        """(the repair, its mesh) of a building the validator rejects, or why there is none.

        :func:`cityweaver.geometry.repair.repair_feature` splits T-junctions and fills
        openings bounded by one loop in the geometries the validator found open (302: only
        shells whose polygons are all valid are tested, so no other geometry can be known to
        be mended by it); the repaired building is kept only when it passes
        :func:`check_mesh` and the validator finds no fatal error in it *and* no polygon error
        (1xx-2xx) in a repaired geometry, whose shells would otherwise go unchecked.
        """
        self.repair_tried += 1
        try:
            open_shells = {(e.get("object"), e.get("geometry"))
                           for e in errors if e["code"] == SHELL_NOT_CLOSED}
            fix = repair_feature(feature, open_shells)
            mesh = mesh_from_feature(fix.feature, min_lod=2) if fix.changed else None
        except (ValueError, IndexError, KeyError, TypeError):
            return "repair_error"
        if mesh is None or not len(mesh.faces):
            return "nothing_to_repair"
        if check_mesh(mesh) is not None:
            return "minimal_check"
        after = self.validator_errors(fix.feature)
        if after is None:
            return "validator_failure"
        if self.fatal(sorted({int(e["code"]) for e in after}), mesh):
            return "still_invalid"
        changed = set(fix.geometries)
        if any(int(e["code"]) < 300 and (e.get("object"), e.get("geometry")) in changed
               for e in after):
            return "polygon_errors"
        return fix, mesh

    def image(self, prep: Prepared, epsg: int | None) -> tuple[np.ndarray, bool]:
        s = self.opts.image_size
        if self.index is None:
            return np.zeros((s, s, 3), np.uint8), False
        return building_crop(self.index, prep.footprint, _crs(epsg), s, self.opts.margin,
                             self.opts.mask_outside)


@functools.lru_cache(maxsize=32)
def _crs(epsg: int | None) -> Any:
    return parse_crs(epsg)


def build_dataset(inputs: Sequence[str | Path], out_dir: str | Path,
                  opts: BuildOptions | None = None) -> dict[str, Any]:
    """Build a dataset from every LoD2 building of ``inputs``; returns the manifest."""
    opts = opts or BuildOptions()
    if not 0.0 < opts.split <= 1.0:
        raise InputError(f"--split must be in (0, 1], not {opts.split}")
    files = expand_inputs(inputs)
    return build_in_place(out_dir, lambda tmp: _build_into(files, tmp, opts))


def build_in_place(out_dir: str | Path, build: Callable[[Path], dict[str, Any]]
                   ) -> dict[str, Any]:
    """``build(tmp)`` into a hidden folder beside ``out_dir``, moved into place when it
    returns (its manifest); an interrupted or failed build leaves the old dataset (or
    nothing) behind, and a folder that is not a dataset is never replaced."""
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()) and not (out / "manifest.json").is_file():
        raise InputError("exists and is not a cityweaver dataset; choose another -o", str(out))
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".part", dir=out.parent))
    try:
        manifest = build(tmp)
        _replace_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return manifest


def _build_into(files: list[str], tmp: Path, opts: BuildOptions) -> dict[str, Any]:
    t0 = time.perf_counter()
    b = _Build(files, tmp, opts)
    for i, path in enumerate(files, 1):
        b.run_file(path)
        if opts.progress:
            done = sum(sum(c.values()) for c in b.counts.values())
            log.info(f"\rdataset: {i}/{len(files)} files, {done} samples, "
                     f"{sum(b.skipped.values())} skipped", end="")
    if opts.progress:
        log.info("")
    for w in b.writers.values():
        w.flush()
    manifest = _manifest(b, opts, time.perf_counter() - t0)
    with open(tmp / "manifest.json", "w", encoding="utf-8") as fh:
        json.dump(manifest, fh, indent=1, ensure_ascii=False)
        fh.write("\n")
    return manifest


def _manifest(b: _Build, opts: BuildOptions, seconds: float) -> dict[str, Any]:
    per_source: dict[str, dict[str, int]] = {}
    for split, c in b.counts.items():
        for src, n in c.items():
            per_source.setdefault(src, {"train": 0, "val": 0})[split] = n
    return {
        "cityweaver_dataset_version": CITYWEAVER_DATASET_VERSION,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "tokenizer": b.tok.config(),
        "max_faces": b.cap,
        "max_faces_rule": (f"at most {b.cap} triangles kept by the tokenizer (after its "
                           "degenerate and duplicate triangles are dropped): --max-faces "
                           f"{opts.max_faces}, never more than a context of {opts.max_len} tokens "
                           "holds (BOS + 9 a triangle + SEP + EOS)"),
        "split": {"train_share": opts.split, "by": "area (PLATEAU mesh code, else source file)",
                  "areas": b.splits},
        "image": {"size": opts.image_size, "channels": 3, "tiles": opts.images,
                  "margin": opts.margin, "mask_outside": opts.mask_outside,
                  "window": "north-up square on the NormBox xy centre, side = longer side "
                            "× (1 + 2 margin)", "min_coverage": MIN_COVERAGE},
        "counts": {"train": sum(b.counts["train"].values()), "val": sum(b.counts["val"].values()),
                   "per_source": per_source, "buildings_read": b.stats["buildings_read"],
                   "with_image": b.stats["with_image"],
                   "without_image": b.stats["without_image"],
                   "degenerate_triangles_dropped": b.stats["degenerate_dropped"],
                   "reoriented_inward_shells": b.stats["reoriented"],
                   "overhang_clipped": b.stats["clipped"]},
        "skipped": {r: b.skipped.get(r, 0) for r in SKIP_REASONS},
        "skipped_examples": b.skip_examples,
        "invalid_geometry_check": _validity_rule(opts.validate),
        "validation": {"mode": opts.validate, "error_codes_seen": _codes(b.codes_seen),
                       "error_codes_skipped": _codes(b.codes_fatal),
                       "validator_failures": b.stats["validator_failures"],
                       "last_validator_failure": b.validator_note},
        "repairs": _repairs(b),
        "sources": b.files,
        "failed_files": b.failed_files,
        "shards": {s: w.shards for s, w in b.writers.items()},
        "seconds": round(seconds, 1),
    }


def _repairs(b: _Build) -> dict[str, Any]:
    return {"rule": REPAIR_RULE.format(tol=T_JUNCTION_TOL), "tried": b.repair_tried,
            "buildings": b.repair_counts["buildings"],
            "buildings_per_source": dict(sorted(b.repair_sources.items())),
            "t_junction_vertices": b.repair_counts["t_junction_vertices"],
            "repaired_holes": b.repair_counts["repaired_holes"],
            "holes_by_type": dict(sorted(b.repair_holes.items())),
            "error_codes_repaired": _codes(b.repair_codes),
            "not_repaired": dict(sorted(b.repair_failed.items())),
            "repaired": b.repaired}


def _codes(c: Counter) -> dict[str, int]:
    return {str(k): v for k, v in sorted(c.items())}


def _validity_rule(mode: str) -> str:
    base = ("finite, has wall and roof faces, enclosed volume in "
            f"{VOLUME_RATIO[0]}..{VOLUME_RATIO[1]} x ground area x height")
    if mode == "minimal":
        return f"minimal check only ({mode}): {base}"
    which = "any error" if mode == "strict" else "shell/solid errors 3xx-4xx"
    return f"{base}; and cityweaver.quality.validate reports no {which}"


def _replace_dir(tmp: Path, out: Path) -> None:
    """Move the finished build into place; an old dataset there is removed after."""
    if out.exists():
        old = out.with_name(f".{out.name}.old-{os.getpid()}")
        os.replace(out, old)
        os.replace(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, out)
