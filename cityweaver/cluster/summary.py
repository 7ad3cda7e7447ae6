"""A cluster job's summary: the per-command summary of today, summed over the units' records.

Records carry each unit's counts (import's stats, validate's codes and BMQI values,
generate's methods, rounds and BMQI values), so the client prints the same summary a
single-process run prints, over the whole job, skipped units included, plus the job's own
lines: units done / failed / pending and every failed unit with its one-line error.
"""

from __future__ import annotations

from collections import Counter
from typing import Any

import numpy as np

from cityweaver.cluster.engine import JobResult
from cityweaver.cluster.records import DONE, FAILED
from cityweaver.generate.stream import Summary
from cityweaver.quality.validate import DESCRIPTIONS_ALL

MAX_FAILED_LINES = 20


def done_records(result: JobResult) -> list[dict[str, Any]]:
    """The records of the job's done units, in unit order."""
    return [result.records[n] for n in result.names(DONE)]


def import_stats(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Import stats summed over units (what ``import_cmd.summary_lines`` prints)."""
    total: dict[str, Any] = {}
    tags: Counter[str] = Counter()
    for r in records:
        stats = r.get("stats") or {}
        for k, v in stats.items():
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                total[k] = total.get(k, 0) + v
        tags.update(stats.get("unknown_tags") or {})
    total["unknown_tags"] = tags
    for key in ("files", "bytes", "buildings", "parts", "installations", "geometries",
                "surfaces", "attributes", "attributes_decoded", "geometry_problems"):
        total.setdefault(key, 0)
    return total


def generate_summary(records: list[dict[str, Any]], seconds: float
                     ) -> tuple[Summary, dict[str, float]]:
    """generate's Summary and the method's counters, summed over units."""
    s = Summary(elapsed=seconds)
    counters: Counter[str] = Counter()
    for r in records:
        g = r.get("generate") or {}
        s.features += int(g.get("features", 0))
        s.buildings += int(g.get("buildings", 0))
        s.failed += int(g.get("failed", 0))
        s.by_method.update(g.get("by_method") or {})
        s.fallbacks += int(g.get("fallbacks", 0))
        s.rounds.update({int(k): v for k, v in (g.get("rounds") or {}).items()})
        s.bmqi.extend(float(x) for x in g.get("bmqi") or [])
        s.with_errors += int(g.get("with_errors", 0))
        counters.update(g.get("counters") or {})
    return s, dict(counters)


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


def job_lines(result: JobResult) -> list[str]:
    """The job's own summary: units by state, buildings per second, failed units' errors."""
    done, failed = result.names(DONE), result.names(FAILED)
    pending = len(result.units) - len(done) - len(failed)
    ran = [n for n in done if n not in result.skipped]
    built = sum(int(result.records[n].get("buildings") or 0) for n in ran)
    rate = built / result.seconds if result.seconds > 0 else 0.0
    lines = [f"units {len(result.units)}: done {len(done)} ({len(result.skipped)} skipped, "
             f"done before), failed {len(failed)}, pending {pending}; {built} buildings "
             f"in {result.seconds:.1f} s ({rate:.1f} buildings/s) on {result.cluster}"]
    for name in failed[:MAX_FAILED_LINES]:
        lines.append(f"  failed {name}: {result.records[name].get('error')}")
    if len(failed) > MAX_FAILED_LINES:
        lines.append(f"  ... and {len(failed) - MAX_FAILED_LINES} more failed units "
                     "(manifest.json)")
    return lines


__all__ = ["done_records", "generate_summary", "import_stats", "invalid_buildings",
           "job_lines", "validate_lines"]
