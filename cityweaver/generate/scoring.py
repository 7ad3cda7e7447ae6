"""What a building got from a method (:class:`Outcome`), and how a solid is scored.

Every generated solid is scored the way ``cityweaver validate`` would score it: BMQI with the
building's footprint, and the LoD2.0 validator's error codes. The model's loop chooses among
its candidates by these scores; every method writes them as ``cw_bmqi``, ``cw_errors``, ....
"""

from __future__ import annotations

from dataclasses import dataclass, field

from cityweaver import log
from cityweaver.geometry import mesh_from_geometry
from cityweaver.geometry.shell import Shell, is_closed, solid_geometry
from cityweaver.io.features import Feature
from cityweaver.quality import bmqi
from cityweaver.quality.validate import validate_feature

SHELL_NOT_CLOSED = 302  # val3dity: what an open shell is, when the validator cannot say more


@dataclass
class Outcome:
    """What one object got: its shell (or why none), method, rounds and scores."""

    shell: Shell | None
    method: str
    rounds: int = 0
    bmqi: bmqi.BMQIResult | None = None
    errors: list[int] = field(default_factory=list)
    fallback: bool = False
    message: str | None = None
    roof_type: str | None = None  # what the solid's roof is (cw_roof_type)
    extra: dict[str, object] = field(default_factory=dict)  # the method's own cw_* attributes


def score_shell(shell: Shell, footprint: object, oid: str = "x"
                ) -> tuple[bmqi.BMQIResult, list[int]]:
    """(BMQI, validator error codes) of the solid the shell makes, against ``footprint``."""
    geom = solid_geometry(shell)
    result = bmqi.score(mesh_from_geometry(geom, shell.vertices), footprint=footprint)
    feat = Feature(oid, {oid: {"type": "Building", "geometry": [geom]}}, shell.vertices)
    report = validate_feature(feat)
    errors = [] if report is None else sorted({int(e["code"]) for e in report.errors})
    return result, errors


def safe_score(shell: Shell, footprint: object, oid: str
               ) -> tuple[bmqi.BMQIResult | None, list[int]]:
    """:func:`score_shell`; a scorer failure is a warning (the building keeps its solid,
    unscored) rather than a lost building."""
    try:
        return score_shell(shell, footprint, oid)
    except Exception as e:  # noqa: BLE001 - a scorer bug must not lose the building
        log.warn(f"{oid}: scoring failed: {e}")
        return None, [] if is_closed(shell) else [SHELL_NOT_CLOSED]


__all__ = ["Outcome", "safe_score", "score_shell"]
