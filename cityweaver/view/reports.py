"""What the page says about each building beyond its attributes: validator findings and
evaluation rows, from a report file or from the ``cw_errors`` the validator wrote.

``--report`` takes either report cityweaver writes: ``validate --report`` (val3dity's shape,
``features[{id, errors}]``) or ``evaluate --json`` (``buildings[{id, rmse, ...}]``), told
apart by their keys, so one option serves both.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cityweaver.errors import InputError
from cityweaver.io.jsonfile import read_json_object
from cityweaver.quality.validate import DESCRIPTIONS_ALL

ROW_KEYS = ("status", "rmse", "chamfer", "hausdorff", "bmqi_generated", "bmqi_ground_truth")


@dataclass
class Reports:
    """Findings (list of {code, description, ...}) and evaluation rows, by building id."""

    findings: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    rows: dict[str, dict[str, Any]] = field(default_factory=dict)

    def rmse(self, building_id: str) -> float | None:
        v = self.rows.get(building_id, {}).get("rmse")
        return float(v) if isinstance(v, (int, float)) and math.isfinite(v) else None


def read_report(path: str | Path) -> Reports:
    """A validate or evaluate JSON report; an InputError naming the file otherwise."""
    data = read_json_object(Path(path), "report", missing="no such report file")
    if isinstance(data.get("features"), list):
        return Reports(findings={str(f.get("id")): _findings(f) for f in data["features"]
                                 if isinstance(f, dict)})
    if isinstance(data.get("buildings"), list):
        return Reports(rows={str(r.get("id")): {k: r[k] for k in ROW_KEYS if k in r}
                             for r in data["buildings"] if isinstance(r, dict)})
    raise InputError("neither a validate report (features) nor an evaluate --json report "
                     "(buildings)", str(path))


def _findings(feature: dict[str, Any]) -> list[dict[str, Any]]:
    keep = ("code", "description", "id", "object", "info", "value")
    errors = [{k: e[k] for k in keep if k in e} for e in feature.get("errors") or []
              if isinstance(e, dict)]
    warnings = [{**{k: e[k] for k in keep if k in e}, "warning": True}
                for e in feature.get("warnings") or [] if isinstance(e, dict)]
    return errors + warnings


def findings_from_attributes(attributes: dict[str, Any]) -> list[dict[str, Any]] | None:
    """The codes of ``cw_errors`` with their names; None when the building was not validated."""
    codes = attributes.get("cw_errors")
    if not isinstance(codes, list):
        return None
    return [{"code": c, "description": DESCRIPTIONS_ALL.get(c, "")} for c in codes]


def merge(*reports: Reports) -> Reports:
    """Several reports in one (a later report's entry for an id wins)."""
    out = Reports()
    for r in reports:
        out.findings.update(r.findings)
        out.rows.update(r.rows)
    return out


__all__ = ["Reports", "findings_from_attributes", "merge", "read_report"]
