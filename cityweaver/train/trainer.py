"""The training loop behind ``cityweaver train`` (nanoGPT-shaped: one loop, no framework).

Loss = CE(next mesh token; prompt excluded, EOS included) + λ·InfoNCE(pooled decoder state,
pooled image tokens) — our reading of the paper's cross-modal term (eq. 5): it pulls the
decoder's summary of the mesh towards the embedding of its own aerial crop and away from the
other crops in the batch, so the image must inform what is generated. λ moves linearly from
``lambda_max`` (0.5) to ``lambda_min`` (0.1) over the run: alignment first, then the mesh.

Exact resume: the data order is a pure function of (seed, step) — per-epoch permutations from
``numpy.random.default_rng([seed, epoch])`` — so a checkpoint needs only the step, the weights,
the AdamW moments and the torch RNG state (dropout). Checkpoints go to ``RUN_DIR/ckpt/step-N/``
and ``RUN_DIR/latest.json`` is replaced atomically afterwards, so a kill at any moment leaves a
complete checkpoint at most ``save_every`` steps old.

DDP: launched by ``torchrun --nproc_per_node G -m cityweaver train ...`` (WORLD_SIZE set), each
rank takes every G-th micro-batch, gradients are all-reduced by DistributedDataParallel, rank 0
logs and saves.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

from cityweaver import log
from cityweaver.data.tokenizer import PAD, MeshTokenizer
from cityweaver.errors import InputError
from cityweaver.io.jsonfile import read_json_object
from cityweaver.io.names import shareable_name
from cityweaver.model.checkpoint import (
    config_by_name,
    load_model,
    load_optimizer,
    read_config,
    save_model,
    save_optimizer,
    write_json,
)
from cityweaver.model.device import resolve_device
from cityweaver.model.encoders import parse_encoder_option
from cityweaver.model.transformer import MeshGenerator, ModelConfig
from cityweaver.train.batches import (
    Batch,
    BatchStream,
    load_split,
    read_manifest,
    usable_indices,
)
from cityweaver.train.losses import axis_frequency_baseline, contrastive_loss, evaluate, lm_loss
from cityweaver.train.settings import (
    TrainSettings,
    autocast,
    lambda_at,
    lr_at,
    resolve_precision,
)


class Dist:
    """torchrun's environment, or a single process."""

    def __init__(self) -> None:
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.local = int(os.environ.get("LOCAL_RANK", "0"))
        self.main = self.rank == 0

    def init(self, device: torch.device) -> torch.device:
        if self.world > 1:
            import torch.distributed as dist

            dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
            if device.type == "cuda":
                torch.cuda.set_device(self.local)
                return torch.device("cuda", self.local)
        return device

    def close(self) -> None:
        if self.world > 1:
            import torch.distributed as dist

            dist.destroy_process_group()


def write_json_lines(path: Path, lines: list[str]) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text("".join(ln + "\n" for ln in lines))
    os.replace(tmp, path)


def _damaged(path: Path, e: Exception) -> InputError:
    """One line for a checkpoint file that cannot be loaded."""
    detail = str(e).splitlines()[0] if str(e) else "no detail"
    return InputError(f"damaged checkpoint ({type(e).__name__}: {detail})", str(path))


def _fmt_eta(sec: float) -> str:
    sec = int(sec)
    return f"{sec // 3600}h{sec // 60 % 60:02d}m" if sec >= 3600 else f"{sec // 60}m{sec % 60:02d}s"


class Trainer:
    """One training run: setup, the step loop, evaluation, checkpoints."""

    def __init__(self, dataset_dir: str | Path, run_dir: str | Path, s: TrainSettings,
                 resume: bool = False) -> None:
        self.s, self.dist = s, Dist()
        self.dataset_dir, self.run_dir = Path(dataset_dir), Path(run_dir)
        torch.set_num_threads(max(1, s.threads))
        self.device = self.dist.init(torch.device(resolve_device(s.device)))
        self.manifest, self.manifest_hash = read_manifest(self.dataset_dir)
        self.resume_from = self._find_resume() if resume else None
        if self.resume_from is not None:
            self._check_resume_settings()
        self.cfg = self._model_config()
        unified = self._unified_bins()
        self.train_ds = load_split(self.dataset_dir, "train", unified_bins=unified)
        self.val_ds = load_split(self.dataset_dir, "val", unified_bins=unified)
        self.train_idx, lens = usable_indices(self.train_ds, min(self.cfg.max_len,
                                                                 s.max_train_len or 1 << 30))
        if s.augment:  # lengths above come from the unrotated samples
            self.train_ds = load_split(self.dataset_dir, "train", augment=True,
                                       unified_bins=unified)
        self.val_idx, _ = usable_indices(self.val_ds, self.cfg.max_len)
        if len(self.train_idx) == 0:
            raise InputError("no training sample fits the model's max_len", path=str(dataset_dir))
        self.batches = BatchStream(self.train_idx, lens, s.batch_size, s.seed)
        self.total = self._total_steps()
        torch.manual_seed(s.seed)
        self.model = MeshGenerator(self.cfg).to(self.device)
        self.opt = self._optimizer()
        self.step = 0
        if self.resume_from is not None:
            self._load_checkpoint(self.resume_from)
        elif s.init:
            self._load_init(Path(s.init))
        self.net: torch.nn.Module = self.model
        if self.dist.world > 1:
            from torch.nn.parallel import DistributedDataParallel as DDP

            ids = [self.device.index] if self.device.type == "cuda" else None
            self.net = DDP(self.model, device_ids=ids)

    # -- setup helpers
    def _model_config(self) -> ModelConfig:
        """The named config with the dataset's bins. The vocabulary is unified when the config
        or the dataset says so (an axis dataset is then converted on load, see
        :func:`axis_to_unified`), else the dataset's mode."""
        cfg = config_by_name(self.s.config)
        tok = self.manifest.get("tokenizer", {})
        cfg.bins = int(tok.get("bins", cfg.bins))
        if cfg.tokenizer_mode != "unified":
            cfg.tokenizer_mode = str(tok.get("mode", cfg.tokenizer_mode))
        if self.s.image_encoder != "cnn":
            cfg.image_encoder = parse_encoder_option(self.s.image_encoder)
        for k, v in self.s.overrides.items():
            setattr(cfg, k, v)
        return cfg

    def _dataset_mode(self) -> str:
        return str(self.manifest.get("tokenizer", {}).get("mode", "axis"))

    def _unified_bins(self) -> int | None:
        """Bins to convert the dataset's axis ids with, or None when no conversion is due."""
        convert = self.cfg.tokenizer_mode == "unified" and self._dataset_mode() == "axis"
        return self.cfg.bins if convert else None

    def _total_steps(self) -> int:
        per_epoch = self.batches.per_epoch / (self.s.grad_accum * self.dist.world)
        if self.s.steps is not None:
            return int(self.s.steps)
        if self.s.epochs is not None:
            return max(1, math.ceil(self.s.epochs * per_epoch))
        return max(1, math.ceil(per_epoch))  # one epoch by default

    def _optimizer(self) -> torch.optim.Optimizer:
        """AdamW, weight decay on matrices only; ``self.names`` follows the optimizer's
        parameter order (how the checkpoint names each moment tensor)."""
        params = [(n, p) for n, p in self.model.named_parameters() if p.requires_grad]
        decay = [(n, p) for n, p in params if p.dim() >= 2]
        other = [(n, p) for n, p in params if p.dim() < 2]
        self.names = [n for n, _ in decay + other]
        return torch.optim.AdamW([{"params": [p for _, p in decay],
                                   "weight_decay": self.s.weight_decay},
                                  {"params": [p for _, p in other], "weight_decay": 0.0}],
                                 lr=self.s.lr, betas=(0.9, 0.95), fused=False, foreach=False)

    # -- checkpoints
    def _find_resume(self) -> Path | None:
        latest = self.run_dir / "latest.json"
        if not latest.is_file():
            log.info(f"cityweaver train: no checkpoint in {self.run_dir}, starting from scratch")
            return None
        name = read_json_object(latest, "latest.json").get("dir")
        d = (self.run_dir / name).resolve() if isinstance(name, str) else None
        if d is None or not d.is_relative_to(self.run_dir.resolve()) or not d.is_dir():
            raise InputError("latest.json names no checkpoint folder inside the run folder",
                             str(latest))
        return d

    def _check_resume_settings(self) -> None:
        assert self.resume_from is not None
        saved = read_config(self.resume_from)["training"]
        keys = ("config", "steps", "epochs", "batch_size", "grad_accum", "seed", "lr", "min_lr",
                "warmup", "use_images", "image_encoder", "augment", "max_train_len", "init")
        diff = [k for k in keys if saved.get(k) != asdict(self.s).get(k)]
        if diff:
            raise InputError(f"--resume with settings that differ from the run's: {diff}",
                             path=str(self.run_dir))

    def _config_extra(self) -> dict[str, Any]:
        tok = self.manifest.get("tokenizer", {"bins": self.cfg.bins,
                                              "mode": self.cfg.tokenizer_mode})
        if self._unified_bins() is not None:  # the model's vocabulary, not the shards'
            tok = {**MeshTokenizer(self.cfg.bins, "unified").config(),
                   "converted_from": self._dataset_mode()}
        return {"tokenizer": tok,
                "training": asdict(self.s), "step": self.step, "total_steps": self.total,
                "dataset": {"path": shareable_name(self.dataset_dir),
                            "manifest_sha256": self.manifest_hash}}

    def save_checkpoint(self) -> None:
        if not self.dist.main:
            return
        name = f"ckpt/step-{self.step:07d}"
        d = self.run_dir / name
        d.mkdir(parents=True, exist_ok=True)
        extra = self._config_extra()
        save_model(self.model, d, extra)
        rng = {"torch": torch.get_rng_state()}
        if self.device.type == "cuda":
            rng["cuda"] = torch.cuda.get_rng_state(self.device)
        opt_meta = save_optimizer(self.opt, self.names, d / "optimizer.safetensors", rng)
        write_json(d / "trainer.json", {"step": self.step, "total": self.total,
                                        "optimizer": opt_meta})
        write_json(self.run_dir / "latest.json", {"step": self.step, "dir": name})
        save_model(self.model, self.run_dir, extra)  # the usable model at the top of RUN_DIR
        for old in (self.run_dir / "ckpt").glob("step-*"):
            if old.name != d.name:
                shutil.rmtree(old, ignore_errors=True)

    def _load_init(self, d: Path) -> None:
        """Start from a trained model's weights (``--init``): a longer or second schedule on
        the same architecture, with a fresh optimizer, step count and learning-rate schedule."""
        init = load_model(d, device=self.device)
        theirs, ours = init.cfg.to_dict(), self.cfg.to_dict()
        if theirs != ours:
            diff = sorted(k for k in ours if theirs.get(k) != ours[k])
            raise InputError(f"--init model has another architecture than --config ({diff})",
                             path=str(d))
        self.model.load_state_dict(init.state_dict())
        log.info(f"cityweaver train: starting from the weights of {d} "
             f"(its step {init.meta.get('step', '?')})")

    def _load_checkpoint(self, d: Path) -> None:
        """Weights, optimizer state and RNG of checkpoint ``d``; a damaged or truncated file
        is one line naming it (a kill mid-write cannot make one: files are renamed into
        place, but a disk or a hand can)."""
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        meta = read_json_object(d / "trainer.json", "trainer.json")
        damaged = (SafetensorError, OSError, RuntimeError, KeyError, TypeError, ValueError)
        try:
            self.model.load_state_dict(load_file(str(d / "model.safetensors")), strict=False)
        except damaged as e:
            raise _damaged(d / "model.safetensors", e) from None
        try:
            rng = load_optimizer(self.opt, self.names, d / "optimizer.safetensors",
                                 meta["optimizer"])
            torch.set_rng_state(rng["torch"])
            self.step = int(meta["step"])
        except damaged as e:
            raise _damaged(d / "optimizer.safetensors", e) from None
        if "cuda" in rng and self.device.type == "cuda":
            torch.cuda.set_rng_state(rng["cuda"], self.device)
        self._trim_metrics()
        log.info(f"cityweaver train: resumed from {d} at step {self.step}")

    def _trim_metrics(self) -> None:
        """Drop metrics logged after the checkpoint (the killed run's lost steps)."""
        path = self.run_dir / "metrics.jsonl"
        if not path.is_file() or not self.dist.main:
            return
        keep = [ln for ln in path.read_text().splitlines()
                if ln.strip() and json.loads(ln).get("step", 0) <= self.step]
        write_json_lines(path, keep)

    # -- the loop
    def log_metrics(self, rec: dict[str, Any]) -> None:
        if self.dist.main:
            with open(self.run_dir / "metrics.jsonl", "a") as fh:
                fh.write(json.dumps(rec) + "\n")

    def train_step(self) -> dict[str, float]:
        s = self.s
        lr, lam = lr_at(self.step, self.total, s), lambda_at(self.step, self.total, s)
        for g in self.opt.param_groups:
            g["lr"] = lr
        self.opt.zero_grad(set_to_none=True)
        tot = {"loss": 0.0, "ce": 0.0, "nce": 0.0, "ok": 0.0, "tokens": 0.0, "mesh_tokens": 0.0}
        for a in range(s.grad_accum):
            k = (self.step * s.grad_accum + a) * self.dist.world + self.dist.rank
            b = Batch([self.train_ds[int(i)] for i in self.batches(k)], self.device,
                      s.use_images)
            with autocast(self.device, s.precision):
                logits, hidden, memory = self.net(b.tokens, b.images, b.has_image)
                ce, ok = lm_loss(logits, b)
                nce = contrastive_loss(self.model, hidden, memory, b, s.nce_temperature)
                loss = ce + lam * nce
            (loss / s.grad_accum).backward()
            for key, val in (("loss", loss), ("ce", ce), ("nce", nce)):
                tot[key] += float(val.detach()) / s.grad_accum
            tot["ok"] += float(ok)
            tot["mesh_tokens"] += b.n_tokens
            tot["tokens"] += int((b.tokens != PAD).sum())
        gnorm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), s.grad_clip)
        self.opt.step()
        self.step += 1
        tot.update(lr=lr, **{"lambda": lam}, grad_norm=float(gnorm))
        return tot

    def run(self) -> dict[str, Any]:
        s = self.s
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if self.dist.main:
            params = self.model.num_parameters() / 1e6
            log.info(f"cityweaver train: {self.cfg.name} ({params:.2f} M "
                     f"params) on {self.device} "
                     f"({resolve_precision(s.precision, self.device)}), "
                     f"{len(self.train_idx)} train / {len(self.val_idx)} "
                     f"val samples, {self.total} steps, batch {s.batch_size}×{s.grad_accum}"
                     f"×{self.dist.world}")
        self.model.train()
        t0, seen, last = time.time(), 0.0, {}
        start_step = self.step
        if self.step == 0:
            ev = evaluate(self.model, self.val_ds, self.val_idx, s, self.device)
            ev["step"] = 0
            self.log_metrics(ev)
            if self.dist.main:
                log.info(f"step 0 val_loss {ev['val_loss']:.4f} val_acc {ev['val_acc']:.4f}")
        while self.step < self.total:
            rec = self.train_step()
            seen += rec["tokens"]
            if self.step % s.log_every == 0 or self.step == self.total:
                el = time.time() - t0
                tps = seen / max(el, 1e-9)
                eta = el / max(self.step - start_step, 1) * (self.total - self.step)
                last = {"step": self.step, "loss": rec["loss"], "ce": rec["ce"],
                        "contrastive": rec["nce"], "lambda": rec["lambda"], "lr": rec["lr"],
                        "train_acc": rec["ok"] / max(rec["mesh_tokens"], 1.0),
                        "grad_norm": rec["grad_norm"], "tokens_per_s": tps, "elapsed_s": el}
                self.log_metrics(last)
                if self.dist.main:
                    log.info(f"step {self.step}/{self.total} loss {rec['loss']:.4f} "
                         f"(ce {rec['ce']:.4f} nce {rec['nce']:.3f}) lr {rec['lr']:.2e} "
                         f"{tps:.0f} tok/s ETA {_fmt_eta(eta)}")
            if self.step % s.eval_every == 0 or self.step == self.total:
                ev = evaluate(self.model, self.val_ds, self.val_idx, s, self.device)
                ev["step"] = self.step
                self.log_metrics(ev)
                if self.dist.main:
                    log.info(f"step {self.step} val_loss {ev['val_loss']:.4f} "
                         f"val_acc {ev['val_acc']:.4f}")
                last.update(ev)
            if self.step % s.save_every == 0 or self.step == self.total:
                self.save_checkpoint()
        if self.dist.main and self.step == self.total and start_step < self.total:
            base = axis_frequency_baseline(self.train_ds, self.train_idx, self.val_ds,
                                           self.val_idx)
            self.log_metrics({"step": self.step, "baseline_val_acc": base})
            log.info(f"unconditional baseline (most frequent token per triangle slot): "
                 f"val_acc {base:.4f}")
            last["baseline_val_acc"] = base
        self.dist.close()
        return last


def train(dataset_dir: str | Path, run_dir: str | Path, settings: TrainSettings,
          resume: bool = False) -> dict[str, Any]:
    """Train (or resume) a model; returns the last logged metrics."""
    return Trainer(dataset_dir, run_dir, settings, resume).run()
