"""``--cluster`` and ``--force``, shared by import, validate and generate (the options only:
what runs the job is :mod:`cityweaver.cli.cluster_runs`, loaded by name when ``--cluster`` is
given, so that the cluster package costs the other runs nothing).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import click


def cluster_options(func: Callable[..., Any]) -> Callable[..., Any]:
    """``--cluster local[:N]|ADDRESS`` and ``--force`` on a command."""
    func = click.option("--force", is_flag=True,
                        help="With --cluster: redo every unit, also those already done.")(func)
    return click.option("--cluster", "cluster", default=None, metavar="local[:N]|ADDRESS",
                        help="Run as a resumable job on Dask: local[:N] worker processes on "
                             "this machine, or a scheduler address / scheduler file; -o is "
                             "then a folder (one shard per input; cityweaver merge joins "
                             "them). Needs pip install 'cityweaver[cluster]'.")(func)


__all__ = ["cluster_options"]
