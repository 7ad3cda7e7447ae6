"""The roof dataset: per LoD2 building, styled crops, footprint channels, its height map and
roof labels, in numpy shards (no pickle) with a manifest.

Every input is read as a user without its LoD2 would hold it
(:func:`cityweaver.geometry.strip.strip_lod2`): the generator's own inputs
(:func:`cityweaver.geometry.targets.building_input`) give the footprint, ground and height the
sample is encoded with (:mod:`cityweaver.data.roof_inputs`), exactly as generation will. The
ground truth gives:

- ``target``: its roof height above the ground over the input height, per crop pixel, and
  ``top``: its highest point above the ground over the input height (exact, from the solid);
- labels: the best roof structure fitted to its own height map
  (:func:`cityweaver.geometry.roof_fit.fit_roofs`): the main kind, the ridge axis, one or two
  levels, and that fit's RMSE (the representation's ceiling on this building).

Images: ``styles`` crops per building rendered from the ground truth around it
(:mod:`cityweaver.imagery.window`): training buildings in styles drawn from the ``train``
family, validation buildings once in a ``train`` style and once in the ``unseen`` style; or,
with ``images``, one crop cut from real tiles. Validation is held out by area with the mesh
dataset's rule (:func:`cityweaver.data.splits.assign_splits`).
"""

from __future__ import annotations

import json
import time
import zlib
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cityweaver import log
from cityweaver.data.build import build_in_place
from cityweaver.data.roof_inputs import MARGIN, SIZE, roof_input, window_of
from cityweaver.data.shards import manifest_kind, read_any_manifest, read_shard
from cityweaver.data.splits import assign_splits
from cityweaver.errors import InputError
from cityweaver.geo.areas import area_of, source_label
from cityweaver.geometry import SURFACE_GROUND
from cityweaver.geometry.footprint import FootprintError, clean_footprint
from cityweaver.geometry.mesh import mesh_from_geometry, pick_geometry
from cityweaver.geometry.raster import surface_heights
from cityweaver.geometry.roof_fit import fit_roofs
from cityweaver.geometry.roof_primitives import KINDS
from cityweaver.geometry.roof_types import PITCHED_SHARE, PITCHED_TILT_DEG, is_pitched
from cityweaver.geometry.strip import strip_lod2
from cityweaver.geometry.targets import building_input, generation_targets
from cityweaver.imagery.crop import CropWindow, crop
from cityweaver.imagery.render import collect_scenes
from cityweaver.imagery.sources import open_tiles
from cityweaver.imagery.style import random_style
from cityweaver.imagery.tiles import parse_crs
from cityweaver.imagery.window import SceneIndex, render_window
from cityweaver.io.features import Feature
from cityweaver.io.files import expand_inputs
from cityweaver.io.inputs import open_buildings
from cityweaver.io.names import shareable_name

ROOF_DATASET_VERSION = 1
LABEL_SIZE = 64       # pixels of the ground-truth height map the labels are fitted on
SHARD_SIZE = 512
SKIP_REASONS = ("no_lod2", "unusable_input", "bad_footprint", "no_roof_fit")
TEXT = "<U96"


@dataclass(frozen=True)
class RoofBuildOptions:
    styles: int = 2          # crops per building (validation: one train style, one unseen)
    size: int = SIZE
    split: float = 0.8
    seed: int = 0
    images: str | None = None  # real tiles: one crop each from them instead of renders
    zoom: int | None = None    # XYZ folders: the zoom level read (default: the highest)
    height: str = "attribute"  # what height the generator is given (geometry.strip)
    jobs: int = 1              # worker processes, one file at a time each
    progress: bool = True


@dataclass
class _Shards:
    folder: Path
    rows: list[dict[str, Any]] = field(default_factory=list)
    written: list[str] = field(default_factory=list)

    def add(self, row: dict[str, Any]) -> None:
        self.rows.append(row)
        if len(self.rows) >= SHARD_SIZE:
            self.flush()

    def flush(self) -> None:
        if not self.rows:
            return
        name = f"shard-{len(self.written):05d}.npz"
        self.folder.mkdir(parents=True, exist_ok=True)
        save: Any = np.savez_compressed  # numpy's stub reads the names as its flags
        save(self.folder / name, **_stack(self.rows))
        self.written.append(name)
        self.rows = []


def _stack(rows: list[dict[str, Any]]) -> dict[str, np.ndarray]:
    out = {k: np.stack([r[k] for r in rows]) for k in ("image", "mask", "dist", "target",
                                                      "scalars")}
    for k in ("kind", "axis", "levels"):
        out[k] = np.array([r[k] for r in rows], np.int8)
    out["pitched"] = np.array([r["pitched"] for r in rows], bool)
    for k in ("height", "ground", "fit_rmse", "top"):
        out[k] = np.array([r[k] for r in rows], np.float32)
    for k in ("id", "object", "area", "source", "roof_type", "fit_name"):
        out[k] = np.array([r[k] for r in rows], TEXT)
    return out


class _Build:
    def __init__(self, files: list[str], tmp: Path, opts: RoofBuildOptions) -> None:
        self.opts = opts
        self.splits = assign_splits(files, opts.split)
        self.shards = {s: _Shards(tmp / s) for s in ("train", "val")}
        self.counts: dict[str, Counter[str]] = {"train": Counter(), "val": Counter()}
        self.kinds: Counter[str] = Counter()
        self.skipped: Counter[str] = Counter()
        self.total_skipped: Counter[str] = Counter()
        self.files: list[dict[str, Any]] = []
        self.failed: list[str] = []
        self.tiles = (open_tiles(Path(opts.images), zoom=opts.zoom, warn=False)
                      if opts.images else None)

    def file_rows(self, path: str) -> tuple[list[dict[str, Any]], Counter[str], str | None]:
        """One file's samples (what a worker process computes), skip counts, failure."""
        self.skipped = Counter()
        split = self.splits[area_of(path)]
        try:
            stream = open_buildings([path])
            features = list(stream)
            scenes = collect_scenes([path])
        except InputError as e:  # one bad file does not stop the others
            return [], self.skipped, str(e)
        index = SceneIndex.of(scenes[0]) if scenes and scenes[0].buildings else None
        rows = [row for f in features for row in self._samples(f, stream.epsg, index, split)]
        return rows, self.skipped, None

    def add(self, path: str, rows: list[dict[str, Any]], skipped: Counter[str],
            failed: str | None) -> None:
        area, src = area_of(path), source_label(path)
        split = self.splits[area]
        self.total_skipped.update(skipped)
        if failed is not None:
            self.failed.append(failed)
            log.warn(f"skipped {failed}")
            return
        for row in rows:
            row.update(area=area, source=src)
            self.shards[split].add(row)
            self.counts[split][src] += 1
            self.kinds[KINDS[row["kind"]]] += 1
        self.files.append({"file": shareable_name(path), "area": area, "source": src,
                           "split": split, "samples": len(rows)})

    def _samples(self, feature: Feature, epsg: int | None, index: SceneIndex | None,
                 split: str) -> Iterator[dict[str, Any]]:
        stripped = strip_lod2(feature, self.opts.height)
        if stripped is None:
            self.skipped["no_lod2"] += 1
            return
        for oid in generation_targets(stripped):
            obj = feature.city_objects[oid]
            gi = pick_geometry(obj, 2)
            if gi is None:
                self.skipped["no_lod2"] += 1
                continue
            row = self._sample(feature, stripped, oid, obj, gi, epsg, index, split)
            if row is not None:
                yield row

    def _sample(self, feature: Feature, stripped: Feature, oid: str, obj: dict[str, Any],
                gi: int, epsg: int | None, index: SceneIndex | None, split: str
                ) -> dict[str, Any] | None:
        b = building_input(stripped, oid)
        if b.problem:
            self.skipped["unusable_input"] += 1
            return None
        try:
            fp = clean_footprint(b.usable()[0])
        except FootprintError:
            self.skipped["bad_footprint"] += 1
            return None
        gt = mesh_from_geometry(obj["geometry"][gi], feature.vertices)
        ground, height = float(b.ground_z or 0.0), float(b.height or 0.0)
        win = window_of(fp, MARGIN)
        tris = gt.vertices[gt.faces[np.asarray(gt.face_type) != SURFACE_GROUND]]
        x0, y1 = win.cx - win.side / 2, win.cy + win.side / 2
        z64 = surface_heights(tris, x0, y1, win.side / LABEL_SIZE, LABEL_SIZE)
        x, y = win.grid(LABEL_SIZE)
        inside = roof_input(fp, height, b.attributes, epsg, b.height_source, True, win,
                            LABEL_SIZE).mask
        fits = fit_roofs(fp, np.stack([x, y], -1), inside, z64)
        if not fits:
            self.skipped["no_roof_fit"] += 1
            return None
        best = fits[0]
        images = self._images(feature.id, oid, fp, win, epsg, index, split)
        inp = roof_input(fp, height, b.attributes, epsg, b.height_source, True, win,
                         self.opts.size, b.lod1_height)
        z = surface_heights(tris, x0, y1, win.side / self.opts.size, self.opts.size)
        return {
            "image": images, "mask": inp.mask.astype(np.uint8),
            "dist": inp.distance.astype(np.float16),
            "target": ((z - ground) / height).astype(np.float16), "scalars": inp.scalars,
            "kind": KINDS.index(best.kind), "axis": int(best.across),
            "levels": int(best.two_level), "pitched": is_pitched(gt), "height": height,
            "ground": ground, "fit_rmse": best.rmse, "fit_name": best.name,
            "top": (float(tris[..., 2].max()) - ground) / height,
            "id": feature.id, "object": oid,
            "roof_type": str((obj.get("attributes") or {}).get("roofType") or ""),
        }

    def _images(self, fid: str, oid: str, fp: Any, win: CropWindow, epsg: int | None,
                index: SceneIndex | None, split: str) -> np.ndarray:
        size = self.opts.size
        if self.tiles is not None:
            img, cover = crop(self.tiles, win, parse_crs(epsg) if epsg else None, size)
            return (img if cover >= 0.5 else np.zeros_like(img))[None]
        out = []
        rng = np.random.default_rng([self.opts.seed, zlib.crc32(f"{fid}/{oid}".encode())])
        for k in range(self.opts.styles):
            family = "train" if split == "train" or k == 0 else "unseen"
            style = random_style(rng, family)
            w = win
            if style.shift > 0:
                dx, dy = rng.normal(0.0, style.shift, 2)
                w = CropWindow(win.cx + float(dx), win.cy + float(dy), win.side)
            out.append(np.zeros((size, size, 3), np.uint8) if index is None else
                       render_window(index, w, size, style, self.opts.seed, f"{oid}/{k}"))
        return np.stack(out)


def build_roof_dataset(inputs: Sequence[str | Path], out_dir: str | Path,
                       opts: RoofBuildOptions | None = None) -> dict[str, Any]:
    """Build the roof dataset of every LoD2 building of ``inputs``; returns the manifest.

    Built beside ``out_dir`` and moved into place when complete, so an interrupted build
    leaves the old dataset (or nothing) behind.
    """
    opts = opts or RoofBuildOptions()
    if not 0.0 < opts.split <= 1.0:
        raise InputError(f"--split must be in (0, 1], not {opts.split}")
    if opts.styles < 1 or (opts.images is None and opts.styles < 1):
        raise InputError(f"--styles must be at least 1, not {opts.styles}")
    files = expand_inputs(inputs)
    return build_in_place(out_dir, lambda tmp: _build_into(files, tmp, opts))


def _build_into(files: list[str], tmp: Path, opts: RoofBuildOptions) -> dict[str, Any]:
    t0 = time.perf_counter()
    b = _Build(files, tmp, opts)
    for i, (path, result) in enumerate(zip(files, _results(b, files), strict=True), 1):
        b.add(path, *result)
        if opts.progress:
            done = sum(sum(c.values()) for c in b.counts.values())
            log.info(f"\rdataset: {i}/{len(files)} files, {done} samples", end="")
    if opts.progress:
        log.info("")
    for s in b.shards.values():
        s.flush()
    manifest = _manifest(b, time.perf_counter() - t0)
    (tmp / "manifest.json").write_text(json.dumps(manifest, indent=1, ensure_ascii=False)
                                       + "\n", encoding="utf-8")
    return manifest


_WORKER: _Build | None = None


def _init_worker(b: _Build) -> None:
    global _WORKER
    _WORKER = b


def _work(path: str) -> tuple[list[dict[str, Any]], Counter[str], str | None]:
    assert _WORKER is not None
    return _WORKER.file_rows(path)


def _results(b: _Build, files: list[str]) -> Iterator[tuple[list[dict[str, Any]],
                                                            Counter[str], str | None]]:
    """Each file's rows in input order: in this process, or from ``jobs`` workers."""
    if b.opts.jobs <= 1 or len(files) < 2:
        yield from (b.file_rows(p) for p in files)
        return
    import multiprocessing as mp

    with mp.get_context("fork").Pool(b.opts.jobs, _init_worker, (b,)) as pool:
        yield from pool.imap(_work, files)


def _manifest(b: _Build, seconds: float) -> dict[str, Any]:
    per_source: dict[str, dict[str, int]] = {}
    for split, c in b.counts.items():
        for src, n in c.items():
            per_source.setdefault(src, {"train": 0, "val": 0})[split] = n
    return {
        "kind": "roof", "roof_dataset_version": ROOF_DATASET_VERSION,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "options": asdict(b.opts),
        "encoding": {"size": b.opts.size, "margin": MARGIN, "label_size": LABEL_SIZE,
                     "kinds": list(KINDS), "pitched": f"over {PITCHED_SHARE:.0%} of the roof "
                     f"area tilts more than {PITCHED_TILT_DEG}°"},
        "split": {"train_share": b.opts.split, "by": "area (PLATEAU mesh code, else source "
                  "file)", "areas": b.splits},
        "counts": {"train": sum(b.counts["train"].values()),
                   "val": sum(b.counts["val"].values()), "per_source": per_source,
                   "kinds": dict(sorted(b.kinds.items()))},
        "skipped": {r: b.total_skipped.get(r, 0) for r in SKIP_REASONS},
        "sources": b.files, "failed_files": b.failed,
        "shards": {s: w.written for s, w in b.shards.items()},
        "seconds": round(seconds, 1),
    }


def read_roof_shards(dataset_dir: str | Path, split: str) -> dict[str, np.ndarray]:
    """Every shard of one split, concatenated (the roof dataset fits in memory: ~7 kB a
    sample)."""
    folder = Path(dataset_dir)
    manifest = read_any_manifest(folder)
    if manifest_kind(manifest) != "roof":
        raise InputError("not a roof dataset (build it with cityweaver dataset --kind roof)",
                         str(folder))
    parts = [read_shard(folder / split / name) for name in manifest["shards"].get(split, [])]
    if not parts:
        return {}
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


__all__ = ["RoofBuildOptions", "build_roof_dataset", "read_roof_shards"]
