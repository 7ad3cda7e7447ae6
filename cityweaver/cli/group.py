"""The ``cityweaver`` click group: lists the commands of :data:`cityweaver.cli.COMMANDS`
without importing them and loads the one that runs (:func:`cityweaver.cli.load_command`)."""

from __future__ import annotations

import click

from cityweaver import __version__, log
from cityweaver.cli import COMMANDS, load_command


class LazyGroup(click.Group):
    """A group whose subcommands are imported on first use."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return list(COMMANDS)

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        return load_command(cmd_name) if cmd_name in COMMANDS else None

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
