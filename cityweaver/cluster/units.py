"""What a cluster job's units are, and what their files in OUT_DIR are called.

A unit is the smallest piece of work whose output can be kept on its own: one CityGML
document (a file, or one member of a PLATEAU zip: a mesh tile), one CityJSON / CityJSONSeq
file, or one URL. Inputs are expanded the way the single-process commands read them
(:func:`cityweaver.io.citygml.documents.documents`: folders recursively, ``udx/bldg`` first,
zips member by member), so a job's units, in order, are the documents a single-process run
would read, in the same order.

Each unit writes ``NAME.city.jsonl`` (its CityJSONSeq shard) and ``NAME.record.json`` into
OUT_DIR, NAME being its input's file name without the suffix; where two inputs share a name,
each of them gets a short hash of its full source appended, so no unit overwrites another.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass
from pathlib import Path

from cityweaver.cluster.storage import expand_url, file_url_path, is_url
from cityweaver.errors import InputError
from cityweaver.io.citygml.documents import documents
from cityweaver.io.cityjson.reader import is_cityjson_path
from cityweaver.io.files import BUILDING_SUFFIXES

SHARD_SUFFIX = ".city.jsonl"
RECORD_SUFFIX = ".record.json"
REPORT_SUFFIX = ".report.json"
_STRIP = (".city.jsonl", ".city.json", ".jsonl", ".cjseq", ".json", ".gml", ".xml", ".zip")
_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


@dataclass(frozen=True)
class Unit:
    """One unit of work: ``source`` (a path, ``ARCHIVE.zip!MEMBER`` or a URL) and the
    ``name`` its files in OUT_DIR carry."""

    name: str
    source: str

    @property
    def shard(self) -> str:
        return self.name + SHARD_SUFFIX

    @property
    def record(self) -> str:
        return self.name + RECORD_SUFFIX

    @property
    def report(self) -> str:
        return self.name + REPORT_SUFFIX


def base_name(source: str) -> str:
    """The file name of ``source`` without its CityGML / CityJSON / zip suffix, made safe
    for a file name (a zip member's own name, not the archive's)."""
    tail = source.rsplit("!", 1)[-1].rstrip("/")
    name = tail.replace("\\", "/").rsplit("/", 1)[-1]
    lower = name.lower()
    for suffix in _STRIP:
        if lower.endswith(suffix) and len(name) > len(suffix):
            name = name[: -len(suffix)]
            break
    return _UNSAFE.sub("_", name).strip("._") or "unit"


def unit_sources(inputs: list[str]) -> list[str]:
    """Every unit's source for the user's INPUTS, in the order a single-process run reads
    them; a missing input, or a folder without buildings, is an InputError naming it."""
    out: list[str] = []
    for item in inputs:
        if item == "-":
            raise InputError("a cluster job cannot read stdin: give files, folders or URLs")
        if is_url(item):
            if item.startswith("file://"):
                out.extend(unit_sources([file_url_path(item)]))
            else:
                out.extend(expand_url(item, BUILDING_SUFFIXES))
        elif is_cityjson_path(item):
            if not Path(item).is_file():
                raise InputError("no such file", item)
            out.append(item)
        else:
            out.extend(source.name for source in documents([item]))
    return out


def plan_units(inputs: list[str]) -> list[Unit]:
    """The job's units, each with a name no other unit of the job has."""
    sources = unit_sources(inputs)
    if not sources:
        raise InputError("no input given")
    bases = [base_name(s) for s in sources]
    seen: dict[str, int] = {}
    for b in bases:
        seen[b] = seen.get(b, 0) + 1
    units: list[Unit] = []
    names: set[str] = set()
    for source, base in zip(sources, bases, strict=True):
        name = base
        if seen[base] > 1 or name in names:
            name = f"{base}-{hashlib.sha1(source.encode()).hexdigest()[:8]}"
        if name in names:
            raise InputError("given twice", source)
        names.add(name)
        units.append(Unit(name, source))
    return units


__all__ = ["RECORD_SUFFIX", "REPORT_SUFFIX", "SHARD_SUFFIX", "Unit", "base_name", "plan_units",
           "unit_sources"]
