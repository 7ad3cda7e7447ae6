"""Streaming CityJSON 2.0 / CityJSONSeq writer.

Vertices are quantised once here (``transform`` with millimetre scale, or 1e-8 degrees for
geographic CRSs) and de-duplicated per feature. For a single CityJSON document the CityObjects
and the vertices are spooled to two temporary files as features arrive and joined at the end,
so memory stays flat however many buildings pass through.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from collections.abc import Iterable
from typing import IO, Any, Self

import numpy as np

from cityweaver.atomic import atomic_output
from cityweaver.cityjson.model import Feature, FeatureStream, crs_url

CITYJSON_VERSION = "2.0"
METRIC_SCALE = 0.001
GEOGRAPHIC_SCALE = (1e-8, 1e-8, 0.001)


def _is_geographic(epsg: int | None) -> bool:
    if epsg is None:
        return False
    from pyproj import CRS
    from pyproj.exceptions import CRSError

    try:
        return CRS.from_epsg(epsg).is_geographic
    except CRSError:  # unknown code: treat as projected metres
        return False


def map_boundaries(boundaries: Any, index: np.ndarray) -> Any:
    """Return a copy of nested CityJSON boundaries with every vertex index ``i`` → ``index[i]``."""
    if isinstance(boundaries, list):
        if boundaries and isinstance(boundaries[0], int):
            return index[np.asarray(boundaries, dtype=np.int64)].tolist()
        return [map_boundaries(b, index) for b in boundaries]
    return boundaries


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
        self._out_cm = None
        self._out: IO[str] | None = None
        self._objects: IO[str] | None = None
        self._verts: IO[str] | None = None
        self._nverts = 0
        self._nobjects = 0
        self._translate: np.ndarray | None = None
        self._scale: np.ndarray | None = None
        self._lo = np.full(3, np.inf)
        self._hi = np.full(3, -np.inf)

    # context management -------------------------------------------------------------
    def __enter__(self) -> Self:
        self._out_cm = atomic_output(self.target, "w")
        self._out = self._out_cm.__enter__()
        if not self.seq:
            self._objects = tempfile.TemporaryFile("w+", encoding="utf-8")
            self._verts = tempfile.TemporaryFile("w+", encoding="utf-8")
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        try:
            if exc_type is None:
                if self._translate is None:
                    self._start(np.zeros((0, 3)))
                if not self.seq:
                    self._finish_document()
        finally:
            for fh in (self._objects, self._verts):
                if fh is not None:
                    fh.close()
            assert self._out_cm is not None
            self._out_cm.__exit__(exc_type, exc, tb)
        return False

    # public ---------------------------------------------------------------------------
    def write(self, feature: Feature) -> None:
        """Quantise and write one feature (flushed at once in seq mode)."""
        verts = np.asarray(feature.vertices, dtype=np.float64).reshape(-1, 3)
        if self._translate is None:
            self._start(verts)
        if len(verts):
            self._lo = np.minimum(self._lo, verts.min(axis=0))
            self._hi = np.maximum(self._hi, verts.max(axis=0))
        ints = np.round((verts - self._translate) / self._scale).astype(np.int64)
        uniq, inverse = np.unique(ints, axis=0, return_inverse=True) if len(ints) else (ints, ints)
        inverse = np.asarray(inverse).reshape(-1)
        if self.seq:
            objects = self._remap_objects(feature, inverse)
            line = {"type": "CityJSONFeature", "id": feature.id, "CityObjects": objects,
                    "vertices": uniq.tolist()}
            self._out.write(json.dumps(line, ensure_ascii=False, separators=(",", ":")) + "\n")
            self._out.flush()
        else:
            objects = self._remap_objects(feature, inverse + self._nverts)
            for oid, obj in objects.items():
                sep = "," if self._nobjects else ""
                self._nobjects += 1
                self._objects.write(sep + json.dumps(oid, ensure_ascii=False) + ":"
                                    + json.dumps(obj, ensure_ascii=False, separators=(",", ":")))
            if len(uniq):
                body = ",".join(f"[{a},{b},{c}]" for a, b, c in uniq.tolist())
                self._verts.write(("," if self._nverts else "") + body)
            self._nverts += len(uniq)
        self.count += 1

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

    def _start(self, first_vertices: np.ndarray) -> None:
        geographic = _is_geographic(self.epsg)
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
            self._out.write(json.dumps(header, ensure_ascii=False, separators=(",", ":")) + "\n")
            self._out.flush()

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
        out = self._out
        out.write(head[:-1] + ',"CityObjects":{')
        self._objects.seek(0)
        shutil.copyfileobj(self._objects, out)
        out.write('},"vertices":[')
        self._verts.seek(0)
        shutil.copyfileobj(self._verts, out)
        out.write("]}\n")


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
