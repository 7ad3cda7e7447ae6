"""The ``cityweaver`` command line. Each command lives in its own module of this package and
only parses options, calls the library, and reports; the work is done in the library.

:func:`entry` is the console script: it answers ``cityweaver --version`` before click or numpy
is imported, starts BLAS with one thread where the command needs no more, then runs the click
group :data:`main` (:mod:`cityweaver.cli.group`, loaded on first use, so that importing this
package costs nothing).
"""

from __future__ import annotations

import importlib
import os
import signal
import sys
from types import ModuleType
from typing import Any

from cityweaver import __version__

# command name -> ("module:function" in this package, one-line help). A command's module (and
# the library it imports) is loaded only when that command runs, so `cityweaver --help` and
# `cityweaver import` do not pay for torch; the help line is here so listing costs nothing.
COMMANDS = {
    "import": ("import_cmd:import_",
               "Import CityGML 1.0/2.0 buildings (files, folders, PLATEAU zips) into CityJSON."),
    "validate": ("validate_cmd:validate",
                 "Validate the LoD2 buildings of INPUT (val3dity checks, LoD2.0 findings, BMQI)."),
    "render-ortho": ("render_ortho_cmd:render_ortho",
                     "Render the buildings of INPUT into stand-in orthophoto tiles."),
    "tiles-to-xyz": ("tiles_to_xyz_cmd:tiles_to_xyz",
                     "Cut georeferenced tiles into a {z}/{x}/{y} Web Mercator pyramid."),
    "dataset": ("dataset_cmd:dataset", "Build a training dataset from every LoD2 building."),
    "train": ("train_cmd:train",
              "Train a generator (the roof model, or the triangle-token model) on a dataset."),
    "generate": ("generate_cmd:generate",
                 "Generate a LoD2.0 solid per building (model, procedural or lod1)."),
    "evaluate": ("evaluate_cmd:evaluate",
                 "Compare GENERATED buildings with GROUND_TRUTH (RMSE, Chamfer, BMQI)."),
    "export": ("export_cmd:export",
               "Export footprints (GeoPackage, GeoJSON) or meshes (glTF binary, OBJ) for GIS."),
    "view": ("view_cmd:view",
             "Write one self-contained HTML page showing the buildings in 3D."),
    "merge": ("merge_cmd:merge", "Join the shards of a --cluster job into one CityJSON file."),
}

# Thread pools: numpy's OpenBLAS starts one thread per core when numpy is imported, which
# costs CPU at start-up and buys nothing here (no command does large matrix products). Unless
# the user set one of these variables, every command gets OPENBLAS_NUM_THREADS=1, and the
# commands that do not run torch also OMP_NUM_THREADS=1 and MKL_NUM_THREADS=1; train and
# generate keep torch's own thread choice (their --threads).
THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
TORCH_COMMANDS = ("train", "generate")


def cluster_runs() -> ModuleType:
    """:mod:`cityweaver.cli.cluster_runs`, imported now: what ``--cluster`` runs (the cluster
    package is start-up that every other run would pay)."""
    return importlib.import_module("cityweaver.cli.cluster_runs")


def load_command(name: str) -> Any:
    """The click command ``name`` of :data:`COMMANDS`, its module imported now."""
    module, func = COMMANDS[name][0].split(":")
    return getattr(importlib.import_module(f"cityweaver.cli.{module}"), func)


def limit_threads(args: list[str], environ: Any = os.environ) -> None:
    """One BLAS (and, outside train / generate, OpenMP) thread for the command in ``args``,
    unless the user chose a thread count; must run before numpy is first imported."""
    if any(v in environ for v in THREAD_VARIABLES):
        return
    command = next((a for a in args if not a.startswith("-")), None)
    environ["OPENBLAS_NUM_THREADS"] = "1"
    if command not in TORCH_COMMANDS:
        environ["OMP_NUM_THREADS"] = environ["MKL_NUM_THREADS"] = "1"


def entry() -> None:
    """The ``cityweaver`` console script (and ``python -m cityweaver``)."""
    args = sys.argv[1:]
    if args == ["--version"]:  # what click's version option prints, without loading click
        sys.stdout.write(f"cityweaver, version {__version__}\n")
        return
    limit_threads(args)
    signal.signal(signal.SIGTERM, _terminated)
    importlib.import_module("cityweaver.cli.group").main()


def _terminated(signum: int, _frame: Any) -> None:
    """SIGTERM unwinds like Ctrl-C: every open output's temp file is removed on the way out
    (a SIGKILL cannot be caught: its ``.NAME.*.part`` file stays, and may be deleted)."""
    sys.stderr.write("cityweaver: terminated\n")
    raise SystemExit(128 + signum)


def __getattr__(name: str) -> Any:
    """``cityweaver.cli.main``: the click group (what tests invoke), loaded on first use."""
    if name == "main":
        return importlib.import_module("cityweaver.cli.group").main
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
