"""The task a worker runs for one unit: :func:`run_unit`, and the worker's model cache.

A task is a :class:`UnitTask` (plain data: it travels to the worker pickled by Dask) and
returns the unit's record, which it has also written beside the shard. Every failure of the
unit's own work becomes a failed record with a one-line error naming the file, so one bad
input fails its unit and no other; the shard of a failed unit is never there (the writer's
temp file is removed).

The generation method (the roof model, loaded from its checkpoint) is created once per worker
process and options, in :data:`_METHODS`, not once per unit: a worker that runs 500 units
loads the model once. A record says whether its unit paid for the load (``model_loaded``).
"""

from __future__ import annotations

import os
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cityweaver import __version__, log
from cityweaver.cluster.commands import generate_unit, import_unit, validate_unit
from cityweaver.cluster.records import DONE, FAILED, FORMAT, write_json
from cityweaver.cluster.storage import local_copy
from cityweaver.cluster.units import Unit
from cityweaver.errors import InputError
from cityweaver.generate import methods
from cityweaver.generate.options import GenerateOptions

COMMANDS = ("import", "validate", "generate")

_METHODS: dict[str, methods.Method] = {}  # options hash -> this worker process's method
_LOCK = threading.Lock()  # a worker with several threads loads the model once, too


@dataclass(frozen=True)
class UnitTask:
    """Everything a worker needs for one unit (and nothing it would have to look up)."""

    command: str
    unit: Unit
    out_dir: str
    options: dict[str, Any]          # what the options hash covers (import / validate read it)
    digest: str                      # the options hash
    signature: dict[str, Any]        # the input's size / mtime, for the resume check
    generate: GenerateOptions | None = None
    quiet: bool = False
    extra: dict[str, Any] = field(default_factory=dict)


def worker_method(task: UnitTask) -> tuple[methods.Method, bool]:
    """This worker's method for the task's options, and whether this call created it."""
    assert task.generate is not None
    with _LOCK:
        method = _METHODS.get(task.digest)
        if method is not None:
            return method, False
        method = methods.create(task.generate)
        _METHODS[task.digest] = method
        return method, True


def one_line(error: BaseException) -> str:
    """An error as the one line the CLI would print (OSError: the file and the reason)."""
    if isinstance(error, OSError) and not isinstance(error, InputError):
        text = f"{error.filename or ''}: {error.strerror or error}".lstrip(": ")
    else:
        text = str(error) or type(error).__name__
    return "; ".join(part.strip() for part in text.splitlines() if part.strip())


def run_unit(task: UnitTask) -> dict[str, Any]:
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
            record.update(_work(task, path, out / unit.shard, record))
        record["status"], record["error"] = DONE, None
        record["shard_bytes"] = (out / unit.shard).stat().st_size
    except Exception as e:  # noqa: BLE001 - any failure of one unit is that unit's, recorded
        record.update(status=FAILED, error=one_line(e), shard=None, buildings=0)
    except KeyboardInterrupt:  # a local worker stopping with its client: nothing recorded
        raise
    record["seconds"] = round(time.perf_counter() - start, 3)
    write_json(out / unit.record, record)
    return record


def _work(task: UnitTask, path: str, shard: Path, record: dict[str, Any]) -> dict[str, Any]:
    """The command's work on one local input."""
    if task.command == "import":
        return import_unit(path, shard, task.options)
    if task.command == "validate":
        return validate_unit(path, shard, Path(task.out_dir) / task.unit.report, task.options)
    if task.command == "generate":
        method, loaded = worker_method(task)
        record["model_loaded"] = loaded
        assert task.generate is not None
        return generate_unit(path, shard, method, task.generate)
    raise InputError(f"unknown cluster command {task.command!r} (choose {', '.join(COMMANDS)})")


__all__ = ["COMMANDS", "UnitTask", "one_line", "run_unit", "worker_method"]
