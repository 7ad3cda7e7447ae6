"""PLATEAU code lists: ``codeSpace="../../codelists/Building_usage.xml"`` → code → label.

A code list is a ``gml:Dictionary`` of ``gml:Definition`` entries (``gml:name`` = code,
``gml:description`` = label). The ``codeSpace`` path is relative to the GML file; the GML may sit
in a folder or inside a zip, so resolution goes through a small :class:`CodelistResolver` that
knows how to open a path of its container. Each list is read once and cached.
"""

from __future__ import annotations

import posixpath
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import IO

from lxml import etree

GML = "http://www.opengis.net/gml"
_PARSER_OPTS = {"resolve_entities": False, "no_network": True, "load_dtd": False}


def parse_codelist(fh: IO[bytes]) -> dict[str, str]:
    """code → label of one gml:Dictionary file (any gml namespace version)."""
    out: dict[str, str] = {}
    tree = etree.parse(fh, etree.XMLParser(**_PARSER_OPTS))
    for d in tree.iter("{*}Definition"):
        name = d.find("{*}name")
        desc = d.find("{*}description")
        if name is not None and name.text:
            out[name.text.strip()] = (desc.text or "").strip() if desc is not None else ""
    return out


class CodelistResolver:
    """Looks up labels for (codeSpace, code) relative to one GML file's location."""

    def __init__(self, base_dir: str, opener: Callable[[str], IO[bytes] | None]):
        self.base_dir = base_dir
        self.opener = opener
        self.cache: dict[str, dict[str, str] | None] = {}
        self.by_space: dict[str, dict[str, str] | None] = {}  # codeSpace text → table

    def label(self, code_space: str, code: str) -> str | None:
        if code_space not in self.by_space:
            self.by_space[code_space] = self._table(code_space)
        table = self.by_space[code_space]
        return None if table is None else table.get(code.strip())

    def _table(self, code_space: str) -> dict[str, str] | None:
        if code_space.startswith(("http://", "https://")):
            return None  # never fetched
        key = posixpath.normpath(posixpath.join(self.base_dir, code_space.replace("\\", "/")))
        if key not in self.cache:
            self.cache[key] = self._load(key)
        return self.cache[key]

    def _load(self, key: str) -> dict[str, str] | None:
        try:
            fh = self.opener(key)
        except (OSError, KeyError):
            return None
        if fh is None:
            return None
        try:
            with fh:
                return parse_codelist(fh)
        except etree.XMLSyntaxError:
            return None


def folder_resolver(gml_path: str) -> CodelistResolver:
    """Resolver for a GML file on disk (codeSpace relative to its folder)."""
    base = Path(gml_path).resolve().parent.as_posix()

    def opener(p: str) -> IO[bytes] | None:
        return open(p, "rb") if Path(p).is_file() else None

    return CodelistResolver(base, opener)


def zip_resolver(zf: zipfile.ZipFile, member: str) -> CodelistResolver:
    """Resolver for a GML member of a zip: code lists are other members of the same zip."""
    names = set(zf.namelist())
    base = posixpath.dirname(member)

    def opener(p: str) -> IO[bytes] | None:
        p = p.lstrip("/")
        return zf.open(p) if p in names else None

    return CodelistResolver(base or ".", opener)
