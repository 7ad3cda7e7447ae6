"""RoofNet: from an aerial crop, the footprint and the height, the roof's height map and type.

A small U-Net over the building's crop (RGB, footprint mask, signed distance to the outline)
with the building's scalars (height, crop size, area, storeys, region, whether there is an
image) injected at the bottleneck (FiLM). Its heads:

- ``height``: the roof's height above the ground relative to the input height, per pixel;
- ``kind``: logits over the roof kinds (:data:`KINDS`), ``axis``: along / across the long side,
  ``levels``: one primitive or a main body over a base;
- ``top``: the roof's highest point over the input height, minus 1 (PLATEAU's measuredHeight is
  often not the top; NRW's is).

The roof itself is then fitted to these outputs (:mod:`cityweaver.geometry.roof_fit`), so the
network decides the roof while its geometry stays exact. Checkpoints are ``model.safetensors``
plus ``config.json`` (no pickle).
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn
from torch.nn import functional as F

from cityweaver.errors import InputError
from cityweaver.io.jsonfile import read_json_object
from cityweaver.model.checkpoint import atomic_write_bytes, write_json
from cityweaver.model.kinds import ROOF_MODEL_KIND

KINDS = ("flat", "shed", "gable", "hip", "pyramid", "halfhip")
SCALARS = ("log_height", "log_side", "log_area", "storeys", "storeys_missing", "japan",
           "measured_height", "has_image", "lod1_over_height", "lod1_missing")
IMAGE_MEAN, IMAGE_STD = 0.45, 0.25


@dataclass(frozen=True)
class RoofNetConfig:
    size: int = 32          # crop pixels
    base: int = 16          # channels at full resolution
    depth: int = 3          # down-sampling levels
    in_channels: int = 5    # RGB, footprint mask, distance to the outline
    n_scalars: int = len(SCALARS)
    n_kinds: int = len(KINDS)
    top: bool = True        # the top head (models trained before it existed have none)


def _block(cin: int, cout: int, n: int = 2) -> nn.Sequential:
    layers: list[nn.Module] = []
    for k in range(n):
        layers += [nn.Conv2d(cin if k == 0 else cout, cout, 3, padding=1, bias=False),
                   nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


class RoofNet(nn.Module):
    def __init__(self, cfg: RoofNetConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or RoofNetConfig()
        ch = [cfg.base * 2 ** k for k in range(cfg.depth + 1)]
        self.stem = _block(cfg.in_channels, ch[0])
        self.down = nn.ModuleList(_block(ch[k], ch[k + 1]) for k in range(cfg.depth))
        self.film = nn.Sequential(nn.Linear(cfg.n_scalars, 64), nn.SiLU(),
                                  nn.Linear(64, 2 * ch[-1]))
        self.up = nn.ModuleList(_block(ch[k + 1] + ch[k], ch[k], 1)
                                for k in reversed(range(cfg.depth)))
        self.height = nn.Conv2d(ch[0], 1, 1)
        self.head = nn.Sequential(nn.Linear(ch[-1] + cfg.n_scalars, 128), nn.SiLU(),
                                  nn.Linear(128, cfg.n_kinds + 4 + int(cfg.top)))

    def forward(self, x: torch.Tensor, scalars: torch.Tensor) -> dict[str, torch.Tensor]:
        skips = [self.stem(x)]
        h = skips[0]
        for blk in self.down:
            h = blk(F.max_pool2d(h, 2))
            skips.append(h)
        gamma, beta = self.film(scalars).chunk(2, dim=1)
        h = h * (1 + gamma[:, :, None, None]) + beta[:, :, None, None]
        pooled = h.mean(dim=(2, 3))
        for blk, skip in zip(self.up, reversed(skips[:-1]), strict=True):
            h = blk(torch.cat([F.interpolate(h, scale_factor=2.0, mode="nearest"), skip], 1))
        logits = self.head(torch.cat([pooled, scalars], dim=1))
        k = self.cfg.n_kinds
        out = {"height": self.height(h)[:, 0], "kind": logits[:, :k],
               "axis": logits[:, k:k + 2], "levels": logits[:, k + 2:k + 4]}
        if self.cfg.top:
            out["top"] = logits[:, k + 4]
        return out


def save_roofnet(model: RoofNet, folder: str | Path, extra: dict[str, Any]) -> None:
    """``model.safetensors`` + ``config.json`` into ``folder`` (each written atomically)."""
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    atomic_write_bytes(out / "model.safetensors", lambda tmp: save_file(state, tmp))
    write_json(out / "config.json", {"kind": ROOF_MODEL_KIND, "config": asdict(model.cfg),
                                     "kinds": list(KINDS), "scalars": list(SCALARS), **extra})


def read_config(folder: str | Path) -> dict[str, Any]:
    return read_json_object(Path(folder) / "config.json", "config.json",
                            "no config.json: not a model folder", str(folder))


def load_roofnet(folder: str | Path) -> tuple[RoofNet, dict[str, Any]]:
    """The model (eval mode, CPU) and its config; one-line errors for anything broken."""
    cfg = read_config(folder)
    if cfg.get("kind") != ROOF_MODEL_KIND:
        raise InputError(f"not a roof model (kind {cfg.get('kind')!r})", str(folder))
    try:
        net = RoofNet(RoofNetConfig(**{"top": False, **cfg["config"]}))
    except (TypeError, KeyError, ValueError, RuntimeError) as e:
        raise InputError(f"bad model config ({e})", str(folder)) from None
    path = Path(folder) / "model.safetensors"
    try:
        state = load_file(str(path))
        net.load_state_dict(state)
    except (OSError, SafetensorError) as e:
        raise InputError(f"unreadable weights ({e})", str(path)) from None
    except RuntimeError as e:
        first = str(e).splitlines()[0]
        raise InputError(f"weights do not fit the config ({first})", str(path)) from None
    net.eval()
    return net, cfg


def model_identity(folder: str | Path) -> dict[str, str]:
    """Name and sha256 (first 16 hex digits) of the weights, for output metadata."""
    data = (Path(folder) / "model.safetensors").read_bytes()
    return {"name": Path(folder).resolve().name, "sha256": hashlib.sha256(data).hexdigest()[:16]}


__all__ = ["KINDS", "SCALARS", "RoofNet", "RoofNetConfig", "load_roofnet",
           "model_identity", "save_roofnet"]
