"""What kind of model a folder holds, readable without torch (the command line chooses the
method by it before anything heavy is imported)."""

from __future__ import annotations

import json
from pathlib import Path

ROOF_MODEL_KIND = "cityweaver-roofnet"  # config.json "kind" of a roof model (RoofNet)


def method_of_model(folder: str | Path) -> str:
    """The generate method a model folder is for: ``model`` for a roof model, ``mesh`` for
    the triangle-token model; an unreadable folder says ``model``, whose loader then says what
    is wrong with it."""
    try:
        cfg = json.loads((Path(folder) / "config.json").read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return "model"
    if not isinstance(cfg, dict) or cfg.get("kind") == ROOF_MODEL_KIND:
        return "model"
    return "mesh"


__all__ = ["ROOF_MODEL_KIND", "method_of_model"]
