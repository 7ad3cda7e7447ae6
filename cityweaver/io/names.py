"""How a user's file is named inside the files we write (metadata, reports, manifests)."""

from __future__ import annotations

import os
from pathlib import Path


def shareable_name(path: str | os.PathLike) -> str:
    """``path`` as it may appear in output people share: a relative path as given, an
    absolute one relative to the working directory when it lies below it, else its file name
    alone. Absolute paths would leak local folder and user names (``/home/alice/…``)."""
    text = os.fspath(path)
    if text == "-":
        return text
    p = Path(text)
    if not p.is_absolute():
        return p.as_posix()
    try:
        return p.resolve().relative_to(Path.cwd().resolve()).as_posix()
    except (ValueError, OSError):
        return p.name


__all__ = ["shareable_name"]
