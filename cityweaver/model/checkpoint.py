"""Checkpoints without pickle: tensors in safetensors, everything else in JSON.

A model directory holds ``model.safetensors`` (weights) and ``config.json`` (model config,
tokenizer, encoder, training settings, dataset manifest hash). A training checkpoint adds
``optimizer.safetensors`` (AdamW moments, one tensor per parameter and moment, plus the torch
RNG state) and ``trainer.json`` (step, scheduler, param groups, data position, numpy RNG state).
Nothing is ever unpickled, so loading a model from an untrusted place cannot run code.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from cityweaver.errors import InputError
from cityweaver.model.transformer import MeshGenerator, ModelConfig

CONFIGS_DIR = Path(__file__).resolve().parent / "configs"
FORMAT = "cityweaver-model/1"


def config_by_name(name: str) -> ModelConfig:
    """The packaged config ``tiny``/``small``/``base``, or a path to a JSON config."""
    path = CONFIGS_DIR / f"{name}.json"
    if not path.is_file():
        path = Path(name)
    if not path.is_file():
        choices = ", ".join(sorted(p.stem for p in CONFIGS_DIR.glob("*.json")))
        raise InputError(f"unknown model config {name!r} (choose {choices} or a JSON file)")
    try:
        d = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise InputError(f"model config is not valid JSON: {e.msg}", str(path), e.lineno) from e
    return checked_config(d, path)


_POSITIVE = ("bins", "d_model", "n_layers", "n_heads", "d_ff", "max_len", "contrastive_dim")
_CHOICES = {"tokenizer_mode": ("axis", "unified"), "positions": ("learned", "rope")}


def checked_config(d: Any, path: str | Path) -> ModelConfig:
    """The ModelConfig of a config dict, or one InputError naming ``path`` and the first wrong
    value: a config with 0 bins or a d_model the heads do not divide would otherwise fail deep
    in torch with a traceback, or only once the weights are loaded."""
    if not isinstance(d, dict):
        raise InputError("model config is not a JSON object", str(path))
    cfg = ModelConfig.from_dict(d)
    for key in _POSITIVE:
        v = getattr(cfg, key)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise InputError(f"model config: {key} must be a positive integer, not {v!r}",
                             str(path))
    for key, allowed in _CHOICES.items():
        if getattr(cfg, key) not in allowed:
            raise InputError(f"model config: {key} must be one of {', '.join(allowed)}, not "
                             f"{getattr(cfg, key)!r}", str(path))
    if cfg.bins < 2:
        raise InputError(f"model config: bins must be at least 2, not {cfg.bins}", str(path))
    if cfg.d_model % cfg.n_heads or (cfg.positions == "rope"
                                     and (cfg.d_model // cfg.n_heads) % 2):
        raise InputError(f"model config: d_model {cfg.d_model} must split into {cfg.n_heads} "
                         "heads (of even size with rope positions)", str(path))
    if not isinstance(cfg.dropout, (int, float)) or not 0 <= cfg.dropout < 1:
        raise InputError(f"model config: dropout must be in [0, 1), not {cfg.dropout!r}",
                         str(path))
    if not isinstance(cfg.image_encoder, dict):
        raise InputError("model config: image_encoder must be a JSON object", str(path))
    return cfg


def atomic_write_bytes(path: Path, writer) -> None:
    """Write via a temp file in the same folder, then rename (no truncated files on kill)."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        writer(tmp)
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; a model folder is meant to be shared
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json(path: Path, obj: Any) -> None:
    def w(tmp: str) -> None:
        with open(tmp, "w") as fh:
            json.dump(obj, fh, indent=2, sort_keys=True)
            fh.write("\n")
    atomic_write_bytes(Path(path), w)


def _state_tensors(model: MeshGenerator) -> dict[str, torch.Tensor]:
    """State dict without the tied head (safetensors refuses shared storage)."""
    sd = model.state_dict()
    sd.pop("decoder.head.weight", None)
    return {k: v.detach().cpu().contiguous() for k, v in sd.items()}


def model_config(model: MeshGenerator) -> ModelConfig:
    cfg = model.cfg
    spec = getattr(model.encoder, "spec", None)
    if callable(spec):
        cfg.image_encoder = spec()
    return cfg


def save_model(model: MeshGenerator, directory: str | Path, extra: dict[str, Any] | None = None,
               ) -> None:
    """Write ``model.safetensors`` + ``config.json`` into ``directory`` (created if needed)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    model = getattr(model, "module", model)  # unwrap DDP
    cfg = model_config(model)
    tensors = _state_tensors(model)
    atomic_write_bytes(directory / "model.safetensors",
                        lambda tmp: save_file(tensors, tmp, metadata={"format": FORMAT}))
    meta = {"format": FORMAT, "model": cfg.to_dict(),
            "parameters": model.num_parameters(), **(extra or {})}
    write_json(directory / "config.json", meta)


def read_config(path: str | Path) -> dict[str, Any]:
    """The config.json of a model directory (or of the directory holding a .safetensors)."""
    path = Path(path)
    directory = path if path.is_dir() else path.parent
    cfg_path = directory / "config.json"
    try:
        meta = json.loads(cfg_path.read_text())
    except FileNotFoundError as e:
        raise InputError("not a cityweaver model (no config.json)", path=str(directory)) from e
    except json.JSONDecodeError as e:
        raise InputError(f"config.json is not valid JSON: {e.msg}", path=str(cfg_path),
                         line=e.lineno) from e
    if not isinstance(meta, dict) or meta.get("format") != FORMAT or "model" not in meta:
        raise InputError(f"not a cityweaver model config (format != {FORMAT})", path=str(cfg_path))
    return meta


def load_model(path: str | Path, device: str | torch.device = "cpu") -> MeshGenerator:
    """Rebuild the model from ``config.json`` and load its safetensors weights (eval mode).

    The whole config.json is kept as ``model.meta`` (tokenizer, training, dataset)."""
    path = Path(path)
    directory = path if path.is_dir() else path.parent
    meta = read_config(directory)
    weights = directory / "model.safetensors"
    model = MeshGenerator(checked_config(meta["model"], directory / "config.json"))
    try:
        tensors = load_file(str(weights))
    except (FileNotFoundError, SafetensorError, OSError) as e:
        raise InputError(f"cannot read model weights: {e}", path=str(weights)) from e
    try:
        missing, unexpected = model.load_state_dict(tensors, strict=False)
    except RuntimeError:  # shapes differ: torch lists every tensor, dozens of lines
        raise InputError(f"weights do not match config.json: {_first_mismatch(model, tensors)}",
                         path=str(weights)) from None
    missing = [k for k in missing if k != "decoder.head.weight"]
    if missing or unexpected:
        raise InputError(f"weights do not match config: missing {missing[:3]}, "
                         f"unexpected {unexpected[:3]}", path=str(weights))
    model.meta = meta
    return model.to(device).eval()


def _first_mismatch(model: torch.nn.Module, tensors: dict[str, torch.Tensor]) -> str:
    """The first weight whose shape differs between the model and the file, in one phrase."""
    for name, t in model.state_dict().items():
        if name in tensors and tuple(tensors[name].shape) != tuple(t.shape):
            return (f"{name} is {tuple(tensors[name].shape)} in the file, "
                    f"{tuple(t.shape)} by the config")
    return "tensor shapes differ"


def save_optimizer(opt: torch.optim.Optimizer, names: list[str], path: Path,
                   extra_tensors: dict[str, torch.Tensor]) -> dict[str, Any]:
    """AdamW state as ``<param name>.<moment>`` tensors; returns the JSON-able rest."""
    sd = opt.state_dict()
    tensors = {f"rng.{k}": v.contiguous() for k, v in extra_tensors.items()}
    scalars: dict[str, Any] = {}
    for idx, st in sd["state"].items():
        for key, val in st.items():
            if torch.is_tensor(val) and val.dim() > 0:
                tensors[f"{names[idx]}.{key}"] = val.detach().cpu().contiguous()
            else:
                scalars[f"{names[idx]}.{key}"] = float(val)
    atomic_write_bytes(path, lambda tmp: save_file(tensors, tmp))
    return {"param_groups": sd["param_groups"], "scalars": scalars}


def load_optimizer(opt: torch.optim.Optimizer, names: list[str], path: Path,
                   saved: dict[str, Any]) -> dict[str, torch.Tensor]:
    """Inverse of :func:`save_optimizer`; returns the extra (RNG) tensors."""
    tensors = load_file(str(path))
    state: dict[int, dict[str, Any]] = {}
    for idx, name in enumerate(names):
        st: dict[str, Any] = {}
        for key in ("exp_avg", "exp_avg_sq", "max_exp_avg_sq"):
            if f"{name}.{key}" in tensors:
                st[key] = tensors[f"{name}.{key}"]
        if f"{name}.step" in saved["scalars"]:
            st["step"] = torch.tensor(saved["scalars"][f"{name}.step"])
        if st:
            state[idx] = st
    opt.load_state_dict({"state": state, "param_groups": saved["param_groups"]})
    return {k[4:]: v for k, v in tensors.items() if k.startswith("rng.")}
