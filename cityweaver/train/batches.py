"""Training data as batches: the dataset's samples, padded, in a resumable order.

The data order is a pure function of (seed, step) — per-epoch permutations from
``numpy.random.default_rng([seed, epoch])`` — so a resumed run sees the same batches as an
uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cityweaver.data import shards
from cityweaver.data.tokenizer import N_SPECIAL, PAD, MeshTokenizer
from cityweaver.errors import InputError


class Batch:
    """Right-padded token batch plus images, on a device."""

    def __init__(self, samples: list[Any], device: torch.device, use_images: bool) -> None:
        lens = [len(s.tokens) for s in samples]
        t = max(lens)
        toks = np.zeros((len(samples), t), dtype=np.int64)
        for i, s in enumerate(samples):
            toks[i, : lens[i]] = s.tokens
        self.tokens = torch.from_numpy(toks).to(device)
        self.images = torch.from_numpy(np.stack([np.asarray(s.image) for s in samples])).to(device)
        has = np.array([bool(s.has_image) for s in samples]) & use_images
        self.has_image = torch.from_numpy(has).to(device)
        prompt = torch.tensor([int(s.prompt_len) for s in samples], device=device)
        pos = torch.arange(1, t, device=device)
        # target j+1 counts when it is past the prompt and not padding
        self.mask = (pos[None, :] >= prompt[:, None]) & (self.tokens[:, 1:] != PAD)
        self.n_tokens = int(self.mask.sum())


def load_split(dataset_dir: Path, split: str, augment: bool = False,
               unified_bins: int | None = None) -> Any:
    """The dataset's split (:func:`cityweaver.data.shards.load_split`). Augmentation (random z
    rotation) draws from the torch RNG, which the checkpoint saves, so a resumed run still
    repeats the same rotations. ``unified_bins``: the split of an axis-mode dataset seen
    through :class:`UnifiedView`."""
    ds = shards.load_split(dataset_dir, split, augment=augment)
    return ds if unified_bins is None else UnifiedView(ds, unified_bins)


def axis_to_unified(ids: torch.Tensor | np.ndarray, bins: int) -> Any:
    """Axis-mode token ids (``4 + axis·bins + q``) → unified ids (``4 + q``), specials kept.

    The one place an axis-mode dataset becomes the MeshXL-style unified vocabulary, so a
    unified model trains on exactly the sequences (same triangles, same order) an axis model
    sees; only the coordinate ids lose their axis offset."""
    coord = ids >= N_SPECIAL
    return ids * ~coord + (N_SPECIAL + (ids - N_SPECIAL) % bins) * coord


class UnifiedView:
    """A split of an axis-mode dataset whose samples carry unified token ids (on access, after
    any augmentation, which decodes with the dataset's own axis tokenizer)."""

    def __init__(self, ds: Any, bins: int) -> None:
        self.ds, self.bins = ds, int(bins)
        self.tokenizer = MeshTokenizer(self.bins, "unified")

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, i: int) -> Any:
        s = self.ds[i]
        return dataclasses.replace(s, tokens=axis_to_unified(s.tokens, self.bins))


def read_manifest(dataset_dir: Path) -> tuple[dict[str, Any], str]:
    """manifest.json (checked by :func:`cityweaver.data.shards.read_manifest`) and its
    sha256, which the checkpoint config records."""
    manifest = shards.read_manifest(dataset_dir)
    return manifest, hashlib.sha256((dataset_dir / "manifest.json").read_bytes()).hexdigest()


def usable_indices(ds: Any, max_len: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices of samples that fit ``max_len`` (longer ones are skipped) and their lengths."""
    lens = np.array([len(ds[i].tokens) for i in range(len(ds))], dtype=np.int64)
    keep = np.flatnonzero((lens <= max_len) & (lens >= 3))
    return keep, lens[keep]


def epoch_batches(keep: np.ndarray, lens: np.ndarray, batch: int, seed: int,
                  epoch: int) -> list[np.ndarray]:
    """Batches of one epoch: shuffled, then sorted by length within chunks of 32 batches
    (less padding), then the batches shuffled again; pure function of (seed, epoch)."""
    rng = np.random.default_rng([seed, epoch])
    perm = rng.permutation(len(keep))
    chunk = batch * 32
    ordered = []
    for c in range(0, len(perm), chunk):
        part = perm[c:c + chunk]
        ordered.append(part[np.argsort(lens[part], kind="stable")])
    perm = np.concatenate(ordered)
    n = len(perm) // batch  # at least 1: BatchStream refuses a batch larger than the split
    batches = [keep[perm[i * batch:(i + 1) * batch]] for i in range(n)]
    order = rng.permutation(n)
    return [batches[i] for i in order]


class BatchStream:
    """Micro-batch number k → sample indices, deterministic across runs and resumes."""

    def __init__(self, keep: np.ndarray, lens: np.ndarray, batch: int, seed: int) -> None:
        if len(keep) < batch:  # an epoch would hold no batch (and divmod by 0 below)
            raise InputError(f"--batch-size {batch} is larger than the {len(keep)} usable "
                             f"training samples; use --batch-size {max(len(keep), 1)} or less")
        self.keep, self.lens, self.batch, self.seed = keep, lens, batch, seed
        self._cache: dict[int, list[np.ndarray]] = {}
        self.per_epoch = len(keep) // batch

    def __call__(self, k: int) -> np.ndarray:
        epoch, pos = divmod(k, self.per_epoch)
        if epoch not in self._cache:
            self._cache = {epoch: epoch_batches(self.keep, self.lens, self.batch, self.seed,
                                                epoch)}
        return self._cache[epoch][pos]
