"""The ``cityweaver`` command group. Each command lives in its own module of this package and
only parses options, calls the library, and reports; the work is done in the library."""

from __future__ import annotations

import importlib

import click

from cityweaver import __version__, log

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
    "dataset": ("dataset_cmd:dataset", "Build a training dataset from every LoD2 building."),
    "train": ("train_cmd:train", "Train the mesh generator on a dataset."),
    "generate": ("generate_cmd:generate",
                 "Generate a LoD2.0 solid per building (model, procedural or lod1)."),
    "evaluate": ("evaluate_cmd:evaluate",
                 "Compare GENERATED buildings with GROUND_TRUTH (RMSE, Chamfer, BMQI)."),
}


class LazyGroup(click.Group):
    """A group whose subcommands are imported on first use."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return list(COMMANDS)

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        entry = COMMANDS.get(cmd_name)
        if entry is None:
            return None
        module, func = entry[0].split(":")
        command: click.Command = getattr(importlib.import_module(f"cityweaver.cli.{module}"),
                                         func)
        return command

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        """The command list from :data:`COMMANDS`, without importing a single command."""
        with formatter.section("Commands"):
            formatter.write_dl([(name, text) for name, (_, text) in COMMANDS.items()])


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="cityweaver")
def main() -> None:
    """cityweaver: PLATEAU CityGML to CityJSON, LoD2.0 validation (BMQI), generation.

    \b
    Examples:
      cityweaver import data/samples/52350301_bldg_6697_op.gml -o osaka.city.json
      cityweaver import plateau_city.zip --seq | cjio --suppress_msg stdin info
      cityweaver validate osaka.city.json --report report.json

    Data goes to stdout only when no -o is given; progress and summaries go to stderr.
    Exit codes: 0 success, 1 invalid buildings / partial failure, 2 bad usage or input.
    """
    log.set_quiet(False)  # each run starts loud; a command's -q silences it
