"""Roofs in the evaluation: did the generator write the roof type the building has?

Per matched pair (:func:`roof_fields`):

- ``pitched_ground_truth`` / ``pitched_generated``: by geometry
  (:func:`cityweaver.geometry.roof_types.is_pitched`: over 30 % of the roof area tilts > 5°);
- ``class_ground_truth``: the ground truth's own roof-type class where it carries one (the AdV
  ``roofType`` of German CityGML: flat, shed, gable, hip, other; 9999 and others: none);
- ``roof_type_generated``: what the generated building says it wrote (``cw_roof_type``: the
  kind of the largest object's roof), and ``class_generated`` its class.

Over rows (:func:`roof_summary`): flat/pitched agreement, type accuracy and confusion where the
ground truth has a class, RMSE by ground-truth roof (flat / pitched / class), and how many
roofs of each type were written.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from typing import Any

import numpy as np

from cityweaver.geometry.mesh import BuildingMesh
from cityweaver.geometry.roof_types import CLASSES, KIND_CLASS, adv_class, is_pitched
from cityweaver.io.features import Feature


def roof_fields(generated: Feature, gen_mesh: BuildingMesh, truth: Feature,
                gt_mesh: BuildingMesh) -> dict[str, Any]:
    """The roof columns of one matched pair (see the module docstring)."""
    written = _written_type(generated)
    gen_pitched = is_pitched(gen_mesh)
    gen_class = KIND_CLASS.get(written or "")
    if gen_class is None:
        gen_class = "other" if gen_pitched else "flat"
    return {"pitched_ground_truth": is_pitched(gt_mesh), "pitched_generated": gen_pitched,
            "class_ground_truth": _truth_class(truth), "roof_type_generated": written,
            "class_generated": gen_class}


def _written_type(feature: Feature) -> str | None:
    """``cw_roof_type`` of the object with the largest generated solid (by vertex count, a
    cheap proxy), or of the root."""
    best, size = None, -1
    for obj in feature.city_objects.values():
        t = (obj.get("attributes") or {}).get("cw_roof_type")
        if isinstance(t, str):
            n = sum(len(g.get("boundaries") or []) for g in obj.get("geometry") or [])
            if n > size:
                best, size = t, n
    return best


def _truth_class(feature: Feature) -> str | None:
    for obj in [feature.root, *feature.city_objects.values()]:
        c = adv_class((obj.get("attributes") or {}).get("roofType"))
        if c is not None:
            return c
    return None


def roof_summary(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Agreement, accuracy, confusion and RMSE by ground-truth roof over measured pairs."""
    pairs = [r for r in rows if "pitched_ground_truth" in r]
    if not pairs:
        return {}
    agree = [r["pitched_ground_truth"] == r["pitched_generated"] for r in pairs]
    typed = [r for r in pairs if r.get("class_ground_truth")]
    confusion = Counter((r["class_ground_truth"], r["class_generated"]) for r in typed)
    out: dict[str, Any] = {
        "flat_pitched_agreement": float(np.mean(agree)),
        "pitched_ground_truth": sum(r["pitched_ground_truth"] for r in pairs),
        "flat_ground_truth": sum(not r["pitched_ground_truth"] for r in pairs),
        "rmse_by_ground_truth": {
            name: _mean_rmse([r for r in pairs if r["pitched_ground_truth"] == flag])
            for name, flag in (("flat", False), ("pitched", True))},
        "written": dict(sorted(Counter(r.get("roof_type_generated") or "(none)"
                                       for r in pairs).items())),
    }
    if typed:
        out["class_accuracy"] = float(np.mean([r["class_ground_truth"] == r["class_generated"]
                                               for r in typed]))
        out["typed_pairs"] = len(typed)
        out["confusion"] = {f"{a}->{b}": n for (a, b), n in sorted(confusion.items())}
        out["rmse_by_class"] = {c: _mean_rmse([r for r in typed if r["class_ground_truth"] == c])
                                for c in CLASSES}
    return out


def _mean_rmse(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    vals = [float(r["rmse"]) for r in rows if r.get("rmse") is not None]
    return {"n": len(vals), "mean": float(np.mean(vals)) if vals else None}


def roof_markdown(summary: dict[str, dict[str, Any]]) -> list[str]:
    """Report lines: one row per area and overall."""
    lines = ["| area | flat / pitched GT | flat/pitched agreement | RMSE flat GT | "
             "RMSE pitched GT | type accuracy (typed GT) | written |",
             "|---|---|---|---|---|---|---|"]
    for area, s in summary.items():
        r = s.get("roofs")
        if not r:
            continue
        by = r["rmse_by_ground_truth"]
        acc = (f"{r['class_accuracy']:.0%} ({r['typed_pairs']})" if "class_accuracy" in r
               else "–")
        written = ", ".join(f"{k} {v}" for k, v in r["written"].items())
        lines.append(f"| {area} | {r['flat_ground_truth']} / {r['pitched_ground_truth']} | "
                     f"{r['flat_pitched_agreement']:.0%} | {_fmt(by['flat'])} | "
                     f"{_fmt(by['pitched'])} | {acc} | {written} |")
    return lines if len(lines) > 2 else []


def _fmt(stat: dict[str, Any]) -> str:
    return "–" if stat["mean"] is None else f"{stat['mean']:.3f}"


__all__ = ["roof_fields", "roof_markdown", "roof_summary"]
