"""Training data: every LoD2 building tokenised, with its image crop, in compact shards.

Layout (``docs/ARCHITECTURE.md`` "Datasets")::

    DATASET_DIR/manifest.json
    DATASET_DIR/train/shard-00000.npz ...
    DATASET_DIR/val/shard-00000.npz ...

Each shard holds n samples: ``tokens`` int32 (concatenated), ``offsets`` int64 (n+1),
``prompt_len`` int32, ``box`` float64 (n, 6), ``image`` uint8 (n, S, S, 3), ``has_image`` bool,
``id`` <U96, ``source`` <U32, ``area`` <U64, and ``n_faces`` int32 (n, 4) = floor, wall, roof,
other triangles kept (so augmentation can re-sort the groups exactly). Written with
``np.savez_compressed``, read with ``allow_pickle=False``.

The split is by *area*, never by building: an area is the mesh code of a PLATEAU file (both
releases of one mesh fall together) or the source file otherwise. Areas are assigned per source
in a fixed hash order, greedily, until validation holds ``1 - split`` of the source's LoD2
buildings (counted by a quick scan of the files for LoD2 markers before the build), so
neighbouring buildings never straddle train and validation.

Building a dataset streams: one building in memory at a time plus one open shard per split, so
memory does not grow with the corpus. The whole dataset is built in a temporary folder beside
the target and renamed into place at the end, so a failed run leaves nothing half-written.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import re
import shutil
import sys
import tempfile
import time
import warnings
import zlib
from collections import Counter
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cityweaver.geo import meshcode
from cityweaver.errors import InputError
from cityweaver.data.tokenizer import GROUND, OTHER, PAD, ROOF, WALL, MeshTokenizer, NormBox

CITYWEAVER_DATASET_VERSION = 1
SHARD_SIZE = 512
MAX_SKIP_EXAMPLES = 40  # per skip reason, so that rare reasons are not crowded out
ID_LEN, SOURCE_LEN, AREA_LEN = 96, 32, 64
BUILDING_SUFFIXES = (".gml", ".xml", ".zip", ".json", ".jsonl", ".cjseq")
# path keywords → source label (first match wins); others fall back to the parent folder name
SOURCE_KEYWORDS = (("plateau", "PLATEAU"), ("nrw", "NRW"), ("citygml-de", "NRW"),
                   ("3dbag", "3DBAG"), ("rotterdam", "Rotterdam"), ("vienna", "Vienna"),
                   ("wien", "Vienna"), ("zurich", "Zürich"), ("zürich", "Zürich"),
                   ("denhaag", "DenHaag"), ("den_haag", "DenHaag"), ("citygml-nl", "NL"),
                   ("conformance", "conformance"))
SKIP_REASONS = ("no_lod2", "too_many_faces", "invalid_geometry", "no_footprint", "duplicate")
VALIDATE_MODES = ("shell", "strict", "minimal")
VOLUME_RATIO = (0.25, 1.5)  # minimal validity check: volume / (footprint area × height)
WRONG_ORIENTATION = 405  # val3dity: the shell is oriented inward throughout
SHELL_NOT_CLOSED = 302  # val3dity: the errors cityweaver.geometry.repair may mend
# the context of the tiny and small model configs (ModelConfig.max_len): a sample is
# BOS + 9 tokens a triangle + SEP + EOS, so at most (MAX_LEN - 3) // 9 = 227 triangles
MAX_LEN = 2048
SEQUENCE_OVERHEAD = 3


# ----- inputs, sources, areas -------------------------------------------------------------
def expand_inputs(inputs: Sequence[str | Path]) -> list[str]:
    """Building files of ``inputs``: files as given, folders searched recursively (sorted)."""
    out: list[str] = []
    for item in map(str, inputs):
        p = Path(item)
        if item == "-" or p.is_file():
            out.append(item)
        elif p.is_dir():
            found = sorted(str(f) for f in p.rglob("*") if f.is_file()
                           and f.suffix.lower() in BUILDING_SUFFIXES
                           and not f.name.endswith(".schema.json"))
            if not found:
                raise InputError("no CityGML or CityJSON files in this folder", item)
            out.extend(found)
        else:
            raise InputError("no such file or folder", item)
    return out


def source_label(path: str) -> str:
    """Which collection a file belongs to (PLATEAU, NRW, 3DBAG, Rotterdam, ...)."""
    low = path.lower().replace("\\", "/")
    for key, label in SOURCE_KEYWORDS:
        if key in low:
            return label
    if meshcode.code_from_name(Path(path).name):
        return "PLATEAU"
    return Path(path).parent.name or "stdin"


def area_of(path: str) -> str:
    """The split unit: a PLATEAU file's mesh code, else the source file itself."""
    code = meshcode.code_from_name(Path(path).name)
    src = source_label(path)
    if code and len(code) >= 6:
        return f"{src}/{code}"
    stem = Path(path).name.split(".")[0]
    return f"{src}/{Path(path).parent.name}/{stem}"[:AREA_LEN]


_LOD2_MARKERS = re.compile(rb'lod2Solid>|"lod"\s*:\s*"?2')


def lod2_weight(path: str) -> int:
    """A quick estimate of a file's LoD2 buildings: LoD2 solid / geometry markers in its
    bytes (read in blocks, flat memory); the file size in KiB where there is none to count
    (zips, stdin), so such files still weigh something."""
    if path == "-":
        return 0
    if path.lower().endswith(".zip"):
        return os.path.getsize(path) // 1024
    n, tail = 0, b""
    with open(path, "rb") as fh:
        while block := fh.read(1 << 23):
            buf = tail + block
            n += len(_LOD2_MARKERS.findall(buf))
            tail = buf[-32:]
            n -= len(_LOD2_MARKERS.findall(tail))  # counted again with the next block
    return n


def assign_splits(files: Sequence[str], split: float) -> dict[str, str]:
    """area → "train" | "val": per source, areas in hash order go to val until it holds
    ``1 - split`` of that source's LoD2 buildings (estimated by :func:`lod2_weight`); a source
    with a single area stays in train."""
    sizes: dict[str, dict[str, int]] = {}
    for f in files:
        size = lod2_weight(f)
        by_area = sizes.setdefault(source_label(f), {})
        by_area[area_of(f)] = by_area.get(area_of(f), 0) + size
    out: dict[str, str] = {}
    for areas in sizes.values():
        total = sum(areas.values())
        target = (1.0 - split) * total
        val = 0
        order = sorted(areas, key=lambda a: (zlib.crc32(a.encode()), a))
        for a in order:
            size = areas[a]
            take = size > 0 and len(areas) > 1 and val < target and (
                val + size <= 1.5 * target or (val == 0 and size <= 0.5 * total))
            out[a] = "val" if take else "train"
            val += size if take else 0
        if all(out[a] == "val" for a in areas):  # keep at least one training area
            out[order[0]] = "train"
    return out


# ----- one building -----------------------------------------------------------------------
@dataclasses.dataclass
class Prepared:
    tokens: np.ndarray
    prompt_len: int
    box: NormBox
    n_faces: np.ndarray  # (4,) floor, wall, roof, other kept
    dropped: int
    footprint: Any
    reoriented: bool = False
    clipped: bool = False  # a vertex beyond the box margin (roof overhang): clamped


def face_cap(max_faces: int | None, max_len: int = MAX_LEN) -> int:
    """Most triangles a sample may keep: ``max_faces`` where given, never more than the
    model's context ``max_len`` holds."""
    fit = (max_len - SEQUENCE_OVERHEAD) // 9
    return fit if max_faces is None else min(int(max_faces), fit)


def check_mesh(mesh: Any) -> str | None:
    """Why a LoD2 mesh cannot be a training sample, or None (the triangle count is checked
    after tokenising, in :func:`prepare`, on the triangles the tokenizer keeps).

    ``invalid_geometry`` is a minimal check until ``cityweaver.quality`` validates meshes:
    finite coordinates, wall and roof faces present, and an enclosed volume between
    ``VOLUME_RATIO`` × (footprint area × height). Exact edge matching is not used: real
    MultiSurfaces (Rotterdam, 3DBAG) have T-junctions that leave a third of their edges
    unpaired although the shell is closed; the divergence-theorem volume is insensitive to
    T-junctions but collapses for open or inconsistently oriented shells.
    """
    ft = np.asarray(mesh.face_type)
    if not (ft == GROUND).any():
        return "no_footprint"
    if not np.isfinite(mesh.vertices).all() or not (ft == ROOF).any() or not (ft == WALL).any():
        return "invalid_geometry"
    ratio = abs(volume_ratio(mesh))  # an inward-oriented shell is flipped in prepare()
    if not VOLUME_RATIO[0] <= ratio <= VOLUME_RATIO[1]:
        return "invalid_geometry"
    return None


def volume_ratio(mesh: Any) -> float:
    """Enclosed volume / (ground-face area × height): ~0.5–1 for real buildings."""
    t = np.asarray(mesh.vertices)[np.asarray(mesh.faces)]
    t = t - t.reshape(-1, 3).mean(axis=0)
    vol = np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0
    ground = t[np.asarray(mesh.face_type) == GROUND]
    d1, d2 = ground[:, 1, :2] - ground[:, 0, :2], ground[:, 2, :2] - ground[:, 0, :2]
    area = 0.5 * np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]).sum()
    height = float(np.ptp(t[..., 2]))
    return float(vol / max(area * height, 1e-9))


def validation_errors(feature: Any) -> list[dict[str, Any]] | None:
    """The errors ``cityweaver.quality.validate`` finds in the building, each with its
    ``code``, ``object`` and ``geometry`` (None: no validator installed)."""
    try:
        from cityweaver.quality.validate import validate_feature
    except ImportError:
        return None
    # the validator gets its own vertex array, so nothing it does can change the sample
    copy = dataclasses.replace(feature, vertices=np.array(feature.vertices, copy=True))
    rep = validate_feature(copy)
    return rep.errors if rep is not None else []


def validation_codes(feature: Any) -> list[int] | None:
    """Error codes ``cityweaver.quality.validate`` finds in the building (None: no validator)."""
    errors = validation_errors(feature)
    return None if errors is None else sorted({int(e["code"]) for e in errors})


def fatal_codes(codes: list[int], mode: str) -> list[int]:
    """The codes that make a building unusable: ``strict`` all; ``shell`` shell and solid
    errors (3xx-4xx: not closed, non-manifold, wrongly oriented, self-intersecting, ...) and
    not ring or polygon defects (1xx-2xx), which meshing absorbs, nor LoD2.0 findings (10xx),
    which are about quality rather than validity; ``minimal`` none."""
    if mode == "strict":
        return codes
    if mode == "shell":
        return [c for c in codes if 300 <= c < 1000]
    return []


def prepare(mesh: Any, tok: MeshTokenizer, cap: int | None = None) -> Prepared | str:
    """Tokenise a checked mesh; a skip reason when quantisation leaves no floor or no body,
    or when more than ``cap`` triangles are left after the tokenizer's degenerate and
    duplicate triangles are dropped (:func:`face_cap`; None: the model's context)."""
    from cityweaver.geometry import footprint

    reoriented = volume_ratio(mesh) < 0
    if reoriented:  # a closed shell oriented inward (e.g. japanese.city.json): face outward
        mesh = dataclasses.replace(mesh, faces=np.asarray(mesh.faces)[:, [0, 2, 1]])
    enc = tok.encode_mesh(mesh)
    tris = np.asarray(mesh.vertices)[np.asarray(mesh.faces)]
    clipped = bool((np.abs(enc.box.normalise(tris)) > 1.0).any())
    if int(enc.n_groups.sum()) > (face_cap(None) if cap is None else cap):
        return "too_many_faces"
    nf = (enc.prompt_len - 2) // 9
    if nf == 0 or len(enc.ids) - enc.prompt_len - 1 == 0:
        return "invalid_geometry"
    fp = footprint(mesh)
    if fp.is_empty:
        return "no_footprint"
    return Prepared(enc.ids, enc.prompt_len, enc.box, enc.n_groups.astype(np.int32),
                    enc.dropped, fp, reoriented, clipped)


REPAIR_RULE = (
    "buildings skipped as invalid_geometry are repaired where possible "
    "(cityweaver.geometry.repair): T-junctions split (a vertex lying within {tol} m of a "
    "neighbour's unpaired edge is inserted into that edge; no coordinate changes), then each opening bounded by one loop of unpaired edges closed by "
    "one polygon (the loop reversed: GroundSurface facing down at the base, WallSurface near "
    "vertical, RoofSurface facing up, OuterFloorSurface facing down above the base); kept "
    "only when the repaired building passes the minimal check and the validator finds no "
    "skipping error in it and no polygon error in a repaired geometry")


# ----- shards -------------------------------------------------------------------------------
class ShardWriter:
    """Accumulates samples of one split and writes them as numbered compressed shards."""

    def __init__(self, folder: Path, image_size: int, shard_size: int = SHARD_SIZE):
        self.folder = folder
        self.image_size = image_size
        self.shard_size = shard_size
        self.shards: list[dict[str, Any]] = []
        self._rows: list[dict[str, Any]] = []

    def add(self, **row: Any) -> None:
        self._rows.append(row)
        if len(self._rows) >= self.shard_size:
            self.flush()

    def flush(self) -> None:
        if not self._rows:
            return
        rows, self._rows = self._rows, []
        s = self.image_size
        tokens = [np.asarray(r["tokens"], dtype=np.int32) for r in rows]
        arrays = {
            "tokens": np.concatenate(tokens),
            "offsets": np.concatenate([[0], np.cumsum([len(t) for t in tokens])]).astype(np.int64),
            "prompt_len": np.array([r["prompt_len"] for r in rows], dtype=np.int32),
            "box": np.stack([r["box"].to_array() for r in rows]).astype(np.float64),
            "image": np.stack([r["image"] for r in rows]).astype(np.uint8).reshape(-1, s, s, 3),
            "has_image": np.array([r["has_image"] for r in rows], dtype=bool),
            "id": np.array([r["id"][:ID_LEN] for r in rows], dtype=f"<U{ID_LEN}"),
            "source": np.array([r["source"][:SOURCE_LEN] for r in rows], dtype=f"<U{SOURCE_LEN}"),
            "area": np.array([r["area"][:AREA_LEN] for r in rows], dtype=f"<U{AREA_LEN}"),
            "n_faces": np.stack([r["n_faces"] for r in rows]).astype(np.int32),
        }
        self.folder.mkdir(parents=True, exist_ok=True)
        name = f"shard-{len(self.shards):05d}.npz"
        with open(self.folder / name, "wb") as fh:  # the whole folder is renamed at the end
            np.savez_compressed(fh, **arrays)
        self.shards.append({"file": f"{self.folder.name}/{name}", "n": len(rows)})


# ----- building a dataset -------------------------------------------------------------------
@dataclasses.dataclass
class BuildOptions:
    images: str | None = None
    images_crs: str | None = None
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
        from cityweaver.imagery.tiles import TileIndex

        self.opts = opts
        self.tok = MeshTokenizer(opts.bins, opts.mode)
        self.splits = assign_splits(files, opts.split)
        self.index = TileIndex(Path(opts.images), crs=opts.images_crs) if opts.images else None
        self.writers = {s: ShardWriter(tmp / s, opts.image_size, opts.shard_size)
                        for s in ("train", "val")}
        self.counts: dict[str, Counter] = {"train": Counter(), "val": Counter()}
        self.skipped: Counter = Counter()
        self.skip_examples: list[dict[str, str]] = []
        self.files: list[dict[str, Any]] = []
        self.failed_files: list[dict[str, str]] = []
        self.stats = Counter()
        self.codes_seen: Counter = Counter()
        self.seen: set[tuple[str, str]] = set()  # (area, id): ~100 bytes a building
        self.codes_fatal: Counter = Counter()
        self.validator_missing = False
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
            self.skip_examples.append({"id": fid, "file": path, "reason": reason})

    def run_file(self, path: str) -> None:
        from cityweaver.io.inputs import open_buildings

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
            self.failed_files.append({"file": path, "error": str(e)})
            warnings.warn(f"skipped {e}", stacklevel=2)
        n = sum(self.counts[split].values()) - before
        self.files.append({"file": path, "source": src, "area": area, "split": split,
                           "buildings": seen, "samples": n})

    def building(self, feature: Any, epsg: int | None, src: str, area: str, split: str,
                 path: str) -> None:
        from cityweaver.geometry import mesh_from_feature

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
        self.repaired.append({"id": fix.feature.id, "file": path, "codes": fatal,
                              "t_junction_vertices": fix.t_junctions, "holes": fix.holes})

    def fatal(self, codes: list[int], mesh: Any) -> list[int]:
        """The codes that skip a building in this build's mode.

        A shell oriented inward throughout (negative volume) is wrongly oriented to the
        validator (405), but :func:`prepare` flips it, so 405 alone does not skip it.
        """
        inverted = volume_ratio(mesh) < 0
        return [c for c in fatal_codes(codes, self.opts.validate)
                if not (inverted and c == WRONG_ORIENTATION)]

    def validator_errors(self, feature: Any) -> list[dict[str, Any]] | None:
        """The validator's errors; None (counted) when it is missing or crashes."""
        try:
            errors = validation_errors(feature)
        except Exception as e:  # noqa: BLE001 - a validator crash must not stop the build
            self.stats["validator_failures"] += 1
            self.validator_note = f"{type(e).__name__}: {e}"[:200]
            return None
        if errors is None:
            self.validator_missing = True
        return errors

    def repair(self, feature: Any, errors: list[dict[str, Any]]) -> str | tuple[Any, Any]:
        """(the repair, its mesh) of a building the validator rejects, or why there is none.

        :func:`cityweaver.geometry.repair.repair_feature` splits T-junctions and fills
        openings bounded by one loop in the geometries the validator found open (302: only
        shells whose polygons are all valid are tested, so no other geometry can be known to
        be mended by it); the repaired building is kept only when it passes
        :func:`check_mesh` and the validator finds no fatal error in it *and* no polygon error
        (1xx-2xx) in a repaired geometry, whose shells would otherwise go unchecked.
        """
        from cityweaver.geometry import mesh_from_feature
        from cityweaver.geometry.repair import repair_feature

        self.repair_tried += 1
        try:
            fix = repair_feature(feature, {(e.get("object"), e.get("geometry"))
                                           for e in errors if e["code"] == SHELL_NOT_CLOSED})
            mesh = mesh_from_feature(fix.feature, min_lod=2) if fix.changed else None
        except (ValueError, IndexError, KeyError, TypeError):
            return "repair_error"
        if mesh is None or not len(mesh.faces):
            return "nothing_to_repair"
        if check_mesh(mesh) is not None:
            return "minimal_check"
        errors = self.validator_errors(fix.feature)
        if errors is None:
            return "no_validator"
        if self.fatal(sorted({int(e["code"]) for e in errors}), mesh):
            return "still_invalid"
        changed = set(fix.geometries)
        if any(int(e["code"]) < 300 and (e.get("object"), e.get("geometry")) in changed
               for e in errors):
            return "polygon_errors"
        return fix, mesh

    def image(self, prep: Prepared, epsg: int | None) -> tuple[np.ndarray, bool]:
        s = self.opts.image_size
        if self.index is None:
            return np.zeros((s, s, 3), np.uint8), False
        from cityweaver.imagery.crop import building_crop

        return building_crop(self.index, prep.footprint, _crs(epsg), s, self.opts.margin,
                             self.opts.mask_outside)


@functools.lru_cache(maxsize=32)
def _crs(epsg: int | None) -> Any:
    from cityweaver.imagery.tiles import parse_crs

    return parse_crs(epsg)


def build_dataset(inputs: Sequence[str | Path], out_dir: str | Path,
                  opts: BuildOptions | None = None) -> dict[str, Any]:
    """Build a dataset from every LoD2 building of ``inputs``; returns the manifest."""
    opts = opts or BuildOptions()
    if not 0.0 < opts.split <= 1.0:
        raise InputError(f"--split must be in (0, 1], not {opts.split}")
    files = expand_inputs(inputs)
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()) and not (out / "manifest.json").is_file():
        raise InputError("exists and is not a cityweaver dataset; choose another -o", str(out))
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".part", dir=out.parent))
    try:
        manifest = _build_into(files, tmp, opts)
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
            print(f"\rdataset: {i}/{len(files)} files, {done} samples, "
                  f"{sum(b.skipped.values())} skipped", end="", file=sys.stderr, flush=True)
    if opts.progress:
        print(file=sys.stderr)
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
    from cityweaver.imagery.crop import MIN_COVERAGE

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
        "invalid_geometry_check": _validity_rule(opts.validate, b.validator_missing),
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
    from cityweaver.geometry.repair import T_JUNCTION_TOL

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


def _validity_rule(mode: str, missing: bool) -> str:
    base = ("finite, has wall and roof faces, enclosed volume in "
            f"{VOLUME_RATIO[0]}..{VOLUME_RATIO[1]} x ground area x height")
    if mode == "minimal" or missing:
        return f"minimal check only ({'no validator installed' if missing else mode}): {base}"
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


# ----- loading ------------------------------------------------------------------------------
@dataclasses.dataclass
class Sample:
    """One training sample: tokens (L,) int64, image (S, S, 3) uint8, box (6,) float64."""

    tokens: Any
    prompt_len: int
    image: Any
    has_image: bool
    box: Any
    id: str


def read_manifest(dataset_dir: str | Path) -> dict[str, Any]:
    path = Path(dataset_dir) / "manifest.json"
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError("not a cityweaver dataset (no manifest.json)", str(dataset_dir)) from None
    except json.JSONDecodeError as e:
        raise InputError(f"malformed manifest: {e.msg}", str(path), e.lineno) from None
    version = manifest.get("cityweaver_dataset_version")
    if version != CITYWEAVER_DATASET_VERSION:
        raise InputError(f"dataset version {version!r}; this cityweaver reads version "
                         f"{CITYWEAVER_DATASET_VERSION} (rebuild it)", str(path))
    return manifest


def read_shard(path: str | Path) -> dict[str, np.ndarray]:
    """All arrays of one shard (no pickle)."""
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


class ShardData:
    """A split of a dataset as a map-style dataset (``len``, ``[i]`` → :class:`Sample`)."""

    def __init__(self, dataset_dir: str | Path, split: str, augment: bool = False):
        if split not in ("train", "val"):
            raise ValueError(f"split is 'train' or 'val', not {split!r}")
        self.dir = Path(dataset_dir)
        self.manifest = read_manifest(self.dir)
        self.tokenizer = MeshTokenizer.from_config(self.manifest["tokenizer"])
        self.margin = float(self.manifest["image"].get("margin", 0.1))
        self.augment = augment
        self.split = split
        shards = self.manifest["shards"].get(split, [])
        self._files = [self.dir / s["file"] for s in shards]
        self._ends = np.cumsum([int(s["n"]) for s in shards]).astype(np.int64)
        self._cache: dict[int, dict[str, np.ndarray]] = {}

    def __len__(self) -> int:
        return int(self._ends[-1]) if len(self._ends) else 0

    def _shard(self, k: int) -> dict[str, np.ndarray]:
        if k not in self._cache:
            self._cache[k] = read_shard(self._files[k])
        return self._cache[k]

    def raw(self, i: int) -> tuple[np.ndarray, int, np.ndarray, bool, np.ndarray, str, np.ndarray]:
        """(tokens, prompt_len, image, has_image, box, id, n_faces) of sample ``i`` as numpy."""
        if not 0 <= i < len(self):
            raise IndexError(i)
        k = int(np.searchsorted(self._ends, i, side="right"))
        j = i - (int(self._ends[k - 1]) if k else 0)
        s = self._shard(k)
        a, b = s["offsets"][j], s["offsets"][j + 1]
        return (s["tokens"][a:b].astype(np.int64), int(s["prompt_len"][j]), s["image"][j],
                bool(s["has_image"][j]), s["box"][j], str(s["id"][j]), s["n_faces"][j])

    def __getitem__(self, i: int) -> Sample:
        import torch

        tokens, pl, image, has_image, box, sid, n_faces = self.raw(int(i))
        if self.augment:
            angle = float(torch.rand(()) * 2 * np.pi)
            mirror = bool(torch.rand(()) < 0.5)
            tokens, pl, image, box = rotate_sample(self.tokenizer, tokens, box, image,
                                                   has_image, n_faces, angle, self.margin,
                                                   mirror)
        return Sample(torch.from_numpy(np.ascontiguousarray(tokens)), pl,
                      torch.from_numpy(np.array(image)), has_image,
                      torch.from_numpy(np.asarray(box, dtype=np.float64)), sid)


def rotate_sample(tok: MeshTokenizer, tokens: np.ndarray, box: np.ndarray, image: np.ndarray,
                  has_image: bool, n_faces: np.ndarray, angle: float, margin: float = 0.1,
                  mirror: bool = False) -> tuple[np.ndarray, int, np.ndarray, np.ndarray]:
    """Rotate a sample by ``angle`` (radians, counter-clockwise) about the box centre, after
    mirroring it (x → -x about the centre) when ``mirror``.

    The mesh is decoded, transformed and re-encoded (new box from the transformed floor); the
    image is mirrored and rotated the same way about its centre and shifted so its centre is
    the new box centre, keeping its original scale (metres per pixel). Mirroring doubles the
    distinct shapes the model sees (rotation alone left it memorising the training
    buildings); triangles are re-wound so that faces still point outwards.
    """
    nb = NormBox.from_array(box)
    dec = tok.decode(tokens, nb)
    cx, cy = nb.center_xy
    c, s = np.cos(angle), np.sin(angle)
    t = dec.triangles.copy()
    if mirror:
        t[..., 0] = 2 * cx - t[..., 0]
        t = t[:, [0, 2, 1]]
        image = np.ascontiguousarray(image[:, ::-1]) if has_image else image
    x, y = t[..., 0] - cx, t[..., 1] - cy
    t[..., 0], t[..., 1] = cx + c * x - s * y, cy + s * x + c * y
    nf, nw, nr, no = (int(v) for v in n_faces)
    types = np.concatenate([np.full(nf, GROUND), np.full(nw, WALL), np.full(nr, ROOF),
                            np.full(no, OTHER)])
    if len(types) != len(t):  # older shards or a mismatch: classify the body as roof
        types = np.where(dec.part == 0, GROUND, ROOF)
    enc = tok.encode_triangles(t, types)
    if has_image:
        image = _rotate_image(image, angle, nb, enc.box, margin)
    return enc.ids, enc.prompt_len, image, enc.box.to_array()


def _rotate_image(image: np.ndarray, angle: float, old: NormBox, new: NormBox,
                  margin: float) -> np.ndarray:
    from PIL import Image

    size = image.shape[0]
    side = max(old.xmax - old.xmin, old.ymax - old.ymin, 1e-3) * (1 + 2 * margin)
    px = side / size
    (ox, oy), (nx, ny) = old.center_xy, new.center_xy
    border = np.concatenate([image[0], image[-1], image[:, 0], image[:, -1]])
    fill = tuple(int(v) for v in np.median(border, axis=0))  # the ground around the building
    out = Image.fromarray(image).rotate(np.degrees(angle), resample=Image.Resampling.BILINEAR,
                                        translate=(-(nx - ox) / px, (ny - oy) / px),
                                        fillcolor=fill)
    return np.asarray(out)


@functools.lru_cache(maxsize=1)
def _torch_dataset_class() -> type:
    import torch.utils.data

    class ShardDataset(ShardData, torch.utils.data.Dataset):
        """A dataset split as a ``torch.utils.data.Dataset`` of :class:`Sample`."""

    return ShardDataset


def load_split(dataset_dir: str | Path, split: str, augment: bool = False) -> Any:
    """The ``train`` or ``val`` split as a torch Dataset of :class:`Sample`.

    ``augment``: each access rotates the sample by a random angle about z (mesh, footprint
    and image alike).
    """
    return _torch_dataset_class()(dataset_dir, split, augment)


def collate(samples: Sequence[Sample], pad: int = PAD) -> dict[str, Any]:
    """Batch samples: ``tokens`` (B, L) padded with PAD, ``loss_mask`` (B, L) true on target
    tokens (after the prompt, EOS included), ``image`` (B, 3, S, S) float in [0, 1],
    ``has_image`` (B,), ``box`` (B, 6), ``prompt_len`` (B,), ``id`` list."""
    import torch

    n = max(len(s.tokens) for s in samples)
    tokens = torch.full((len(samples), n), pad, dtype=torch.long)
    mask = torch.zeros((len(samples), n), dtype=torch.bool)
    for i, s in enumerate(samples):
        tokens[i, : len(s.tokens)] = s.tokens
        mask[i, s.prompt_len: len(s.tokens)] = True
    images = torch.stack([s.image for s in samples]).permute(0, 3, 1, 2).float() / 255.0
    return {"tokens": tokens, "loss_mask": mask, "image": images,
            "has_image": torch.tensor([s.has_image for s in samples]),
            "box": torch.stack([s.box for s in samples]),
            "prompt_len": torch.tensor([s.prompt_len for s in samples]),
            "id": [s.id for s in samples]}


def iter_samples(dataset_dir: str | Path, split: str) -> Iterator[tuple[np.ndarray, ...]]:
    """Every sample of a split as numpy tuples (see :meth:`ShardData.raw`), no torch needed."""
    data = ShardData(dataset_dir, split)
    for i in range(len(data)):
        yield data.raw(i)


__all__ = [
    "CITYWEAVER_DATASET_VERSION",
    "BuildOptions",
    "Sample",
    "ShardData",
    "area_of",
    "assign_splits",
    "build_dataset",
    "check_mesh",
    "collate",
    "expand_inputs",
    "iter_samples",
    "load_split",
    "read_manifest",
    "read_shard",
    "rotate_sample",
    "source_label",
    "volume_ratio",
]
