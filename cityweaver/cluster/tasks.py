"""The task a worker runs for one unit: :func:`run_unit`, around the command's own work.

A task is a :class:`UnitTask` (plain data: it travels to the worker pickled by Dask) and a
work function (``imports.import_work``, ``validation.validate_work``,
``generation.generate_work``: Dask sends it by reference, so the worker imports only the
command's own modules, and ``cityweaver import`` never loads the generator's). It returns
the unit's record, which it has also written beside the shard. Every failure of the unit's
own work becomes a failed record with a one-line error naming the file, so one bad input
fails its unit and no other; the shard of a failed unit is never there (the writer's temp
file is removed).
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cityweaver import __version__, log
from cityweaver.cluster.records import DONE, FAILED, FORMAT, write_json
from cityweaver.cluster.storage import local_copy
from cityweaver.cluster.units import Unit
from cityweaver.errors import InputError


@dataclass(frozen=True)
class UnitTask:
    """Everything a worker needs for one unit (and nothing it would have to look up)."""

    command: str
    unit: Unit
    out_dir: str
    options: dict[str, Any]          # what the options hash covers (import / validate read it)
    digest: str                      # the options hash
    signature: dict[str, Any]        # the input's size / mtime, for the resume check
    payload: Any = None              # the command's own options object (generate's options)
    quiet: bool = False


# (task, the unit's input as a local path, its shard, its record so far) -> its counts
Work = Callable[[UnitTask, str, Path, dict[str, Any]], dict[str, Any]]


def one_line(error: BaseException) -> str:
    """An error as the one line the CLI would print (OSError: the file and the reason)."""
    if isinstance(error, OSError) and not isinstance(error, InputError):
        text = f"{error.filename or ''}: {error.strerror or error}".lstrip(": ")
    else:
        text = str(error) or type(error).__name__
    return "; ".join(part.strip() for part in text.splitlines() if part.strip())


def run_unit(work: Work, task: UnitTask) -> dict[str, Any]:
    """Run one unit: its shard (atomically), then its record (atomically); the record."""
    log.set_quiet(task.quiet)
    out = Path(task.out_dir)
    unit = task.unit
    start, started = time.perf_counter(), time.time()
    record: dict[str, Any] = {
        "format": FORMAT, "unit": unit.name, "source": unit.source, "command": task.command,
        "options_hash": task.digest, "input": task.signature, "shard": unit.shard,
        "worker": f"{socket.gethostname()}:{os.getpid()}", "version": __version__,
        "started": started, "model_loaded": False}
    try:
        with local_copy(unit.source) as path:
            record.update(work(task, path, out / unit.shard, record))
        record["status"], record["error"] = DONE, None
        record["shard_bytes"] = (out / unit.shard).stat().st_size
    except Exception as e:  # noqa: BLE001 - any failure of one unit is that unit's, recorded
        record.update(status=FAILED, error=one_line(e), shard=None, buildings=0)
    record["seconds"] = round(time.perf_counter() - start, 3)
    write_json(out / unit.record, record)
    return record


__all__ = ["UnitTask", "Work", "one_line", "run_unit"]
