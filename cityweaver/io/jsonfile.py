"""Small JSON files we read back (model configs, run state, dataset manifests)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from cityweaver.errors import InputError


def read_json_object(path: Path, name: str = "", missing: str = "missing",
                     missing_at: str | None = None) -> dict[str, Any]:
    """The JSON object in ``path``, or a one-line InputError: ``missing`` (named at
    ``missing_at``, default the path) when the file is not there, "unreadable NAME (why)" when
    it cannot be read or parsed, "NAME is not an object" when it holds something else."""
    try:
        value = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(missing, missing_at or str(path)) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        label = f"{name} " if name else ""
        raise InputError(f"unreadable {label}({e})", str(path)) from None
    if not isinstance(value, dict):
        raise InputError(f"{name} is not an object" if name else "is not a JSON object",
                         str(path))
    return value


__all__ = ["read_json_object"]
