"""``validate --cluster``: one input validated, annotated into its shard, with its report.

Per unit, the single-process validate's library calls: the annotated shard holds the bytes
``cityweaver validate INPUT -o x.city.jsonl`` writes, ``NAME.report.json`` its report; the
record keeps the counts, codes and BMQI values the job's summary (:func:`validate_lines`)
is made of.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from cityweaver.cluster.extent import Extent
from cityweaver.cluster.tasks import UnitTask
from cityweaver.io.atomic import atomic_output
from cityweaver.io.cityjson import CityJSONWriter
from cityweaver.io.inputs import open_buildings
from cityweaver.io.jsonable import jsonable
from cityweaver.io.names import shareable_name
from cityweaver.quality import bmqi
from cityweaver.quality.annotate import annotate_feature
from cityweaver.quality.validate import (
    DESCRIPTIONS_ALL,
    FeatureReport,
    build_report,
    parameters,
    validate_stream,
)


def validate_work(task: UnitTask, path: str, shard: Path, record: dict[str, Any]
                  ) -> dict[str, Any]:
    """Validate one input, write it annotated into ``shard`` and its report beside it."""
    options = task.options
    report_path = Path(task.out_dir) / task.unit.report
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


def _json(report: dict[str, Any]) -> str:
    return json.dumps(jsonable(report), ensure_ascii=False, indent=1)


def validate_lines(records: list[dict[str, Any]], seconds: float) -> list[str]:
    """validate's summary lines over the units: counts, codes, BMQI."""
    validated = valid = skipped = 0
    codes: Counter[str] = Counter()
    with_code: Counter[str] = Counter()
    scores: list[float] = []
    for r in records:
        v = r.get("validate") or {}
        validated += int(v.get("validated", 0))
        valid += int(v.get("valid", 0))
        skipped += int(v.get("skipped", 0))
        codes.update(v.get("codes") or {})
        with_code.update(v.get("buildings_with") or {})
        scores.extend(float(x) for x in v.get("bmqi") or [])
    lines = [f"buildings validated {validated}, valid {valid}, invalid {validated - valid}"
             + (f", without LoD2 geometry {skipped} (not validated)" if skipped else "")]
    for code in sorted(codes, key=int):
        lines.append(f"  {code} {DESCRIPTIONS_ALL.get(int(code), '')}: {codes[code]} in "
                     f"{with_code[code]} buildings")
    if scores:
        lines.append(f"BMQI median {np.median(scores):.3f}, mean {np.mean(scores):.3f}, "
                     f"min {np.min(scores):.3f}")
    rate = validated / seconds if seconds > 0 else 0.0
    lines.append(f"done in {seconds:.1f} s ({rate:.0f} buildings/s)")
    return lines


def invalid_buildings(records: list[dict[str, Any]]) -> int:
    """How many validated buildings are invalid (validate's exit code 1)."""
    return sum(int((r.get("validate") or {}).get("validated", 0))
               - int((r.get("validate") or {}).get("valid", 0)) for r in records)


__all__ = ["invalid_buildings", "validate_lines", "validate_work"]
