"""Image encoders behind one interface: ``encoder(images, has_image) -> (B, tokens, d_model)``.

``cnn`` is a small convolutional net trained with the decoder (the default: it needs no
download and runs offline). ``clip`` is CLIP's vision tower built with ``transformers`` and
loaded only from a local directory (weights cannot be fetched at run time here); it is an
optional extra (``pip install 'cityweaver[clip]'``). Rows without an image get a learned
"no image" token in every image position: attention over identical keys/values is the same as
attending to that single token, so no attention mask is needed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from cityweaver.errors import InputError

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


def to_float_nchw(images: torch.Tensor) -> torch.Tensor:
    """uint8 (B, S, S, 3) → float (B, 3, S, S) in [0, 1]; float NCHW passes through."""
    if images.dtype == torch.uint8:
        return images.permute(0, 3, 1, 2).float() / 255.0
    return images


class NoImageMixin(nn.Module):
    """Adds the learned "no image" token and swaps it in for rows without an image."""

    def _init_no_image(self, d_model: int) -> None:
        self.no_image = nn.Parameter(torch.randn(d_model) * 0.02)

    def _apply_no_image(self, tokens: torch.Tensor, has_image: torch.Tensor) -> torch.Tensor:
        keep = has_image.to(tokens.device).view(-1, 1, 1)
        return torch.where(keep, tokens, self.no_image.to(tokens.dtype).expand_as(tokens))


class CNNEncoder(NoImageMixin):
    """Strided conv stack → (grid × grid) feature map → tokens with learned 2-D positions."""

    def __init__(self, d_model: int, channels: tuple[int, ...] = (32, 64, 128), grid: int = 8):
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3
        for c in channels:
            layers += [nn.Conv2d(c_in, c, 3, stride=2, padding=1), nn.GroupNorm(8, c), nn.GELU()]
            c_in = c
        self.net = nn.Sequential(*layers)
        self.pool = nn.AdaptiveAvgPool2d(grid)
        self.proj = nn.Linear(c_in, d_model)
        self.pos = nn.Parameter(torch.randn(grid * grid, d_model) * 0.02)
        self._init_no_image(d_model)

    def forward(self, images: torch.Tensor, has_image: torch.Tensor) -> torch.Tensor:
        x = to_float_nchw(images) * 2.0 - 1.0
        x = self.pool(self.net(x)).flatten(2).transpose(1, 2)  # (B, grid², C)
        return self._apply_no_image(self.proj(x) + self.pos, has_image)


class CLIPEncoder(NoImageMixin):
    """CLIP's vision transformer from a local directory, its patch tokens projected to d_model."""

    def __init__(self, d_model: int, path: str, freeze: bool = True,
                 vision_config: dict[str, Any] | None = None):
        super().__init__()
        try:
            from transformers import CLIPVisionConfig, CLIPVisionModel
        except ImportError as e:
            raise InputError("the clip encoder needs transformers: "
                             "pip install 'cityweaver[clip]'") from e
        if vision_config is not None:
            # rebuilding from our own checkpoint: the weights come from model.safetensors
            self.clip = CLIPVisionModel(CLIPVisionConfig(**vision_config))
        elif not Path(path).is_dir():
            raise InputError("CLIP weights must be a local directory (config.json + weights)",
                             path=str(path))
        else:
            try:
                self.clip = CLIPVisionModel.from_pretrained(str(path), local_files_only=True)
            except (OSError, ValueError) as e:
                raise InputError(f"cannot load CLIP vision model: {e}".splitlines()[0],
                                 path=str(path)) from e
        self.path = str(path)
        self.freeze = freeze
        if freeze:
            self.clip.requires_grad_(False)
        self.image_size = int(self.clip.config.image_size)
        self.mean: torch.Tensor  # buffers (moved with the module), registered below
        self.std: torch.Tensor
        self.proj = nn.Linear(self.clip.config.hidden_size, d_model)
        self.register_buffer("mean", torch.tensor(CLIP_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(CLIP_STD).view(1, 3, 1, 1), persistent=False)
        self._init_no_image(d_model)

    def spec(self) -> dict[str, Any]:
        """The config entry that rebuilds this encoder without the original directory."""
        return {"type": "clip", "path": self.path, "freeze": self.freeze,
                "vision_config": self.clip.config.to_dict()}

    def train(self, mode: bool = True) -> CLIPEncoder:
        super().train(mode)
        if self.freeze:
            self.clip.eval()  # a frozen tower stays in eval mode (no dropout drift)
        return self

    def forward(self, images: torch.Tensor, has_image: torch.Tensor) -> torch.Tensor:
        x = to_float_nchw(images)
        if x.shape[-1] != self.image_size:
            x = F.interpolate(x, size=(self.image_size, self.image_size), mode="bilinear",
                              align_corners=False)
        x = (x - self.mean) / self.std
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.freeze):
            h = self.clip(pixel_values=x).last_hidden_state
        return self._apply_no_image(self.proj(h), has_image)


def parse_encoder_option(option: str) -> dict[str, Any]:
    """``cnn`` | ``clip:/path`` (frozen) | ``clip-tune:/path`` → encoder config dict."""
    if option == "cnn":
        return {"type": "cnn"}
    kind, _, path = option.partition(":")
    if kind in ("clip", "clip-tune") and path:
        return {"type": "clip", "path": path, "freeze": kind == "clip"}
    raise InputError(f"--image-encoder must be cnn, clip:/path or clip-tune:/path, not {option!r}")


def build_encoder(spec: dict[str, Any], d_model: int) -> nn.Module:
    """Build the encoder named by a config dict (see :func:`parse_encoder_option`)."""
    kind = spec.get("type", "cnn")
    if kind == "cnn":
        return CNNEncoder(d_model, tuple(spec.get("channels", (32, 64, 128))),
                          int(spec.get("grid", 8)))
    if kind == "clip":
        return CLIPEncoder(d_model, spec["path"], bool(spec.get("freeze", True)),
                           spec.get("vision_config"))
    raise InputError(f"unknown image encoder type {kind!r}")
