"""Training the roof model (:class:`~cityweaver.model.roofnet.RoofNet`) on a roof dataset.

Loss per batch: ``HEIGHT_WEIGHT`` × smooth-L1 of the relative roof height over the footprint's
pixels (where the ground truth has a roof), ``TOP_WEIGHT`` × smooth-L1 of the relative top,
plus cross-entropies of the roof kind, the ridge axis (ridged kinds only) and the levels.
AdamW, linear warm-up then cosine from ``lr`` to ``min_lr``, gradient clipping at 1.

Every sample is seen once an epoch in an order that is a function of the seed and the epoch;
each batch draws its crop style (of the sample's ``styles``), its image dropout (the no-image
input, ``image_dropout`` of the samples) and its rotation / mirror (image, footprint channels
and target together) from a generator seeded by the seed and the step. So a run killed and
resumed (``--resume``) from its last checkpoint ends with the same weights as one that was not.
Checkpoints: ``RUN_DIR/ckpt/step-N/`` (model, optimizer moments, trainer state; safetensors
and JSON), ``RUN_DIR/latest.json``; the final model is ``RUN_DIR/model.safetensors`` +
``config.json``, what ``cityweaver generate --model RUN_DIR`` loads.
"""

from __future__ import annotations

import hashlib
import json
import math
import shutil
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.nn import functional as F

from cityweaver import log
from cityweaver.data.roof_inputs import IMAGE_MEAN, IMAGE_STD
from cityweaver.data.roofset import read_roof_shards
from cityweaver.errors import InputError
from cityweaver.io.jsonfile import read_json_object
from cityweaver.io.names import shareable_name
from cityweaver.model.checkpoint import load_optimizer, save_optimizer, write_json
from cityweaver.model.roofnet import SCALARS, RoofNet, RoofNetConfig, load_roofnet, save_roofnet

HEIGHT_WEIGHT = 10.0
TOP_WEIGHT = 10.0
KIND_WEIGHT, AXIS_WEIGHT, LEVELS_WEIGHT = 0.2, 0.1, 0.1
HUBER_BETA = 0.02  # relative heights: 2 % of the building's height
RIDGED = (2, 3, 5)  # gable, hip, halfhip: kinds whose ridge axis is a label
HAS_IMAGE = SCALARS.index("has_image")


@dataclass(frozen=True)
class RoofTrainSettings:
    """Everything that decides a roof-model run; stored in its config and checked on resume."""

    epochs: float = 16.0
    batch_size: int = 64
    lr: float = 2e-3
    min_lr: float = 2e-5
    warmup: int = 100
    weight_decay: float = 1e-4
    image_dropout: float = 0.1
    use_images: bool = True
    augment: bool = True
    base: int = 16
    seed: int = 0
    threads: int = 1
    save_every: int = 500
    eval_every: int = 500
    repeat: str = "PLATEAU=3"  # SOURCE=N,...: such samples are seen N times an epoch


@dataclass
class Batch:
    x: torch.Tensor
    scalars: torch.Tensor
    target: torch.Tensor
    valid: torch.Tensor
    kind: torch.Tensor
    axis: torch.Tensor
    levels: torch.Tensor
    top: torch.Tensor


def make_batch(d: dict[str, np.ndarray], idx: np.ndarray, rng: np.random.Generator | None,
               s: RoofTrainSettings, style: int = 0) -> Batch:
    """Model inputs and targets of samples ``idx``; ``rng`` None = evaluation (fixed
    ``style``, no dropout, no augmentation)."""
    images = d["image"][idx]
    pick = (rng.integers(0, images.shape[1], len(idx)) if rng is not None
            else np.full(len(idx), min(style, images.shape[1] - 1)))
    img = images[np.arange(len(idx)), pick].astype(np.float32) / 255.0
    x = np.concatenate([(img - IMAGE_MEAN) / IMAGE_STD, d["mask"][idx][..., None],
                        2.0 * d["dist"][idx][..., None].astype(np.float32)], axis=-1)
    sc = d["scalars"][idx].copy()
    target, mask = d["target"][idx].astype(np.float32), d["mask"][idx] > 0
    drop = np.zeros(len(idx), bool)
    if not s.use_images:
        drop[:] = True
    elif rng is not None:
        drop = rng.random(len(idx)) < s.image_dropout
    x[drop, :, :, :3] = 0.0
    sc[drop, HAS_IMAGE] = 0.0
    if rng is not None and s.augment:
        k, flip = int(rng.integers(0, 4)), bool(rng.random() < 0.5)
        x, target, mask = (np.rot90(a, k, axes=(1, 2)) for a in (x, target, mask))
        if flip:
            x, target, mask = x[:, :, ::-1], target[:, :, ::-1], mask[:, :, ::-1]
    valid = mask & np.isfinite(target)
    t = torch.from_numpy
    return Batch(t(np.ascontiguousarray(x.transpose(0, 3, 1, 2))), t(sc),
                 t(np.ascontiguousarray(np.nan_to_num(target))), t(np.ascontiguousarray(valid)),
                 t(d["kind"][idx].astype(np.int64)), t(d["axis"][idx].astype(np.int64)),
                 t(d["levels"][idx].astype(np.int64)),
                 t(d["top"][idx].astype(np.float32) - 1.0))


def losses(out: dict[str, torch.Tensor], b: Batch) -> dict[str, torch.Tensor]:
    ridged = (b.kind == RIDGED[0]) | (b.kind == RIDGED[1]) | (b.kind == RIDGED[2])
    axis = (F.cross_entropy(out["axis"][ridged], b.axis[ridged]) if ridged.any()
            else out["axis"].sum() * 0.0)
    parts = {"height": F.smooth_l1_loss(out["height"][b.valid], b.target[b.valid],
                                        beta=HUBER_BETA),
             "kind": F.cross_entropy(out["kind"], b.kind), "axis": axis,
             "levels": F.cross_entropy(out["levels"], b.levels),
             "top": F.smooth_l1_loss(out["top"], b.top, beta=HUBER_BETA)}
    parts["loss"] = (HEIGHT_WEIGHT * parts["height"] + KIND_WEIGHT * parts["kind"]
                     + AXIS_WEIGHT * parts["axis"] + LEVELS_WEIGHT * parts["levels"]
                     + TOP_WEIGHT * parts["top"])
    return parts


def evaluate(model: RoofNet, d: dict[str, np.ndarray], s: RoofTrainSettings, style: int = 0,
             batch: int = 256) -> dict[str, float]:
    """Mean absolute relative-height error over roof pixels, kind accuracy, and the mean
    absolute error of the relative top."""
    model.eval()
    err, px, correct, top = 0.0, 0, 0, 0.0
    with torch.no_grad():
        for a in range(0, len(d["kind"]), batch):
            b = make_batch(d, np.arange(a, min(a + batch, len(d["kind"]))), None, s, style)
            out = model(b.x, b.scalars)
            err += float((out["height"] - b.target).abs()[b.valid].sum())
            px += int(b.valid.sum())
            correct += int((out["kind"].argmax(1) == b.kind).sum())
            top += float((out["top"] - b.top).abs().sum())
    model.train()
    n = max(len(d["kind"]), 1)
    return {"height_mae": err / max(px, 1), "kind_accuracy": correct / n, "top_mae": top / n}


def lr_at(step: int, total: int, s: RoofTrainSettings) -> float:
    if step < s.warmup:
        return s.lr * (step + 1) / s.warmup
    t = (step - s.warmup) / max(total - s.warmup, 1)
    return s.min_lr + 0.5 * (s.lr - s.min_lr) * (1 + math.cos(math.pi * min(t, 1.0)))


class RoofTrainer:
    def __init__(self, dataset_dir: str | Path, run_dir: str | Path, s: RoofTrainSettings,
                 resume: bool = False) -> None:
        self.s, self.run, self.dataset = s, Path(run_dir), Path(dataset_dir)
        torch.set_num_threads(s.threads)
        self.train = read_roof_shards(dataset_dir, "train")
        self.val = read_roof_shards(dataset_dir, "val")
        if not self.train:
            raise InputError("the dataset has no training samples", str(dataset_dir))
        self.pool = np.repeat(np.arange(len(self.train["kind"])),
                              repeats(self.train["source"], s.repeat))
        self.n = len(self.pool)
        if s.batch_size > self.n:
            raise InputError(f"--batch-size {s.batch_size} is larger than the "
                             f"{self.n} training samples")
        self.per_epoch = self.n // s.batch_size
        self.total = max(1, int(round(s.epochs * self.per_epoch)))
        torch.manual_seed(s.seed)
        self.model = RoofNet(RoofNetConfig(base=s.base))
        self.opt = torch.optim.AdamW(self.model.parameters(), lr=s.lr, weight_decay=s.weight_decay)
        self.names = [n for n, _ in self.model.named_parameters()]
        self.step = 0
        self.manifest_sha = _sha(self.dataset / "manifest.json")
        if resume:
            self._resume()
        elif (self.run / "latest.json").exists():
            raise InputError("holds a run already: --resume it or choose another -o",
                             str(self.run))

    def order(self, epoch: int) -> np.ndarray:
        return self.pool[np.random.default_rng([self.s.seed, epoch]).permutation(self.n)]

    def fit(self) -> dict[str, Any]:
        t0, seen = time.perf_counter(), 0
        while self.step < self.total:
            epoch, k = divmod(self.step, self.per_epoch)
            idx = self.order(epoch)[k * self.s.batch_size:(k + 1) * self.s.batch_size]
            rng = np.random.default_rng([self.s.seed, 1, self.step])
            b = make_batch(self.train, idx, rng, self.s)
            for g in self.opt.param_groups:
                g["lr"] = lr_at(self.step, self.total, self.s)
            parts = losses(self.model(b.x, b.scalars), b)
            self.opt.zero_grad(set_to_none=True)
            parts["loss"].backward()
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), 1.0)
            self.opt.step()
            self.step += 1
            seen += len(idx)
            if self.step % self.s.eval_every == 0 or self.step == self.total:
                self._log(parts, seen / (time.perf_counter() - t0))
            if self.step % self.s.save_every == 0 and self.step < self.total:
                self._checkpoint()
        final = self._metrics()
        save_roofnet(self.model, self.run, self._extra(final))
        # the manifest travels with the model: which areas were held out, how it was built
        shutil.copyfile(self.dataset / "manifest.json", self.run / "dataset_manifest.json")
        write_json(self.run / "latest.json", {"step": self.step, "final": True})
        return final

    def _metrics(self) -> dict[str, Any]:
        out: dict[str, Any] = {"step": self.step}
        if self.val:
            out["val"] = evaluate(self.model, self.val, self.s, 0)
            if self.val["image"].shape[1] > 1:
                out["val_unseen_style"] = evaluate(self.model, self.val, self.s, 1)
        return out

    def _log(self, parts: dict[str, torch.Tensor], rate: float) -> None:
        m = self._metrics()
        line = {"step": self.step, "of": self.total, **{k: round(float(v.detach()), 5)
                for k, v in parts.items()}, "samples_per_s": round(rate, 1), **m}
        self.run.mkdir(parents=True, exist_ok=True)
        with open(self.run / "metrics.jsonl", "a", encoding="utf-8") as fh:
            fh.write(json.dumps(line) + "\n")
        eta = (self.total - self.step) * self.s.batch_size / max(rate, 1e-9)
        val = m.get("val", {})
        log.info(f"train: step {self.step}/{self.total} loss {float(parts['loss'].detach()):.4f} "
                 f"val height MAE {val.get('height_mae', float('nan')):.4f} kind acc "
                 f"{val.get('kind_accuracy', float('nan')):.3f}, {rate:.0f} samples/s, "
                 f"ETA {eta / 60:.0f} min")

    def _extra(self, final: dict[str, Any]) -> dict[str, Any]:
        return {"training": asdict(self.s), "final": final,
                "dataset": {"path": shareable_name(self.dataset),
                            "manifest_sha256": self.manifest_sha}}

    def _checkpoint(self) -> None:
        folder = self.run / "ckpt" / f"step-{self.step}"
        save_roofnet(self.model, folder, self._extra({}))
        state = save_optimizer(self.opt, self.names, folder / "optimizer.safetensors", {})
        write_json(folder / "trainer.json", {"step": self.step, "optimizer": state,
                                             "settings": asdict(self.s)})
        write_json(self.run / "latest.json", {"step": self.step, "final": False})
        for old in (self.run / "ckpt").glob("step-*"):  # keep the newest two
            if old.name not in (f"step-{self.step}", f"step-{self.step - self.s.save_every}"):
                shutil.rmtree(old, ignore_errors=True)

    def _resume(self) -> None:
        latest = read_json_object(self.run / "latest.json")
        step = latest.get("step")
        if not isinstance(step, int) or step < 0:
            raise InputError("latest.json names no step", str(self.run / "latest.json"))
        if latest.get("final"):
            raise InputError("this run is finished; nothing to resume", str(self.run))
        folder = (self.run / "ckpt" / f"step-{step}").resolve()
        if self.run.resolve() not in folder.parents:
            raise InputError("latest.json points outside the run folder", str(self.run))
        trainer = read_json_object(folder / "trainer.json")
        saved = {f.name: trainer.get("settings", {}).get(f.name) for f in fields(self.s)}
        if saved != asdict(self.s):
            diff = [k for k in saved if saved[k] != getattr(self.s, k)]
            raise InputError(f"--resume with other settings than the run ({', '.join(diff)})",
                             str(self.run))
        model, _ = load_roofnet(folder)
        self.model.load_state_dict(model.state_dict())
        try:
            load_optimizer(self.opt, self.names, folder / "optimizer.safetensors",
                           trainer["optimizer"])
        except (OSError, KeyError, ValueError, RuntimeError) as e:
            raise InputError(f"unreadable optimizer state ({e})", str(folder)) from None
        self.step = step
        log.info(f"train: resumed at step {step}")


def repeats(sources: np.ndarray, spec: str) -> np.ndarray:
    """How often each sample is seen an epoch, from ``SOURCE=N,...`` (others once)."""
    times = np.ones(len(sources), dtype=np.int64)
    for item in filter(None, (p.strip() for p in spec.split(","))):
        name, _, n = item.partition("=")
        try:
            k = int(n)
        except ValueError:
            raise InputError(f"--repeat wants SOURCE=N, not {item!r}") from None
        if k < 1:
            raise InputError(f"--repeat {item}: N must be at least 1")
        times[sources == name] = k
    return times


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def train_roof(dataset_dir: str | Path, run_dir: str | Path, settings: RoofTrainSettings,
               resume: bool = False) -> dict[str, Any]:
    """Train (or resume) a roof model; returns the final validation metrics."""
    return RoofTrainer(dataset_dir, run_dir, settings, resume).fit()


__all__ = ["RoofTrainSettings", "evaluate", "losses", "make_batch", "train_roof"]
