"""Which torch device a run uses: ``auto`` is CUDA where available, else the CPU."""

from __future__ import annotations

import torch

from cityweaver.errors import InputError

DEVICES = ("auto", "cpu", "cuda")


def resolve_device(name: str) -> str:
    """``auto`` → ``cuda`` when a GPU is available, else ``cpu``; ``cuda`` without a GPU and
    unknown names are input errors (not a crash deep inside torch)."""
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda but no CUDA device is available")
    if name not in DEVICES:
        raise InputError(f"--device must be {', '.join(DEVICES[:-1])} or cuda, not {name!r}")
    return name


__all__ = ["DEVICES", "resolve_device"]
