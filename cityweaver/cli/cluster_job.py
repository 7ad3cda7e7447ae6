"""``--cluster`` and ``--force``, shared by import, validate and generate: run the command as a
resumable job over many inputs on Dask (:mod:`cityweaver.cluster`), then print its summary.

Exit codes: 0 every unit done (and, for validate / generate, nothing invalid or failed
inside them), 1 some units failed or the command's own exit 1 applies, 2 bad usage or
nothing could run (no unit done: every unit failed, the scheduler is unreachable, Dask is
not installed).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from cityweaver.cli.common import EXIT_INVALID, EXIT_OK, EXIT_USAGE, fail

if TYPE_CHECKING:  # the cluster package loads only with --cluster (start-up of every command)
    from cityweaver.cluster.engine import JobResult
    from cityweaver.cluster.tasks import Work

# (result) -> (the command's summary lines, whether the command itself says exit 1)
Summarise = Callable[["JobResult"], tuple[list[str], bool]]


def cluster_options(func: Callable[..., Any]) -> Callable[..., Any]:
    """``--cluster local[:N]|ADDRESS`` and ``--force`` on a command."""
    func = click.option("--force", is_flag=True,
                        help="With --cluster: redo every unit, also those already done.")(func)
    return click.option("--cluster", "cluster", default=None, metavar="local[:N]|ADDRESS",
                        help="Run as a resumable job on Dask: local[:N] worker processes on "
                             "this machine, or a scheduler address / scheduler file; -o is "
                             "then a folder (one shard per input; cityweaver merge joins "
                             "them). Needs pip install 'cityweaver[cluster]'.")(func)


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
    from cityweaver.cluster.engine import Job, connect, run_job
    from cityweaver.cluster.records import DONE, FAILED
    from cityweaver.cluster.summary import job_lines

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


__all__ = ["cluster_options", "run_cluster"]
