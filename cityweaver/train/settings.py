"""Everything that decides a training run, and the schedules and precision it implies."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import torch

from cityweaver.errors import InputError


@dataclass
class TrainSettings:
    """Everything that decides a run; stored in config.json and checked on --resume."""

    config: str = "tiny"
    steps: int | None = None
    epochs: float | None = None
    batch_size: int = 16
    grad_accum: int = 1
    lr: float = 1e-4
    min_lr: float = 1e-5
    warmup: int = 100
    weight_decay: float = 0.1
    grad_clip: float = 1.0
    lambda_max: float = 0.5
    lambda_min: float = 0.1
    nce_temperature: float = 0.07
    eval_every: int = 100
    save_every: int = 100
    log_every: int = 10
    max_eval: int = 512
    seed: int = 0
    device: str = "auto"
    image_encoder: str = "cnn"
    use_images: bool = True
    augment: bool = False
    max_train_len: int | None = None
    threads: int = 2
    precision: str = "auto"
    init: str | None = None  # a trained model directory to start from (fresh optimizer)
    overrides: dict[str, Any] = field(default_factory=dict)


TRAIN_PRECISIONS = ("auto", "fp32", "bf16")  # of training (sampling: STEP_PRECISIONS)


def resolve_precision(name: str, device: torch.device) -> str:
    """``auto`` is bf16 autocast wherever the hardware computes bf16 natively (CUDA; CPUs
    with AVX512-BF16/AMX, where it trains ~1.9x faster than fp32 at the same loss), else
    fp32 — bf16 emulated on an older CPU would be slower than fp32."""
    if name not in TRAIN_PRECISIONS:
        raise InputError(f"--precision must be one of {', '.join(TRAIN_PRECISIONS)}, not {name!r}")
    if name != "auto":
        return name
    if device.type == "cuda" or torch.ops.mkldnn._is_mkldnn_bf16_supported():
        return "bf16"
    return "fp32"


def autocast(device: torch.device, precision: str) -> torch.autocast:
    """bf16 autocast where :func:`resolve_precision` says so, a no-op context otherwise."""
    return torch.autocast(device.type, dtype=torch.bfloat16,
                          enabled=resolve_precision(precision, device) == "bf16")


def lr_at(step: int, total: int, s: TrainSettings) -> float:
    """Linear warm-up to ``lr``, then cosine decay to ``min_lr`` at ``total``."""
    if step < s.warmup:
        return s.lr * (step + 1) / s.warmup
    progress = min(1.0, (step - s.warmup) / max(1, total - s.warmup))
    return s.min_lr + 0.5 * (s.lr - s.min_lr) * (1.0 + math.cos(math.pi * progress))


def lambda_at(step: int, total: int, s: TrainSettings) -> float:
    """λ of the cross-modal term: linear from lambda_max to lambda_min (both in [0.1, 0.5])."""
    frac = min(1.0, step / max(1, total - 1))
    lam = s.lambda_max + (s.lambda_min - s.lambda_max) * frac
    return min(max(lam, min(s.lambda_min, s.lambda_max)), max(s.lambda_min, s.lambda_max))
