"""Streaming CityJSON 2.0 / CityJSONSeq writer.

Vertices are quantised once here (``transform`` with millimetre scale, or 1e-8 degrees for
geographic CRSs) and de-duplicated per feature. For a single CityJSON document the CityObjects
and the vertices are spooled to two temporary files as features arrive and joined at the end,
so memory stays flat however many buildings pass through.

Encoding: ``json.dumps(ensure_ascii=False, separators=(",", ":"))`` defines the bytes. orjson
writes the very same bytes for plain JSON values (str, int, bool, None, lists, dicts with str
keys, and floats that ``repr`` prints without an exponent), about 6x faster; a feature holding
anything else (other types, exponent floats, nan) is encoded by ``json`` as before.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import tempfile
from collections.abc import Iterable
from types import TracebackType
from typing import IO, Any, Self

import numpy as np
import orjson

from cityweaver import log
from cityweaver.errors import InputError
from cityweaver.geo.crs import is_geographic
from cityweaver.io.atomic import atomic_output
from cityweaver.io.features import Feature, FeatureStream

CITYJSON_VERSION = "2.0"
METRIC_SCALE = 0.001
GEOGRAPHIC_SCALE = (1e-8, 1e-8, 0.001)
# quantised offsets from translate must stay exact integers (and far inside int64)
MAX_QUANTISED = float(2 ** 53)


def map_boundaries(boundaries: Any, index: np.ndarray) -> Any:
    """Return a copy of nested CityJSON boundaries with every vertex index ``i`` → ``index[i]``."""
    if isinstance(boundaries, list):
        if boundaries and isinstance(boundaries[0], int):
            return index[np.asarray(boundaries, dtype=np.int64)].tolist()
        return [map_boundaries(b, index) for b in boundaries]
    return boundaries


def crs_url(epsg: int) -> str:
    """The CityJSON 2.0 form of a CRS reference."""
    return f"https://www.opengis.net/def/crs/EPSG/0/{epsg}"


class NotPlain(Exception):
    """A feature the fast path does not vouch for: it is written by the general one."""


_SCALARS = frozenset({str, int, bool, type(None)})  # encoded alike by json and orjson
_LISTS = {list}
_STR = {str}


def map_rings(boundaries: list, get: Any) -> list:
    """:func:`map_boundaries` over nested lists of ints only, ``get`` the table's __getitem__.

    A ring is a handful of indices, so a C-level ``map`` over a list beats a numpy fancy
    index (three array conversions per ring); a surface's rings go in one comprehension.
    Anything but lists of ints raises NotPlain (the general path decides).
    """
    if type(boundaries) is not list:
        raise NotPlain
    if not boundaries:
        return []
    head = boundaries[0]
    try:  # any index numpy would take as is maps alike; a float raises (numpy casts it)
        if type(head) is int:
            return list(map(get, boundaries))
        if type(head) is list and head and type(head[0]) is int and \
                set(map(type, boundaries)) == _LISTS:  # a surface: its rings at once
            return [list(map(get, ring)) for ring in boundaries]  # a ring of lists: TypeError
    except TypeError:
        raise NotPlain from None
    return [map_rings(b, get) for b in boundaries]


def _plain(value: Any) -> bool:
    """True when orjson encodes ``value`` to exactly the bytes json.dumps gives.

    Exact types only (subclasses such as numpy scalars go to json); floats outside
    [1e-4, 1e16) are written with an exponent in a different form (``1e-08`` vs ``1e-8``),
    and nan/inf compare false, so both go to json too. A container whose items are all
    scalars is checked by one C-level pass over their types.
    """
    t = type(value)
    if t is dict:
        if not set(map(type, value)) <= _STR:
            return False
        items: Any = value.values()
    elif t is list or t is tuple:
        items = value
    elif t is float:
        return value == 0.0 or 1e-4 <= abs(value) < 1e16
    else:
        return t in _SCALARS
    return set(map(type, items)) <= _SCALARS or all(map(_plain, items))


def _plain_except(mapping: dict[str, Any], skip: str | None) -> bool:
    """:func:`_plain` for a dict, leaving out the value under ``skip``."""
    return set(map(type, mapping)) <= _STR and \
        all(map(_plain, [v for k, v in mapping.items() if k != skip]))


def _plain_geometry(g: dict[str, Any], get: Any) -> dict[str, Any]:
    """``{**g, "boundaries": mapped}`` (key order kept) when the rest of ``g`` is plain."""
    if not _plain_except(g, "boundaries"):
        raise NotPlain
    return {**g, "boundaries": map_rings(g["boundaries"], get)}


def _dumps(value: Any) -> str:
    """The compact json.dumps form (see the module docstring)."""
    return json.dumps(value, ensure_ascii=False, separators=(",", ":"), allow_nan=False)


_PACK = np.array([1 << 42, 1 << 21, 1], dtype=np.int64)


def unique_rows(ints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(ints, axis=0, return_inverse=True)`` for (n, 3) int64: same sorted rows.

    One building's quantised coordinates span far less than 2**21 steps per axis, so the rows
    pack (offset by their minimum, which keeps the order) into one int64 key whose order is
    the rows' lexicographic order; one argsort of that replaces ``unique(axis=0)``'s
    structured-dtype sort (~3x cheaper). Wider spans take ``np.unique`` itself.
    """
    n = len(ints)
    if n == 0:
        return ints, np.zeros(0, dtype=np.intp)
    q = ints - ints.min(axis=0)
    if int(q.max()) >= 1 << 21:
        uniq, inverse = np.unique(ints, axis=0, return_inverse=True)
        return uniq, np.asarray(inverse).reshape(-1)
    key = q @ _PACK  # (x << 42) | (y << 21) | z: the fields do not overlap
    order = key.argsort()
    sorted_key = key[order]
    first = np.empty(n, dtype=bool)
    first[0] = True
    np.not_equal(sorted_key[1:], sorted_key[:-1], out=first[1:])
    inverse = np.empty(n, dtype=np.intp)
    inverse[order] = np.cumsum(first) - 1
    return ints[order[first]], inverse


class CityJSONWriter:
    """Write Features as CityJSON 2.0 (``seq=False``) or CityJSONSeq (``seq=True``).

    Use as a context manager; the output appears at ``target`` only if the block succeeds.
    The header is written when the first feature arrives (its CRS may only be known then).
    """

    def __init__(self, target: str | None, seq: bool = False, metadata: dict | None = None,
                 epsg: int | None = None):
        self.target = target
        self.seq = seq
        self.extra_metadata = dict(metadata or {})
        self.epsg = epsg
        self.count = 0
        self._out_cm: contextlib.AbstractContextManager[IO[str]] | None = None
        self._out: IO[str] | None = None
        self._to_stdout = target is None or str(target) == "-"
        self._objects: IO[str] | None = None
        self._verts: IO[str] | None = None
        self._nverts = 0
        self._nobjects = 0
        self._started = False  # the header (seq) and the transform are made at the first feature
        self._translate = np.zeros(3)
        self._scale = np.ones(3)
        self._lo = np.full(3, np.inf)
        self._hi = np.full(3, -np.inf)
        self._ids: set[str] = set()  # every CityObject id written: JSON keys must be unique
        self.renamed = 0

    # context management -------------------------------------------------------------
    def __enter__(self) -> Self:
        self._out_cm = atomic_output(self.target, "w")
        self._out = self._out_cm.__enter__()
        if not self.seq:
            self._objects = tempfile.TemporaryFile("w+", encoding="utf-8")
            self._verts = tempfile.TemporaryFile("w+", encoding="utf-8")
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        failure: BaseException | None = exc
        try:
            if exc_type is None:
                if not self._started:
                    self._start(np.zeros((0, 3)))
                if not self.seq:
                    self._finish_document()
        except BaseException as e:  # the document's end failed (disk full): roll back, too
            failure = e
            raise
        finally:
            for fh in (self._objects, self._verts):
                if fh is not None:
                    fh.close()
            assert self._out_cm is not None
            if failure is None:
                self._out_cm.__exit__(None, None, None)
            else:
                self._out_cm.__exit__(type(failure), failure, failure.__traceback__)

    # public ---------------------------------------------------------------------------
    def write(self, feature: Feature) -> None:
        """Quantise and write one feature (in seq mode to stdout, flushed at once)."""
        feature = self._unique_ids(feature)
        verts = np.asarray(feature.vertices, dtype=np.float64).reshape(-1, 3)
        if not np.isfinite(verts).all():
            raise InputError("vertex coordinates are not finite numbers (NaN or Infinity)",
                             str(feature.id))
        if not self._started:
            self._start(verts)
        if len(verts) and not self.seq:  # the extent is in the document's header only
            self._lo = np.minimum(self._lo, verts.min(axis=0))
            self._hi = np.maximum(self._hi, verts.max(axis=0))
        q = verts - self._translate
        q /= self._scale
        if len(q) and np.abs(q).max() >= MAX_QUANTISED:
            raise InputError(f"coordinates too far from the others ({np.abs(verts).max():.3g}): "
                             "beyond CityJSON's integer vertex range", str(feature.id))
        ints = np.rint(q, out=q).astype(np.int64)  # rint: np.round(x) without its wrapper
        uniq, inverse = unique_rows(ints)
        if not self.seq:
            inverse = inverse + self._nverts
        text = self._encode_plain(feature, inverse, uniq)
        if text is None:  # the general path: json for everything
            try:
                text = self._encode_general(feature, inverse, uniq)
            except ValueError as e:  # json's allow_nan=False: NaN/Infinity are not JSON
                raise InputError(f"a value is not a finite number ({e})",
                                 str(feature.id)) from None
        self._emit(text, len(feature.city_objects), len(uniq))
        self.count += 1

    def _unique_ids(self, feature: Feature) -> Feature:
        """``feature`` with every CityObject id not written before: a repeated id (two
        Buildings with one gml:id) gets a ``_2``, ``_3``… suffix, keeps the original in
        ``cw_original_id`` and is warned about; a JSON reader would keep one of the two."""
        objects = feature.city_objects
        clash = [k for k in objects if k in self._ids]
        if not clash:
            self._ids.update(objects)
            return feature
        new: dict[str, str] = {}
        for k in clash:
            n = 2
            while f"{k}_{n}" in self._ids or f"{k}_{n}" in objects:
                n += 1
            new[k] = f"{k}_{n}"
        out: dict[str, dict[str, Any]] = {}
        for k, obj in objects.items():
            obj = dict(obj)
            for rel in ("parents", "children"):
                if isinstance(obj.get(rel), list):
                    obj[rel] = [new.get(x, x) for x in obj[rel]]
            if k in new:
                obj["attributes"] = {**(obj.get("attributes") or {}), "cw_original_id": k}
            out[new.get(k, k)] = obj
        for k in clash:
            log.warn(f"duplicate CityObject id {k!r}: written as {new[k]!r} "
                     "(cw_original_id keeps the original)")
        self.renamed += len(clash)
        self._ids.update(out)
        return Feature(new.get(feature.id, feature.id), out, feature.vertices)

    def _encode_general(self, feature: Feature, inverse: np.ndarray, uniq: np.ndarray
                        ) -> str | tuple[str, str]:
        """The feature's text by json (every value type json knows; NaN refused)."""
        objects = self._remap_objects(feature, inverse)
        if self.seq:
            return _dumps({"type": "CityJSONFeature", "id": feature.id,
                           "CityObjects": objects, "vertices": uniq.tolist()})
        text = ",".join(json.dumps(oid, ensure_ascii=False) + ":" + _dumps(obj)
                        for oid, obj in objects.items())
        verts_text = ",".join(f"[{a},{b},{c}]" for a, b, c in uniq.tolist())
        return text, verts_text

    def _encode_plain(self, feature: Feature, inverse: np.ndarray,
                      uniq: np.ndarray) -> str | tuple[str, str] | None:
        """The feature's text by orjson (seq: the line; else the CityObjects members and the
        vertices), or None when it holds anything orjson might write differently."""
        try:
            objects = self._remap_plain(feature, inverse.tolist().__getitem__)
            if self.seq:
                if type(feature.id) is not str:
                    return None
                line = {"type": "CityJSONFeature", "id": feature.id, "CityObjects": objects,
                        "vertices": uniq}  # an int64 array: digits as tolist() gives them
                return orjson.dumps(line, option=orjson.OPT_SERIALIZE_NUMPY).decode()
            # {"a":{..},"b":{..}} without its braces is the members joined by ","
            members = orjson.dumps(objects).decode()[1:-1]
            verts_text = orjson.dumps(uniq, option=orjson.OPT_SERIALIZE_NUMPY).decode()[1:-1]
            return members, verts_text
        except (NotPlain, TypeError):  # TypeError: orjson refused a value
            return None

    def _emit(self, text: str | tuple[str, str], n_objects: int, n_verts: int) -> None:
        """Write one feature's text: a seq line, or spooled members and vertices."""
        if isinstance(text, str):  # seq
            out = _opened(self._out)
            out.write(text + "\n")
            if self._to_stdout:  # a reader at the other end of a pipe; a file is renamed
                out.flush()  # into place at the end, so flushing it buys nothing
            return
        members, verts_text = text
        if members:
            _opened(self._objects).write(("," if self._nobjects else "") + members)
        self._nobjects += n_objects
        if verts_text:
            _opened(self._verts).write(("," if self._nverts else "") + verts_text)
        self._nverts += n_verts

    # internals --------------------------------------------------------------------------
    def _remap_objects(self, feature: Feature, index: np.ndarray) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for oid, obj in feature.city_objects.items():
            obj = dict(obj)
            if obj.get("geometry"):
                obj["geometry"] = [
                    {**g, "boundaries": map_boundaries(g["boundaries"], index)}
                    for g in obj["geometry"]
                ]
            out[oid] = obj
        return out

    def _remap_plain(self, feature: Feature, get: Any) -> dict[str, Any]:
        """:meth:`_remap_objects` for the orjson path (same keys in the same order);
        NotPlain unless every value is :func:`_plain` (boundaries: see :func:`map_rings`)."""
        out: dict[str, Any] = {}
        for oid, obj in feature.city_objects.items():
            if type(oid) is not str:
                raise NotPlain
            obj = dict(obj)
            geometry = obj.get("geometry")
            if not _plain_except(obj, "geometry" if geometry else None):
                raise NotPlain
            if geometry:
                obj["geometry"] = [_plain_geometry(g, get) for g in geometry]
            out[oid] = obj
        return out

    def _start(self, first_vertices: np.ndarray) -> None:
        self._started = True
        geographic = is_geographic(self.epsg)
        self._scale = np.array(GEOGRAPHIC_SCALE if geographic else (METRIC_SCALE,) * 3)
        if len(first_vertices):
            step = 1.0 if geographic else 1000.0
            self._translate = np.floor(first_vertices.min(axis=0) / step) * step
        else:
            self._translate = np.zeros(3)
        if self.seq:
            header = self._header()
            header["CityObjects"] = {}
            header["vertices"] = []
            out = _opened(self._out)
            out.write(json.dumps(header, ensure_ascii=False, separators=(",", ":")) + "\n")
            out.flush()

    def _header(self) -> dict[str, Any]:
        metadata: dict[str, Any] = {}
        if self.epsg is not None:
            metadata["referenceSystem"] = crs_url(self.epsg)
        if np.all(np.isfinite(self._lo)):
            metadata["geographicalExtent"] = [*map(float, self._lo), *map(float, self._hi)]
        metadata.update(self.extra_metadata)
        return {
            "type": "CityJSON",
            "version": CITYJSON_VERSION,
            "transform": {"scale": self._scale.tolist(), "translate": self._translate.tolist()},
            "metadata": metadata,
        }

    def _finish_document(self) -> None:
        header = self._header()
        head = json.dumps(header, ensure_ascii=False, separators=(",", ":"))
        out, objects, verts = _opened(self._out), _opened(self._objects), _opened(self._verts)
        out.write(head[:-1] + ',"CityObjects":{')
        objects.seek(0)
        shutil.copyfileobj(objects, out)
        out.write('},"vertices":[')
        verts.seek(0)
        shutil.copyfileobj(verts, out)
        out.write("]}\n")


def _opened(fh: IO[str] | None) -> IO[str]:
    """A file of the writer, which exists between ``__enter__`` and ``__exit__`` only."""
    if fh is None:
        raise RuntimeError("CityJSONWriter is used outside its with-block")
    return fh


def write_stream(stream: FeatureStream | Iterable[Feature], target: str | None, seq: bool = False,
                 metadata: dict | None = None, epsg: int | None = None) -> int:
    """Write every feature of ``stream`` to ``target`` (``None``/``-`` = stdout); return count.

    The CRS is taken from ``epsg`` or else from ``stream.epsg`` once the first feature is read.
    """
    it = iter(stream)
    first = next(it, None)
    code = epsg if epsg is not None else getattr(stream, "epsg", None)
    meta = {**getattr(stream, "metadata", {}), **(metadata or {})}
    with CityJSONWriter(target, seq=seq, metadata=meta, epsg=code) as w:
        if first is not None:
            w.write(first)
            for f in it:
                w.write(f)
        return w.count
