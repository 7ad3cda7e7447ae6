"""The model behind ``--method model``: checkpoint, tokenizer and sampler, prompt to triangles.

:class:`ModelRunner` loads a checkpoint once (per process), encodes each building's footprint
as the prompt, cuts its image crop, samples ``candidates`` sequences per building in one
batch and decodes them to triangles in metres at the building's place. Importing this module
imports torch; :mod:`cityweaver.generate.methods` does so only for the model method.
"""

from __future__ import annotations

import hashlib
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cityweaver import log
from cityweaver.data.tokenizer import PART_GENERATED, MeshTokenizer
from cityweaver.errors import InputError
from cityweaver.generate.methods import ModelUnavailable
from cityweaver.generate.options import GenerateOptions
from cityweaver.geometry.footprint import clean_footprint
from cityweaver.geometry.targets import BuildingInput
from cityweaver.imagery.crop import building_crop
from cityweaver.imagery.sources import open_tiles
from cityweaver.imagery.tiles import TileSource, parse_crs
from cityweaver.model.checkpoint import load_model
from cityweaver.model.device import resolve_device
from cityweaver.model.sample import sample

# the sampler's early end (model.sample, area_balance): token-space areas are quantised, so
# the slack is wider than candidates.FLUX_TOL; 99.4 % of training buildings stay within it
# at every prefix
SAMPLE_AREA_SLACK = 0.01


def model_identity(path: Path) -> dict[str, str]:
    """Name and sha256 (first 16 hex) of a checkpoint, for the output metadata."""
    weights = path / "model.safetensors" if path.is_dir() else path
    digest = hashlib.sha256()
    with open(weights, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return {"name": path.name if path.is_dir() else path.stem, "sha256": digest.hexdigest()[:16]}


class ModelRunner:
    """Loads our checkpoint, tokenizer and sampler; turns prompts into candidate triangles."""

    def __init__(self, model_path: Path, images: Path | None = None, device: str = "cpu",
                 threads: int | None = 1, zoom: int | None = None):
        model_path = Path(model_path)
        if not model_path.exists():
            raise ModelUnavailable(f"no model at {model_path} (train one with `cityweaver "
                                   "train`, or use --method procedural)")
        device = resolve_device(device)
        if threads and device == "cpu":
            # oversubscribed intra-op threads made sampling ~20x slower on a shared 2-core box
            torch.set_num_threads(int(threads))
        try:
            self.model = load_model(model_path, device=device)
        except InputError as e:
            raise ModelUnavailable(f"not a cityweaver model: {e}") from e
        except Exception as e:
            raise ModelUnavailable(f"not a cityweaver model ({type(e).__name__}: {e})",
                                   str(model_path)) from e
        self.meta: dict[str, Any] = getattr(self.model, "meta", {}) or {}
        cfg = self.model.cfg
        tok = self.meta.get("tokenizer") or {}
        self.tokenizer = MeshTokenizer(bins=int(tok.get("bins", cfg.bins)),
                                       mode=str(tok.get("mode", cfg.tokenizer_mode)))
        self.identity = {**model_identity(model_path),
                         "parameters": int(self.meta.get("parameters", 0))}
        self.image_size = int(self.meta.get("image_size", 64))
        self.images: TileSource | None = None
        if images:
            try:
                self.images = open_images(images, zoom)
            except InputError as e:  # one unreadable tile must not stop the city
                log.warn(f"{e}; generating without images")
        self.rounds_run = 0
        self.tokens_generated = 0
        self.sampling_seconds = 0.0
        self.without_image = 0

    def crops(self, epsg: int | None, inputs: list[BuildingInput]) -> list[Any]:
        """One image crop per building, None where there is none (the model's "no image")."""
        if self.images is None:
            self.without_image += len(inputs)
            return [None] * len(inputs)
        crs = parse_crs(epsg) if epsg is not None else None
        out = []
        for b in inputs:
            try:
                img, has = building_crop(self.images, b.footprint, crs, self.image_size)
            except Exception as e:  # noqa: BLE001 - a bad tile must not stop the city
                log.warn(f"{b.object_id}: image: {e}; generated without image")
                img, has = None, False
            if not has and img is not None:
                log.warn(f"{b.object_id}: no tile covers it; generated without image")
            self.without_image += int(not has)
            out.append(img if has else None)
        return out

    def round(self, inputs: list[BuildingInput], images: list[Any], options: GenerateOptions,
              seed: int | None) -> list[list[np.ndarray]]:
        """One sampling round with ``seed``: per building, ``candidates`` decoded triangle
        arrays (k, 3, 3)."""
        prompts, boxes = [], []
        for b in inputs:
            footprint, ground_z, height = b.usable()
            ids, box = self.tokenizer.encode_prompt(clean_footprint(footprint), ground_z, height)
            prompts.append(ids)
            boxes.append(box)
        self.rounds_run += 1
        t0 = time.perf_counter()
        seqs = sample(self.model, prompts, images, n_candidates=options.candidates,
                     top_p=options.top_p, temperature=options.temperature, seed=seed,
                     max_faces=options.max_faces, precision=options.precision,
                     area_balance=SAMPLE_AREA_SLACK)
        self.sampling_seconds += time.perf_counter() - t0
        out = []
        for k, box in enumerate(boxes):
            cands = []
            for ids in _candidates_of(seqs, k, options.candidates):
                self.tokens_generated += max(0, len(ids) - len(prompts[k]))
                dec = self.tokenizer.decode(ids, box)
                cands.append(dec.triangles[dec.part == PART_GENERATED])
            out.append(cands)
        return out


def open_images(path: Path, zoom: int | None = None) -> TileSource:
    """The tile source over ``path`` (an XYZ folder read at ``zoom``, default its highest);
    a missing or empty folder is a clear input error, each unreadable image a warning."""
    index = open_tiles(Path(path), zoom=zoom, warn=False)
    for msg in index.unreadable:
        log.warn(f"{msg}; that image is ignored")
    if not len(index):
        raise InputError("no placed image tiles (world file, GeoTIFF, mesh-code name or "
                         "{z}/{x}/{y})", str(path))
    return index


def _candidates_of(seqs: Any, k: int, n: int) -> list[Any]:
    """Candidates of prompt k from the sampler's building-major flat list."""
    return list(seqs[k * n:(k + 1) * n])
