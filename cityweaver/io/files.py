"""Which files a user's inputs stand for: files as given, folders searched recursively.

The one place every command turns its INPUT arguments into paths, so that ``dataset``,
``evaluate``, ``render-ortho`` and the CityGML reader agree on what a folder holds.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from cityweaver.errors import InputError

BUILDING_SUFFIXES = (".gml", ".xml", ".zip", ".json", ".jsonl", ".cjseq")


def folder_files(folder: Path, suffixes: Sequence[str] = BUILDING_SUFFIXES) -> list[str]:
    """Files under ``folder`` (recursively) whose suffix is one of ``suffixes`` (any case),
    sorted by their path text; JSON schemas (``*.schema.json``) are never buildings."""
    return sorted(str(f) for f in folder.rglob("*") if f.is_file()
                  and f.suffix.lower() in suffixes and not f.name.endswith(".schema.json"))


def expand_inputs(inputs: Sequence[str | Path], suffixes: Sequence[str] = BUILDING_SUFFIXES,
                  empty: str = "no CityGML or CityJSON files in this folder") -> list[str]:
    """Files as given (``-`` = stdin), folders replaced by :func:`folder_files`.

    A missing path is an error, and so is a folder without a single matching file
    (``empty`` is that error's message).
    """
    out: list[str] = []
    for item in map(str, inputs):
        p = Path(item)
        if item == "-" or p.is_file():
            out.append(item)
        elif p.is_dir():
            found = folder_files(p, suffixes)
            if not found:
                raise InputError(empty, item)
            out.extend(found)
        else:
            raise InputError("no such file or folder", item)
    return out


__all__ = ["BUILDING_SUFFIXES", "expand_inputs", "folder_files"]
