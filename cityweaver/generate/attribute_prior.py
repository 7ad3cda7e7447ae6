"""What a building's own attributes say about its roof, as the roof model's ``config.json``
stores it (``choice.attributes``), and how that moves the kind head's probabilities.

Cadastral data often carry the roof's type: NRW's AdV ``roofType`` codes (1000 flat, 3100
gable, ...), Vienna's ``FLACHDACH`` / ``SATTELDACH``, CityGML's roof-type code lists. A user
whose input says "gable" expects a gable, so the generator uses the code as evidence, by
Bayes' rule, in the flat/pitched call and in the ranking of the fits:

    p(kind | image, attributes) ∝ p(kind | image) × P(kind | value) / P(kind | attribute given)

``P(kind | value)`` is counted on the training split of the model's dataset (the kind of the
roof fitted to each building's ground truth), smoothed towards ``P(kind | attribute given)``
with ``ALPHA`` pseudo-buildings; values seen on fewer than ``MIN_BUILDINGS`` training
buildings carry no evidence. The image stays in charge where the data carry no code (PLATEAU,
3DBAG, Rotterdam) or one the training data never saw. ``bench/roof_attributes.py`` writes
the table.

Where a value *declares* the roof pitched (``P(flat | value)`` at most ``declared_below``)
but the model's height map has no rise a pitched fit can use, the generator still needs a
pitched candidate: :attr:`AttributePrior.rise` gives each pitched kind's typical rise, as a
share of the building's height (the training median), for a roof at the predicted top.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from cityweaver.geometry.roof_primitives import KINDS

ALPHA = 5.0          # pseudo-buildings of P(kind | attribute given) mixed into each value's counts
MIN_BUILDINGS = 20   # training buildings a value needs to count as evidence
DECLARED_BELOW = 0.1   # a value declares a pitched roof where over 90 % of its training roofs are
PITCHED_KINDS = tuple(k for k in KINDS if k != "flat")
FLAT = KINDS.index("flat")


@dataclass(frozen=True)
class AttributeTable:
    """One attribute: P(kind | value) per value, and P(kind | the attribute is given)."""

    values: dict[str, np.ndarray]
    given: np.ndarray
    buildings: int


@dataclass(frozen=True)
class AttributePrior:
    """The attribute tables of a roof model and how it writes a declared pitched roof."""

    tables: dict[str, AttributeTable]
    rise: dict[str, float]
    declared_below: float = DECLARED_BELOW

    @classmethod
    def of(cls, raw: Any) -> AttributePrior | None:
        """The prior stored in ``choice.attributes`` (None where there is none). Raises
        ValueError naming the bad entry."""
        if raw is None:
            return None
        if not isinstance(raw, dict):
            raise ValueError("choice.attributes is not an object")
        tables = {name: _table(name, spec) for name, spec in (raw.get("tables") or {}).items()}
        rise = {k: float(v) for k, v in (raw.get("rise") or {}).items()}
        for k, v in rise.items():
            if k not in PITCHED_KINDS or not (math.isfinite(v) and 0.0 < v <= 1.0):
                raise ValueError(f"choice.attributes.rise: {k} {v} is not a pitched kind's "
                                 "share in (0, 1]")
        below = float(raw.get("declared_below", DECLARED_BELOW))
        if not 0.0 <= below <= 1.0:
            raise ValueError(f"choice.attributes.declared_below {below} is not in [0, 1]")
        return cls(tables, rise, below)

    @classmethod
    def from_counts(cls, counts: Mapping[str, Mapping[str, Mapping[str, int]]],
                    rise: Mapping[str, float], alpha: float = ALPHA,
                    min_buildings: int = MIN_BUILDINGS) -> AttributePrior:
        """The prior of training counts: attribute -> value -> kind -> buildings."""
        tables = {}
        for name, by_value in counts.items():
            rows = {v: np.array([c.get(k, 0) for k in KINDS], dtype=np.float64)
                    for v, c in by_value.items()}
            total = sum(rows.values(), np.zeros(len(KINDS)))
            if total.sum() == 0:
                continue
            given = total / total.sum()
            values = {v: (c + alpha * given) / (c.sum() + alpha)
                      for v, c in rows.items() if c.sum() >= min_buildings}
            tables[name] = AttributeTable(values, given, int(total.sum()))
        return cls(tables, dict(rise))

    def to_json(self) -> dict[str, Any]:
        """What ``choice.attributes`` holds (probabilities by kind name, to 6 significant
        digits: a small P(kind | code) divided by P(kind | given) keeps its precision, where
        6 decimals moved a posterior by up to 2e-4)."""
        return {"tables": {name: {"buildings": t.buildings, "given": _by_kind(t.given),
                                  "values": {v: _by_kind(p) for v, p in sorted(t.values.items())}}
                           for name, t in self.tables.items()},
                "rise": {k: round(v, 4) for k, v in self.rise.items()},
                "declared_below": self.declared_below}

    def apply(self, kind: np.ndarray, attributes: Mapping[str, Any]) -> tuple[np.ndarray, bool]:
        """The kind probabilities given the attributes too, and whether a value declares the
        roof pitched. Unchanged where no attribute of the table is given."""
        out = np.asarray(kind, dtype=np.float64)
        declared = False
        for name, table in self.tables.items():
            p = table.values.get(attribute_value(attributes[name])) if name in attributes \
                else None
            if p is None:
                continue
            out = out * p / np.maximum(table.given, 1e-9)  # P(kind | value) / P(kind | given)
            declared |= bool(p[FLAT] <= self.declared_below)
        total = float(out.sum())
        if not (math.isfinite(total) and total > 0):
            return np.asarray(kind, dtype=np.float64), False
        return out / total, declared


def attribute_value(value: Any) -> str:
    """The table key of an attribute value: 3100, "3100" and 3100.0 are one code."""
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    return str(value).strip()


def _by_kind(p: np.ndarray) -> dict[str, float]:
    return {k: float(f"{float(x):.6g}") for k, x in zip(KINDS, p, strict=True)}


def _table(name: str, spec: Any) -> AttributeTable:
    if not isinstance(spec, dict) or not isinstance(spec.get("values"), dict):
        raise ValueError(f"choice.attributes.tables.{name} has no \"values\" object")

    def probs(where: str, raw: Any) -> np.ndarray:
        if not isinstance(raw, dict) or set(raw) - set(KINDS):
            raise ValueError(f"choice.attributes.tables.{name}.{where} is not an object of "
                             f"kinds ({', '.join(KINDS)})")
        p = np.array([float(raw.get(k, 0.0)) for k in KINDS])
        if not (np.isfinite(p).all() and (p >= 0).all() and p.sum() > 0):
            raise ValueError(f"choice.attributes.tables.{name}.{where} has no positive, "
                             "finite probabilities")
        return p / p.sum()

    values = {attribute_value(v): probs(f"values.{v}", p) for v, p in spec["values"].items()}
    return AttributeTable(values, probs("given", spec.get("given")),
                          int(spec.get("buildings", 0)))


__all__ = ["ALPHA", "DECLARED_BELOW", "MIN_BUILDINGS", "PITCHED_KINDS", "AttributePrior",
           "AttributeTable", "attribute_value"]
