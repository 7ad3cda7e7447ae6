"""The small JSON files that make a cluster job resumable: per-unit records and the manifest.

A unit's record (``NAME.record.json``) is written by the worker after its shard has been
renamed into place, so a record saying ``done`` always stands beside a complete shard. It
holds the unit's counts, status, one-line error, timings, the worker, the options hash and
the input's size and modification time. A rerun skips a unit only when its record says done
with the same options hash and input signature and its shard is there; failed units, and
units whose options or input changed, are run again.

``manifest.json`` lists every unit of the job and its state; the client rewrites it
(atomically) as units finish, so it is current to within a few seconds even when the client
is killed.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

from cityweaver import __version__
from cityweaver.cluster.units import Unit
from cityweaver.io.atomic import atomic_output

FORMAT = 1  # of records and manifests
MANIFEST = "manifest.json"
DONE, FAILED, PENDING = "done", "failed", "pending"


def options_hash(command: str, options: dict[str, Any]) -> str:
    """A short hash of the command, its output-shaping options (with the model's hash for
    generate) and the record format: a rerun with other options redoes every unit."""
    text = json.dumps({"command": command, "options": options, "format": FORMAT},
                      sort_keys=True, ensure_ascii=False, default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


def write_json(path: str | os.PathLike, value: dict[str, Any]) -> None:
    """``value`` as indented JSON at ``path``, atomically (temp file + rename)."""
    with atomic_output(path, "w") as fh:
        fh.write(json.dumps(value, ensure_ascii=False, indent=1, default=str) + "\n")


def read_record(path: str | os.PathLike) -> dict[str, Any] | None:
    """A unit's record, or None when there is none (or it cannot be read: then it is redone)."""
    try:
        value = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return value if isinstance(value, dict) else None


def is_done(record: dict[str, Any] | None, digest: str, signature: dict[str, Any],
            out_dir: Path) -> bool:
    """Whether a unit can be skipped: done with these options on this input, shard there."""
    if not record or record.get("status") != DONE or record.get("format") != FORMAT:
        return False
    if record.get("options_hash") != digest or record.get("input") != signature:
        return False
    shard = out_dir / str(record.get("shard", ""))
    try:
        return shard.is_file() and shard.stat().st_size == record.get("shard_bytes")
    except OSError:
        return False


def failed_record(unit: Unit, command: str, digest: str, signature: dict[str, Any],
                  error: str) -> dict[str, Any]:
    """The record of a unit that failed outside its own error handling (its worker died
    more often than the scheduler allows, or the task could not be sent)."""
    return {"format": FORMAT, "unit": unit.name, "source": unit.source, "command": command,
            "status": FAILED, "error": error, "options_hash": digest, "input": signature,
            "shard": None, "buildings": 0, "seconds": 0.0, "version": __version__}


def manifest(command: str, inputs: list[str], digest: str, options: dict[str, Any],
             units: list[Unit], records: dict[str, dict[str, Any]],
             cluster: str) -> dict[str, Any]:
    """The job's manifest: every unit with its state, counts and error, in unit order."""
    rows = []
    for u in units:
        r = records.get(u.name) or {}
        rows.append({"unit": u.name, "source": u.source, "state": r.get("status", PENDING),
                     "shard": u.shard, "record": u.record, "buildings": r.get("buildings", 0),
                     "seconds": r.get("seconds"), "error": r.get("error")})
    counts = {s: sum(row["state"] == s for row in rows) for s in (DONE, FAILED, PENDING)}
    return {"format": FORMAT, "producer": f"cityweaver {__version__}", "command": command,
            "inputs": inputs, "options_hash": digest, "options": options, "cluster": cluster,
            "counts": counts, "units": rows}


__all__ = ["DONE", "FAILED", "FORMAT", "MANIFEST", "PENDING", "failed_record", "is_done",
           "manifest", "options_hash", "read_record", "write_json"]
