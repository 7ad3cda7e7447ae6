"""Read CityJSON (1.0/1.1/2.0 documents) and CityJSONSeq into Features.

Documents are split into one Feature per top-level CityObject (an object without ``parents``)
with all its descendants; vertices are de-quantised with ``transform`` and re-indexed per
feature. CityJSON 1.x is upgraded on read: the differences that matter here are the optional
``transform``, the CRS spelling and numeric ``lod`` values (strings in 2.0), handled below.
CityJSONSeq is read line by line, so a sequence of any length streams in flat memory.

JSON is parsed by orjson (json where orjson would read a value differently: an integer beyond
64 bits, which it makes a float, or text json accepts and orjson refuses, such as NaN; json also
gives the error messages), and each feature's boundaries are re-indexed through a lookup table
of its own vertices, a C-level ``map`` per ring (Rotterdam Delfshaven, 853 buildings, CPU best
of 5 on the shared host: 0.46-0.51 s with json and a numpy call per ring, 0.34-0.40 s so).
"""

from __future__ import annotations

import json
import sys
from collections.abc import Iterator
from itertools import chain
from pathlib import Path
from typing import IO, Any

import numpy as np
import orjson

from cityweaver import log
from cityweaver.errors import InputError
from cityweaver.io.arrays import sorted_unique
from cityweaver.io.cityjson.writer import NotPlain, map_boundaries, map_rings
from cityweaver.io.features import Feature

SUPPORTED_VERSIONS = ("1.0", "1.1", "2.0")


def epsg_from_url(url: str | None) -> int | None:
    """Parse the EPSG code out of a CityJSON referenceSystem (1.x urn or 2.0 url forms)."""
    if not url:
        return None
    tail = url.rstrip("/").replace("::", ":").split("/")[-1].split(":")[-1]
    return int(tail) if tail.isdigit() else None


# every digit → "0", every other byte → " ": 20 zeros in a row are a number of 20 digits or
# more, which orjson may read as a float where json reads an int (> 64 bits); one C-level pass
# (a regular expression takes ten times as long on a document full of coordinates)
_DIGITS = bytes(48 if 48 <= c <= 57 else 32 for c in range(256))
_LONG = b"0" * 20


def loads(text: str) -> Any:
    """``json.loads(text)``, by orjson where it reads the same (see the module's docstring)."""
    data = text.encode("utf-8", "surrogatepass")
    if _LONG not in data.translate(_DIGITS):
        try:
            return orjson.loads(data)
        except orjson.JSONDecodeError:
            pass
    return json.loads(text)


MAX_COORDINATE = 1e10  # metres (or degrees): beyond any CRS's range, a broken number


def _real_vertices(doc: dict[str, Any], path: str | None = None, line: int | None = None
                   ) -> np.ndarray:
    """The document's (or feature's) vertices with its ``transform`` applied, checked once
    here so that no command behind the reader sees a malformed or non-finite coordinate."""
    try:
        verts = np.asarray(doc.get("vertices", []), dtype=np.float64)
        if verts.size == 0:
            verts = verts.reshape(0, 3)
        if verts.ndim != 2 or verts.shape[1] != 3:
            raise ValueError("not a list of [x, y, z]")
        tr = doc.get("transform")
        if tr:
            if not isinstance(tr, dict):
                raise InputError("transform is not an object", path, line)
            scale = np.asarray(tr.get("scale"), dtype=np.float64).reshape(3)
            translate = np.asarray(tr.get("translate"), dtype=np.float64).reshape(3)
            with np.errstate(over="ignore", invalid="ignore"):  # non-finite: refused below
                verts = verts * scale + translate
    except (ValueError, TypeError) as e:
        raise InputError(f"vertices or transform malformed ({e})", path, line) from None
    bad = ~np.isfinite(verts).all(axis=1) | (np.abs(verts) > MAX_COORDINATE).any(axis=1)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise InputError(f"vertex {k} is not a usable coordinate ({verts[k].tolist()}); "
                         f"{int(bad.sum())} such vertices", path, line)
    return verts


def _lod_as_string(geometry: dict[str, Any]) -> dict[str, Any]:
    """CityJSON 1.0/1.1 allowed a numeric ``lod`` (3DBAG writes 1.2, 2.2); 2.0 requires a
    string, and a number fails the schema's geometry ``oneOf``. Upgrade on read."""
    lod = geometry.get("lod")
    if isinstance(lod, (int, float)) and not isinstance(lod, bool):
        return {"lod": str(lod)}
    return {}


_INT = {int}


# how deep each geometry type nests its vertex indices
BOUNDARY_DEPTH = {"MultiPoint": 1, "MultiLineString": 2, "MultiSurface": 3,
                  "CompositeSurface": 3, "Solid": 4, "MultiSolid": 5, "CompositeSolid": 5}


def checked_indices(g: Any, n: int, where: str, path: str | None = None,
                    line: int | None = None) -> list[int]:
    """The vertex indices of geometry ``g``, flat; an InputError naming ``where`` (object and
    geometry) unless they are integers in [0, n) nested as deep as its type requires. Checked
    once here, so that no command behind the reader meets index -1 (silently the last vertex)
    or "3", 1.5, null, or a Solid holding MultiSurface boundaries."""
    if not isinstance(g, dict):
        raise InputError(f"{where}: a geometry is not an object", path, line)
    kind = g.get("type")
    want = BOUNDARY_DEPTH.get(kind) if isinstance(kind, str) else None
    if want is None:
        raise InputError(f"{where}: unknown geometry type {g.get('type')!r}", path, line)
    level = g.get("boundaries")
    if type(level) is not list:
        raise InputError(f"{where}: boundaries is not a list", path, line)
    depth = 1
    try:
        while level and type(level[0]) is list:
            level = list(chain.from_iterable(level))
            depth += 1
    except TypeError:  # a number beside a list
        level = None
    if level == []:
        return []
    if level is None or depth != want or not set(map(type, level)) <= _INT:
        raise InputError(f"{where}: a {g['type']}'s boundaries must be lists nested {want} "
                         "deep around integer vertex indices", path, line)
    try:
        arr = np.asarray(level, dtype=np.int64)
    except OverflowError:
        raise InputError(f"{where}: a vertex index beyond 64 bits", path, line) from None
    if arr.min() < 0 or arr.max() >= n:
        bad = int(arr[(arr < 0) | (arr >= n)][0])
        raise InputError(f"{where}: vertex index {bad} out of range (the file has {n} "
                         "vertices)", path, line)
    if "semantics" in g:
        _check_semantics(g["semantics"], g["boundaries"], want, f"{where} semantics", path,
                         line)
    lod = g.get("lod")
    if "lod" in g and (isinstance(lod, bool) or not isinstance(lod, (str, int, float))):
        raise InputError(f"{where}: lod is not a number or string", path, line)
    return level


def _check_semantics(sem: Any, boundaries: list, depth: int, where: str, path: str | None,
                     line: int | None) -> None:
    """``semantics``: an object whose ``surfaces`` are objects with a string ``type`` and whose
    ``values`` mirror the boundaries down to the surfaces, each an index into ``surfaces`` or
    null (CityJSON 2.0 §3.3.2)."""
    def bad(what: str) -> InputError:
        return InputError(f"{where}: {what}", path, line)

    if not isinstance(sem, dict):
        raise bad("not an object")
    surfaces = sem.get("surfaces")
    if not isinstance(surfaces, list) or not all(
            isinstance(s, dict) and isinstance(s.get("type"), str) for s in surfaces):
        raise bad("surfaces must be a list of objects with a type")
    values = sem.get("values")
    if values is None:
        return

    def walk(v: Any, b: Any, level: int) -> None:
        if level == depth - 2:  # b is one surface (its rings); v its surface index
            if v is not None and (type(v) is not int or not 0 <= v < len(surfaces)):
                raise bad(f"value {v!r} is not an index of its {len(surfaces)} surfaces")
            return
        if type(v) is not list or len(v) != len(b):
            raise bad("values do not follow the boundaries")
        for vv, bb in zip(v, b, strict=True):
            walk(vv, bb, level + 1)

    if depth < 3:  # points and lines: values are one per primitive
        return
    walk(values, boundaries, 0)


def _make_feature(root_id: str, objects: dict[str, dict], verts: np.ndarray,
                  path: str | None = None, line: int | None = None) -> Feature:
    """Copy objects, keeping only the vertices they use, re-indexed from 0."""
    used: list[int] = []
    for oid, obj in objects.items():
        geoms = obj.get("geometry", []) or []
        if not isinstance(geoms, list):
            raise InputError(f"{oid}: geometry is not a list", path, line)
        for k, g in enumerate(geoms):
            if isinstance(g, dict) and g.get("type") == "GeometryInstance":
                continue
            used.extend(checked_indices(g, len(verts), f"{oid} geometry {k}", path, line))
    uniq = sorted_unique(np.asarray(used, dtype=np.int64))
    # the feature's own table (old index → new); a whole-document array only for boundaries
    # the table cannot map (not plain lists of ints, or negative indices)
    get = dict(zip(uniq.tolist(), range(len(uniq)), strict=True)).__getitem__ \
        if not len(uniq) or uniq[0] >= 0 else None
    remap: np.ndarray | None = None

    def mapped(b: Any) -> Any:
        nonlocal remap
        if get is not None:
            try:
                return map_rings(b, get)
            except (NotPlain, KeyError):
                pass
        if remap is None:
            remap = np.full(len(verts), -1, dtype=np.int64)
            remap[uniq] = np.arange(len(uniq))
        return map_boundaries(b, remap)

    out: dict[str, dict] = {}
    for oid, obj in objects.items():
        obj = dict(obj)
        geoms = obj.get("geometry")
        if geoms:
            obj["geometry"] = [
                {**g, "boundaries": mapped(g["boundaries"]), **_lod_as_string(g)}
                for g in geoms if g.get("type") != "GeometryInstance"
            ]
        out[oid] = obj
    return Feature(root_id, out, verts[uniq])


def _descendants(root: str, objects: dict[str, dict]) -> dict[str, dict]:
    picked: dict[str, dict] = {}
    todo = [root]
    while todo:
        oid = todo.pop(0)
        if oid in picked or oid not in objects:
            continue
        picked[oid] = objects[oid]
        todo.extend(objects[oid].get("children", []) or [])
    return picked


def check_object(oid: str, obj: Any, path: str | None = None, line: int | None = None
                 ) -> None:
    """A CityObject's own structure (its geometries are checked with the vertices): an
    object, a string type, attributes an object, parents and children lists of ids."""
    if not isinstance(obj, dict):
        raise InputError(f"CityObject {oid!r} is not an object", path, line)
    if not isinstance(obj.get("type"), str):
        raise InputError(f"{oid}: type is not a string", path, line)
    if "attributes" in obj and not isinstance(obj["attributes"], (dict, type(None))):
        raise InputError(f"{oid}: attributes is not an object", path, line)
    for rel in ("parents", "children"):
        ids = obj.get(rel)
        if ids is not None and (not isinstance(ids, list)
                                or not all(isinstance(i, str) for i in ids)):
            raise InputError(f"{oid}: {rel} is not a list of ids", path, line)


def feature_roots(objects: dict[str, Any], path: str | None = None) -> list[str]:
    """Ids of the objects that start a feature: those without parents, and those whose
    parents are all missing from the document (with a warning: a child whose parent was
    lost would otherwise vanish)."""
    roots = []
    for oid, obj in objects.items():
        check_object(oid, obj, path)
        parents = obj.get("parents") or []
        if not parents:
            roots.append(oid)
        elif not any(p in objects for p in parents):
            log.warn(f"{path}: {oid}: parent {parents[0]!r} is not in the file; kept as a "
                     "feature of its own")
            roots.append(oid)
    return roots


def _check_version(doc: dict[str, Any], path: str) -> None:
    version = str(doc.get("version", ""))
    if not any(version == v or version.startswith(v + ".") for v in SUPPORTED_VERSIONS):
        raise InputError(f"unsupported CityJSON version {version!r} (expected 1.0, 1.1 or 2.0)",
                         path)


class CityJSONStream:
    """FeatureStream over a CityJSON document or a CityJSONSeq file / stdin (``-``)."""

    def __init__(self, path: str | Path):
        self.path = str(path)
        self.epsg: int | None = None
        self.metadata: dict[str, Any] = {}
        self.header: dict[str, Any] = {}
        self.stats = {"files": 1, "buildings": 0, "features": 0}

    def __iter__(self) -> Iterator[Feature]:
        fh = _open_text(self.path)
        try:
            first, one_line = _first_json_value(fh, self.path)
            if first is None:
                raise InputError("empty file: no CityJSON found", self.path)
            if not isinstance(first, dict) or first.get("type") != "CityJSON":
                kind = first.get("type") if isinstance(first, dict) else type(first).__name__
                raise InputError(f"not CityJSON (type {kind!r})", self.path)
            yield from self._iter_document(first)
            if one_line:  # a CityJSONSeq: the header line, then one CityJSONFeature a line
                yield from self._iter_seq(first, fh)
        finally:
            if fh is not sys.stdin:
                fh.close()

    def _set_header(self, doc: dict[str, Any]) -> None:
        _check_version(doc, self.path)
        self.header = {k: v for k, v in doc.items() if k not in ("CityObjects", "vertices")}
        meta = doc.get("metadata") or {}
        if not isinstance(meta, dict):
            raise InputError("metadata is not an object", self.path)
        crs = meta.get("referenceSystem")
        if crs is None and isinstance(meta.get("crs"), dict):  # CityJSON 1.0
            crs = str(meta["crs"].get("epsg", ""))
        if crs is not None and not isinstance(crs, str):
            raise InputError("metadata.referenceSystem is not a string", self.path)
        self.epsg = epsg_from_url(crs)
        self.metadata = {k: v for k, v in meta.items()
                         if k not in ("referenceSystem", "geographicalExtent")}

    def _iter_document(self, doc: dict[str, Any]) -> Iterator[Feature]:
        self._set_header(doc)
        objects = doc.get("CityObjects", {})
        if not isinstance(objects, dict):
            raise InputError("CityObjects is not an object", self.path)
        verts = _real_vertices(doc, self.path)
        emitted: set[str] = set()
        for oid in feature_roots(objects, self.path):
            obj = objects[oid]
            self.stats["features"] += 1
            if obj.get("type") == "Building":
                self.stats["buildings"] += 1
            members = _descendants(oid, objects)
            emitted.update(members)
            if obj.get("parents"):  # an orphan: no dangling reference in what we write
                members[oid] = {k: v for k, v in obj.items() if k != "parents"}
            yield _make_feature(oid, members, verts, self.path)
        lost = [k for k in objects if k not in emitted]
        if lost:  # only a parent/child cycle leaves objects unreached
            raise InputError(f"parent/child cycle: {', '.join(lost[:5])}"
                             f"{' …' if len(lost) > 5 else ''} ({len(lost)} objects) reach no "
                             "object without parents", self.path)

    def _iter_seq(self, header: dict[str, Any], fh: IO[str]) -> Iterator[Feature]:
        self._set_header(header)
        tr = header.get("transform")
        for lineno, line in enumerate(fh, start=2):
            line = line.strip()
            if not line:
                continue
            try:
                feat = loads(line)
            except json.JSONDecodeError as e:
                raise InputError(f"malformed JSON in CityJSONSeq: {e.msg}", self.path,
                                 lineno) from None
            if not isinstance(feat, dict) or feat.get("type") != "CityJSONFeature":
                got = feat.get("type") if isinstance(feat, dict) else type(feat).__name__
                raise InputError(f"expected a CityJSONFeature, got {got!r}", self.path, lineno)
            if tr and "transform" not in feat:
                feat["transform"] = tr
            verts = _real_vertices(feat, self.path, lineno)
            objects = feat.get("CityObjects", {})
            if not isinstance(objects, dict):
                raise InputError("CityObjects is not an object", self.path, lineno)
            for oid, obj in objects.items():
                check_object(oid, obj, self.path, lineno)
            root = feat.get("id") or next(
                (k for k, o in objects.items() if not o.get("parents")), None)
            if root is None:
                continue
            self.stats["features"] += 1
            if objects.get(root, {}).get("type") == "Building":
                self.stats["buildings"] += 1
            yield _make_feature(root, _descendants(root, objects), verts, self.path, lineno)


def _open_text(path: str) -> IO[str]:
    if path == "-":
        return sys.stdin
    try:
        return open(path, encoding="utf-8")
    except OSError as e:
        raise InputError(f"cannot open: {e.strerror}", path) from None


def _first_json_value(fh: IO[str], path: str) -> tuple[Any, bool]:
    """Read the first JSON value: a CityJSONSeq header line, or a whole (pretty) document.

    Returns the value and whether it came from a single line (then further lines, if any, are
    CityJSONFeatures).
    """
    first_line = fh.readline()
    while first_line and not first_line.strip():
        first_line = fh.readline()
    if not first_line:
        return None, False
    try:
        return loads(first_line), True
    except json.JSONDecodeError:
        pass
    text = first_line + fh.read()
    try:
        return loads(text), False
    except json.JSONDecodeError as e:
        raise InputError(f"malformed JSON: {e.msg}", path, e.lineno) from None


def read_cityjson(path: str | Path) -> CityJSONStream:
    """A FeatureStream over a CityJSON or CityJSONSeq file (or ``-`` for stdin)."""
    return CityJSONStream(path)


def is_cityjson_path(path: str | Path) -> bool:
    p = str(path).lower()
    return p == "-" or p.endswith((".json", ".jsonl", ".city.json", ".city.jsonl", ".cjseq"))


__all__ = ["CityJSONStream", "is_cityjson_path", "read_cityjson"]
