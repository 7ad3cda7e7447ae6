"""A dataset on disk: ``manifest.json`` and compressed shards, written and read (no pickle).

Layout (``docs/ARCHITECTURE.md`` "Datasets")::

    DATASET_DIR/manifest.json
    DATASET_DIR/train/shard-00000.npz ...
    DATASET_DIR/val/shard-00000.npz ...

Each shard holds n samples: ``tokens`` int32 (concatenated), ``offsets`` int64 (n+1),
``prompt_len`` int32, ``box`` float64 (n, 6), ``image`` uint8 (n, S, S, 3), ``has_image`` bool,
``id`` <U96, ``source`` <U32, ``area`` <U64, and ``n_faces`` int32 (n, 4) = floor, wall, roof,
other triangles kept (so augmentation can re-sort the groups exactly). Written with
``np.savez_compressed``, read with ``allow_pickle=False``. :func:`load_split` is the torch
view of a split (torch is imported only there).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import zipfile
import zlib
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cityweaver.data.augment import rotate_sample
from cityweaver.data.tokenizer import PAD, MeshTokenizer
from cityweaver.errors import InputError
from cityweaver.geo.areas import AREA_LEN
from cityweaver.io.jsonfile import read_json_object

CITYWEAVER_DATASET_VERSION = 1
SHARD_SIZE = 512
ID_LEN, SOURCE_LEN = 96, 32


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
        arrays: dict[str, np.ndarray] = {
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
            save: Any = np.savez_compressed  # numpy's stub reads the names as its flags
            save(fh, **arrays)
        self.shards.append({"file": f"{self.folder.name}/{name}", "n": len(rows)})


@dataclasses.dataclass
class Sample:
    """One training sample: tokens (L,) int64, image (S, S, 3) uint8, box (6,) float64."""

    tokens: Any
    prompt_len: int
    image: Any
    has_image: bool
    box: Any
    id: str


def read_any_manifest(dataset_dir: str | Path) -> dict[str, Any]:
    """The manifest of a dataset folder of either kind, as written (no version check)."""
    return read_json_object(Path(dataset_dir) / "manifest.json", "manifest",
                            "no manifest.json: not a cityweaver dataset", str(dataset_dir))


def manifest_kind(manifest: dict[str, Any]) -> str:
    """``roof`` or ``mesh``: which model a dataset is for."""
    return "roof" if manifest.get("kind") == "roof" else "mesh"


def read_manifest_kind(dataset_dir: str | Path) -> str:
    """:func:`manifest_kind` of a dataset folder."""
    return manifest_kind(read_any_manifest(dataset_dir))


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


SHARD_ERRORS = (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error)


def read_shard(path: str | Path) -> dict[str, np.ndarray]:
    """All arrays of one shard (no pickle); a damaged shard (truncated, empty, not an npz)
    is an InputError naming it."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except SHARD_ERRORS as e:
        raise InputError(f"unreadable shard ({type(e).__name__}: {e}); rebuild the dataset",
                         str(path)) from None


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


def iter_samples(dataset_dir: str | Path, split: str) -> Iterator[tuple[Any, ...]]:
    """Every sample of a split as numpy tuples (see :meth:`ShardData.raw`), no torch needed."""
    data = ShardData(dataset_dir, split)
    for i in range(len(data)):
        yield data.raw(i)
