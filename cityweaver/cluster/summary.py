"""A cluster job's own summary lines: units done / failed / pending, buildings per second,
every failed unit with its one-line error.

Records carry each unit's counts, so the command's usual summary is summed from them by the
command's module (``imports.import_stats``, ``validation.validate_lines``,
``generation.generate_summary``), over the whole job, skipped units included.
"""

from __future__ import annotations

from typing import Any

from cityweaver.cluster.engine import JobResult
from cityweaver.cluster.records import DONE, FAILED

MAX_FAILED_LINES = 20


def done_records(result: JobResult) -> list[dict[str, Any]]:
    """The records of the job's done units, in unit order."""
    return [result.records[n] for n in result.names(DONE)]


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


__all__ = ["done_records", "job_lines"]
