"""What import, validate and generate do to one unit: read its input, write its shard.

Each function reads one local input (a unit's source, made local by
:func:`cityweaver.cluster.storage.local_copy`), writes its CityJSONSeq shard atomically with
the library's own writer (:class:`cityweaver.io.cityjson.CityJSONWriter`: temp file, then
rename) and returns the unit's counts for its record and the job's summary. They are the
single-process commands' library calls, one input at a time, so a shard holds exactly what
``cityweaver COMMAND INPUT --seq`` writes for that input.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from cityweaver.cluster.storage import local_copy
from cityweaver.errors import InputError
from cityweaver.generate.methods import Method
from cityweaver.generate.options import GenerateOptions
from cityweaver.generate.stream import GenerateStream
from cityweaver.io.atomic import atomic_output
from cityweaver.io.citygml import read_citygml
from cityweaver.io.cityjson import CityJSONWriter, write_stream
from cityweaver.io.features import Feature
from cityweaver.io.inputs import open_buildings
from cityweaver.io.jsonable import jsonable
from cityweaver.io.names import shareable_name
from cityweaver.quality import bmqi
from cityweaver.quality.annotate import annotate_feature
from cityweaver.quality.validate import FeatureReport, build_report, parameters, validate_stream


class Extent:
    """A feature stream passed through unchanged, noting the min / max of its real vertex
    coordinates as the document writer does: a shard (CityJSONSeq) has no extent in its
    header, so the record keeps it and ``merge`` writes the extent a single run writes."""

    def __init__(self, stream: Any) -> None:
        self._stream = stream
        self.lo = np.full(3, np.inf)
        self.hi = np.full(3, -np.inf)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._stream, name)

    def __iter__(self) -> Iterator[Feature]:
        for feature in self._stream:
            self.add(feature)
            yield feature

    def add(self, feature: Feature) -> None:
        verts = np.asarray(feature.vertices, dtype=np.float64).reshape(-1, 3)
        if len(verts):
            self.lo = np.minimum(self.lo, verts.min(axis=0))
            self.hi = np.maximum(self.hi, verts.max(axis=0))

    def value(self) -> list[float] | None:
        """[xmin, ymin, zmin, xmax, ymax, zmax], or None for a unit without vertices."""
        if not np.all(np.isfinite(self.lo)):
            return None
        return [*map(float, self.lo), *map(float, self.hi)]


def job_crs(sources: list[str], crs: str, crs_override: str | None) -> str:
    """The CRS every unit of an import job writes in: ``crs`` itself unless ``auto``, else
    the one a single-process import of all the inputs chooses, the first building's (its
    JGD2011 zone), as ``EPSG:N``; then the shards merge, into the bytes of that run. Read
    from the first unit that has a building; ``auto`` stays when none has one."""
    if crs.strip().lower() != "auto":
        return crs
    for source in sources:
        try:
            with local_copy(source) as path:
                stream = read_citygml([path], crs=crs, crs_override=crs_override)
                for _ in stream:
                    return f"EPSG:{stream.epsg}"
        except InputError:  # a bad unit fails on its worker, with its own message
            continue
    return crs


def import_unit(path: str, shard: Path, options: dict[str, Any]) -> dict[str, Any]:
    """Import one CityGML document into ``shard``; its stats for the summary."""
    stream = read_citygml([path], lod=options["lod"], crs=options["crs"],
                          crs_override=options["crs_override"])
    extent = Extent(stream)
    write_stream(extent, str(shard), seq=True)
    stats: dict[str, Any] = {k: v for k, v in stream.stats.items()
                             if isinstance(v, (int, float)) and not isinstance(v, bool)}
    stats["unknown_tags"] = dict(Counter(stream.stats.get("unknown_tags") or {}))
    stats["warning_messages"] = list(stream.stats.get("warning_messages") or [])[:10]
    return {"buildings": int(stats.get("buildings", 0)), "epsg": stream.epsg, "stats": stats,
            "extent": extent.value()}


def validate_unit(path: str, shard: Path, report_path: Path,
                  options: dict[str, Any]) -> dict[str, Any]:
    """Validate one input, write it annotated into ``shard`` and its report beside it."""
    tilt, protrusion, min_lod = options["tilt_tol"], options["protrusion_tol"], options["min_lod"]
    stream = open_buildings([path], lod="all")
    reports: list[FeatureReport] = []
    skipped = 0
    extent = Extent(())
    with CityJSONWriter(str(shard), seq=True,
                        metadata={"cw_bmqi_definition": bmqi.definition()}) as writer:
        for i, (feature, rep) in enumerate(validate_stream(stream, tilt, protrusion, min_lod)):
            if i == 0:  # the CRS and header are the input's, known after its first feature
                writer.epsg = stream.epsg
                writer.extra_metadata = {**stream.metadata, **writer.extra_metadata}
            annotated = annotate_feature(feature, rep)
            extent.add(annotated)
            writer.write(annotated)
            if rep is None:
                skipped += 1
            else:
                reports.append(rep)
    report = build_report(reports, parameters(tilt, protrusion, min_lod), skipped,
                          shareable_name(path))
    with atomic_output(report_path, "w") as fh:
        fh.write(_json(report))
    codes: Counter[int] = Counter()
    buildings_with: Counter[int] = Counter()
    for r in reports:
        codes.update(e["code"] for e in r.errors)
        buildings_with.update(set(r.codes))
    return {"buildings": len(reports) + skipped, "epsg": stream.epsg, "extent": extent.value(),
            "validate": {"validated": len(reports), "valid": sum(r.validity for r in reports),
                         "skipped": skipped, "codes": {str(k): v for k, v in codes.items()},
                         "buildings_with": {str(k): v for k, v in buildings_with.items()},
                         "warnings": sum(len(r.warnings) for r in reports),
                         "bmqi": [round(float(r.bmqi.bmqi), 6) for r in reports
                                  if r.bmqi is not None]}}


def generate_unit(path: str, shard: Path, method: Method,
                  options: GenerateOptions) -> dict[str, Any]:
    """Generate every building of one input into ``shard`` with the worker's ``method``.

    The unit's chunks are numbered from 0 (:class:`GenerateStream`), so its seeds follow the
    unit alone: which worker runs it, and when, changes nothing in its bytes.
    """
    gen = GenerateStream(open_buildings([path]), options, method)
    extent = Extent(gen)
    write_stream(extent, str(shard), seq=True)
    s = gen.summary
    return {"buildings": s.buildings, "epsg": gen.epsg, "extent": extent.value(),
            "generate": {"features": s.features, "buildings": s.buildings, "failed": s.failed,
                         "by_method": dict(s.by_method), "fallbacks": s.fallbacks,
                         "rounds": {str(k): v for k, v in s.rounds.items()},
                         "bmqi": [round(v, 6) for v in s.bmqi], "with_errors": s.with_errors,
                         "counters": dict(gen.counters)}}


def _json(report: dict[str, Any]) -> str:
    return json.dumps(jsonable(report), ensure_ascii=False, indent=1)


__all__ = ["generate_unit", "import_unit", "job_crs", "validate_unit"]
