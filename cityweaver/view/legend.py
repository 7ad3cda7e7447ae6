"""Colour schemes: each building gets one legend class per attribute the page can colour by.

Classes are discrete (fixed breaks for numbers, one colour per category) rather than a
continuous ramp, so a colour on screen maps back to exactly one legend entry: a reader can
look it up, and the browser test can find each legend colour among the canvas pixels.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

SCHEMES = ("cw_bmqi", "cw_method", "cw_roof_type", "errors", "rmse")
NO_VALUE = "#b4b4b4"  # buildings without the attribute: neutral grey
# bad → good: ColorBrewer RdYlGn (6 classes), good = green in every numeric scheme
RAMP = ("#d73027", "#fc8d59", "#fee08b", "#d9ef8b", "#91cf60", "#1a9850")
BMQI_BREAKS = (0.5, 0.7, 0.8, 0.9, 0.95)  # class i holds values below BREAKS[i]
RMSE_BREAKS = (0.25, 0.5, 1.0, 2.0, 5.0)  # metres; low = good
# Tableau 10, for categories (methods, roof types, error codes)
PALETTE = ("#4e79a7", "#f28e2b", "#e15759", "#76b7b2", "#59a14f", "#edc948", "#b07aa1",
           "#ff9da7", "#9c755f", "#17becf")
VALID = "#1a9850"
MAX_CATEGORIES = len(PALETTE)


@dataclass(frozen=True)
class Classes:
    """One scheme over a list of buildings: a class index per building and the legend."""

    title: str
    classes: list[int]          # per building, index into legend
    legend: list[dict[str, Any]]  # {label, color, count}

    def to_json(self) -> dict[str, Any]:
        return {"title": self.title, "classes": self.classes, "legend": self.legend}


def _finish(title: str, labels: Sequence[str], colors: Sequence[str],
            classes: list[int]) -> Classes:
    """The legend with each class's count (classes nobody has are kept: the scale stays
    the same from one page to the next)."""
    counts = Counter(classes)
    legend = [{"label": lab, "color": col, "count": counts.get(i, 0)}
              for i, (lab, col) in enumerate(zip(labels, colors, strict=True))]
    return Classes(title, classes, legend)


def _number(value: Any) -> float | None:
    """A finite float, or None for null / text / NaN (no value to classify)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return float(value) if math.isfinite(value) else None


def numeric(title: str, values: Sequence[Any], breaks: Sequence[float], unit: str = "",
            low_is_good: bool = False) -> Classes:
    """Fixed-break classes of numbers; the last class is "no value"."""
    colors = list(reversed(RAMP)) if low_is_good else list(RAMP)
    edges = [f"{b:g}{unit}" for b in breaks]
    labels = ([f"< {edges[0]}"] + [f"{a} – {b}" for a, b in zip(edges, edges[1:], strict=False)]
              + [f"≥ {edges[-1]}"])
    none = len(labels)
    classes = []
    for v in values:
        x = _number(v)
        classes.append(none if x is None else sum(x >= b for b in breaks))
    return _finish(title, [*labels, "no value"], [*colors, NO_VALUE], classes)


def categorical(title: str, values: Sequence[Any], fixed: dict[str, str] | None = None
                ) -> Classes:
    """One colour per category, the most frequent first; beyond the palette, "other"."""
    fixed = fixed or {}
    keys = ["" if v is None else str(v) for v in values]
    ranked = [k for k, _ in Counter(k for k in keys if k and k not in fixed).most_common()]
    shown = ranked[:MAX_CATEGORIES] if len(ranked) <= MAX_CATEGORIES else ranked[
        :MAX_CATEGORIES - 1]
    labels = [*fixed, *shown]
    colors = [*fixed.values(), *PALETTE[:len(shown)]]
    other = len(ranked) > len(shown)
    if other:
        labels.append("other")
        colors.append(PALETTE[-1])
    labels.append("no value")
    colors.append(NO_VALUE)
    index = {lab: i for i, lab in enumerate(labels[:len(fixed) + len(shown)])}
    none, rest = len(labels) - 1, len(labels) - 2
    classes = [none if not k else index.get(k, rest) for k in keys]
    return _finish(title, labels, colors, classes)


def error_label(codes: Any) -> str | None:
    """"valid", the codes joined ("203 1001"), or None when the building was not validated."""
    if not isinstance(codes, list):
        return None
    return "valid" if not codes else " ".join(str(c) for c in sorted(set(codes)))


def classify(scheme: str, attributes: Sequence[dict[str, Any]],
             rmse: Sequence[float | None], codes: Sequence[list[Any] | None]) -> Classes:
    """The classes of ``scheme`` (one of :data:`SCHEMES`) over the buildings' root
    attributes; ``rmse`` per building from an evaluate report (None where absent), ``codes``
    the validator's finding codes (None: not validated)."""
    if scheme == "cw_bmqi":
        return numeric("BMQI", [a.get("cw_bmqi") for a in attributes], BMQI_BREAKS)
    if scheme == "rmse":
        return numeric("RMSE (m)", rmse, RMSE_BREAKS, low_is_good=True)
    if scheme == "errors":
        return categorical("validator findings",
                           [error_label(c) for c in codes],
                           {"valid": VALID})
    if scheme in ("cw_method", "cw_roof_type"):
        return categorical(scheme, [a.get(scheme) for a in attributes])
    raise ValueError(f"unknown colour scheme {scheme!r}")


__all__ = ["SCHEMES", "Classes", "categorical", "classify", "error_label", "numeric"]
