"""The ``--cluster`` side of import, validate and generate: run the command as a resumable job
over many inputs on Dask (:mod:`cityweaver.cluster`), then print its summary. Loaded by name
(:func:`cityweaver.cli.cluster_runs`) only when ``--cluster`` is given: the cluster package is
~0.1 s of start-up a plain run does not need. The commands reach the cluster functions they
use through this module.

Exit codes: 0 every unit done (and, for validate / generate, nothing invalid or failed
inside them), 1 some units failed or the command's own exit 1 applies, 2 bad usage or
nothing could run (no unit done: every unit failed, the scheduler is unreachable, Dask is
not installed).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from cityweaver.cli.common import EXIT_INVALID, EXIT_OK, EXIT_USAGE, fail
from cityweaver.cluster.engine import Job, JobResult, connect, run_job
from cityweaver.cluster.generation import generate_summary, generate_work
from cityweaver.cluster.imports import import_stats, import_work, job_crs
from cityweaver.cluster.records import DONE, FAILED
from cityweaver.cluster.summary import done_records, job_lines
from cityweaver.cluster.tasks import Work
from cityweaver.cluster.units import unit_sources
from cityweaver.cluster.validation import invalid_buildings, validate_lines, validate_work

# (result) -> (the command's summary lines, whether the command itself says exit 1)
Summarise = Callable[[JobResult], tuple[list[str], bool]]


def out_dir(output: str | None) -> Path:
    """-o as the job's folder: required, and not a file."""
    if not output or output == "-":
        fail("--cluster needs -o OUT_DIR: the folder for the shards, their records and "
             "manifest.json")
    path = Path(str(output))
    if path.exists() and not path.is_dir():
        fail(f"{output}: with --cluster, -o is a folder, and this is a file")
    return path


def run_cluster(command: str, inputs: list[str], output: str | None, options: dict[str, Any],
                address: str, force: bool, quiet: bool, summarise: Summarise, work: Work,
                payload: Any = None) -> int:
    """Run the job, print the command's summary and the job's lines; the exit code."""
    job = Job(command, list(inputs), out_dir(output), options, work, payload, force, quiet)
    with connect(address, quiet) as (client, what):
        if not quiet:
            click.echo(f"cityweaver {command}: cluster: {what}", err=True)
        result = run_job(job, client, what)
    lines, invalid = summarise(result)
    if not quiet:
        for line in lines:
            click.echo(f"cityweaver {command}: {line}", err=True)
        for line in job_lines(result):
            click.echo(f"cityweaver {command}: cluster: {line}", err=True)
        click.echo(f"cityweaver {command}: cluster: merge with: cityweaver merge "
                   f"{job.out_dir} -o OUT.city.json", err=True)
    done, failed = result.names(DONE), result.names(FAILED)
    if not done:
        return EXIT_USAGE
    if failed or len(done) < len(result.units) or invalid:
        return EXIT_INVALID
    return EXIT_OK


__all__ = ["JobResult", "done_records", "generate_summary", "generate_work", "import_stats",
           "import_work", "invalid_buildings", "job_crs", "out_dir", "run_cluster",
           "unit_sources", "validate_lines", "validate_work"]
