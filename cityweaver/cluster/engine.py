"""The client side of a cluster job: connect to Dask, skip what is done, run the rest.

Dask distributed is the engine (``pip install 'cityweaver[cluster]'``): it is imported here,
inside the functions that need it, so the package and every other command work without it.
``--cluster local[:N]`` starts a :class:`distributed.LocalCluster` of N worker processes with
one thread each (N = the machine's cores by default); any other value is a scheduler's
address (``tcp://host:8786``) or its scheduler file (``*.json``), as ``dask-scheduler``,
dask-jobqueue or dask-kubernetes make them.

Every unit is one Dask task (:func:`cityweaver.cluster.tasks.run_unit`). When a worker dies,
the scheduler runs its units again elsewhere; since a unit's shard and record are each
renamed into place whole, a unit killed halfway leaves at most a hidden ``.part`` file, and
its rerun writes the same bytes. The client only watches: it rewrites ``manifest.json`` as
units finish and prints a progress line (units done / failed / running, buildings per
second, ETA) at most every ``progress_every`` seconds.
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cityweaver import log
from cityweaver.cluster.records import (
    DONE,
    FAILED,
    MANIFEST,
    failed_record,
    is_done,
    manifest,
    options_hash,
    read_record,
    write_json,
)
from cityweaver.cluster.storage import INSTALL_HINT, is_url, local_signature, url_signature
from cityweaver.cluster.tasks import UnitTask, Work, one_line, run_unit
from cityweaver.cluster.units import Unit, plan_units
from cityweaver.errors import InputError
from cityweaver.io.names import shareable_name

MANIFEST_EVERY = 2.0  # seconds between manifest rewrites while units finish


@dataclass
class Job:
    """One cluster job: a command over INPUTS into OUT_DIR with these options."""

    command: str
    inputs: list[str]
    out_dir: Path
    options: dict[str, Any]                 # the output-shaping options (hashed)
    work: Work | None = None                # the command's unit work (imports.import_work ...)
    payload: Any = None                     # the command's own options object (generate's)
    force: bool = False
    quiet: bool = False


@dataclass
class JobResult:
    """What a job did: every unit's record, which were skipped as done, and the time."""

    units: list[Unit]
    records: dict[str, dict[str, Any]]
    skipped: list[str] = field(default_factory=list)
    seconds: float = 0.0
    cluster: str = ""

    def names(self, status: str) -> list[str]:
        return [u.name for u in self.units if self.records.get(u.name, {}).get("status")
                == status]

    @property
    def buildings(self) -> int:
        return sum(int(self.records[n].get("buildings") or 0) for n in self.names(DONE))


def distributed_module() -> Any:
    """``distributed``, or a one-line InputError saying how to install it."""
    try:
        import distributed  # optional: only --cluster needs it
    except ImportError:
        raise InputError(f"--cluster needs Dask distributed: {INSTALL_HINT}") from None
    return distributed


@contextlib.contextmanager
def connect(address: str, quiet: bool = False) -> Iterator[tuple[Any, str]]:
    """A Dask client for ``address`` (``local``, ``local:N``, a scheduler address or a
    scheduler file), and a line describing it (with the dashboard's address)."""
    distributed = distributed_module()
    level = logging.ERROR if quiet else logging.WARNING
    cluster = None
    try:
        if address == "local" or address.startswith("local:"):
            n = _local_workers(address)
            cluster = distributed.LocalCluster(n_workers=n, threads_per_worker=1,
                                               processes=True, dashboard_address=":0",
                                               silence_logs=level)
            client = distributed.Client(cluster)
            what = f"local cluster of {n} worker process{'es' if n > 1 else ''}"
        elif address.endswith(".json") and not is_url(address):
            client = distributed.Client(scheduler_file=address, timeout="10s")
            what = f"scheduler {client.scheduler.address}"
        else:
            client = distributed.Client(address, timeout="10s")
            what = f"scheduler {address}"
    except (OSError, TimeoutError, ValueError) as e:
        if cluster is not None:
            cluster.close()
        raise InputError(f"cannot reach the Dask scheduler ({one_line(e)})", address) from None
    logging.getLogger("distributed").setLevel(level)
    link = getattr(client, "dashboard_link", None)
    try:
        yield client, what + (f", dashboard {link}" if link else "")
    finally:
        with contextlib.suppress(Exception):
            client.close(timeout=10)
        if cluster is not None:
            with contextlib.suppress(Exception):
                cluster.close(timeout=10)


def _local_workers(address: str) -> int:
    if address == "local":
        return max(1, os.cpu_count() or 1)
    text = address.split(":", 1)[1]
    if not text.isdigit() or int(text) < 1:
        raise InputError("--cluster local:N needs a number of workers N >= 1", address)
    return int(text)


def signature(source: str) -> dict[str, Any]:
    """The unit input's size and mtime (a zip member: its archive's)."""
    if is_url(source):
        return url_signature(source)
    cut = source.lower().find(".zip!")
    return local_signature(source[:cut + 4] if cut >= 0 and not os.path.exists(source)
                           else source)


def plan(job: Job) -> tuple[list[Unit], str, list[UnitTask], dict[str, dict[str, Any]]]:
    """The job's units, its options hash, the tasks still to run and the records of the
    units done before (skipped, unless ``force``)."""
    units = plan_units(job.inputs)
    digest = options_hash(job.command, job.options)
    todo: list[UnitTask] = []
    done: dict[str, dict[str, Any]] = {}
    for u in units:
        sig = signature(u.source)
        record = read_record(job.out_dir / u.record)
        if not job.force and is_done(record, digest, sig, job.out_dir):
            assert record is not None
            done[u.name] = record
            continue
        todo.append(UnitTask(job.command, u, str(job.out_dir), job.options, digest, sig,
                             job.payload, job.quiet))
    return units, digest, todo, done


def run_job(job: Job, client: Any, cluster: str = "",
            progress_every: float = 10.0,
            on_record: Callable[[dict[str, Any]], None] | None = None) -> JobResult:
    """Run every unit of ``job`` not done yet on ``client``; their records, the manifest."""
    distributed = distributed_module()
    if job.work is None:
        raise ValueError("a job needs its command's work function to run")
    job.out_dir.mkdir(parents=True, exist_ok=True)
    units, digest, todo, done = plan(job)
    result = JobResult(units, dict(done), sorted(done), cluster=cluster)
    start = time.perf_counter()
    shared = [shareable_name(i) for i in job.inputs]

    def save() -> None:
        write_json(job.out_dir / MANIFEST, manifest(job.command, shared, digest,
                                                    job.options, units, result.records,
                                                    cluster))

    save()
    if not job.quiet:
        log.info(f"cluster: {len(units)} units, {len(done)} done before (skipped), "
                 f"{len(todo)} to run on {cluster}")
    futures = {client.submit(run_unit, job.work, t, key=f"cityweaver-{t.unit.name}-{digest}",
                             pure=False): t for t in todo}
    pending = set(futures)
    last_save = last_line = time.perf_counter()
    try:
        while pending:
            try:
                finished, pending = distributed.wait(pending, timeout=min(progress_every, 5.0),
                                                     return_when="FIRST_COMPLETED")
            except TimeoutError:
                finished = set()
            for fut in finished:
                task = futures[fut]
                record = _result(fut, task)
                result.records[task.unit.name] = record
                if on_record is not None:
                    on_record(record)
            now = time.perf_counter()
            if finished and now - last_save >= MANIFEST_EVERY:
                save()
                last_save = now
            if not job.quiet and now - last_line >= progress_every and pending:
                last_line = now
                log.info(progress_line(result, len(todo), len(pending), now - start, client))
    finally:
        for fut in pending:
            fut.cancel()
        result.seconds = time.perf_counter() - start
        save()
    return result


def _result(fut: Any, task: UnitTask) -> dict[str, Any]:
    """A finished future's record; a task that erred (its worker died too often) becomes a
    failed record, written so that the next run retries it."""
    try:
        record: dict[str, Any] = fut.result()
        return record
    except Exception as e:  # noqa: BLE001 - KilledWorker, a lost connection: the unit failed
        record = failed_record(task.unit, task.command, task.digest, task.signature,
                               f"{task.unit.source}: {type(e).__name__}: {one_line(e)}")
        with contextlib.suppress(OSError, InputError):
            write_json(Path(task.out_dir) / task.unit.record, record)
        return record


def progress_line(result: JobResult, to_run: int, pending: int, seconds: float,
                  client: Any) -> str:
    """units done / failed / running, buildings per second and the ETA, for stderr."""
    ran = to_run - pending
    done = [n for n in result.names(DONE) if n not in result.skipped]
    buildings = sum(int(result.records[n].get("buildings") or 0) for n in done)
    try:
        slots = sum(client.nthreads().values())
    except Exception:  # noqa: BLE001 - a progress line must not stop the job
        slots = 1
    eta = seconds / ran * pending if ran else float("nan")
    eta_text = f"{eta / 60:.1f} min" if eta == eta else "unknown"
    return (f"cluster: units {len(result.names(DONE))}/{len(result.units)} done, "
            f"{len(result.names(FAILED))} failed, {min(pending, slots)} running, "
            f"{max(0, pending - slots)} waiting; {buildings / max(seconds, 1e-9):.1f} "
            f"buildings/s, ETA {eta_text}")


__all__ = ["Job", "JobResult", "connect", "distributed_module", "plan", "run_job"]
