"""The ``cityweaver`` command group. Each command lives in its own module of this package and
only parses options, calls the library, and reports; the work is done in the library."""

from __future__ import annotations

import importlib

import click

from cityweaver import __version__

# command name -> "module:function" in this package; imported only when the command runs,
# so `cityweaver import` does not pay for torch.
COMMANDS = {
    "import": "import_cmd:import_",
    "validate": "validate_cmd:validate",
    "render-ortho": "render_ortho_cmd:render_ortho",
    "dataset": "dataset_cmd:dataset",
    "train": "train_cmd:train",
    "generate": "generate_cmd:generate",
    "evaluate": "evaluate_cmd:evaluate",
}


class LazyGroup(click.Group):
    """A group whose subcommands are imported on first use."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        available = []
        for name, target in COMMANDS.items():
            module = target.split(":")[0]
            if importlib.util.find_spec(f"cityweaver.cli.{module}") is not None:
                available.append(name)
        return available

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        target = COMMANDS.get(name)
        if target is None:
            return None
        module, func = target.split(":")
        try:
            mod = importlib.import_module(f"cityweaver.cli.{module}")
        except ModuleNotFoundError as e:
            if e.name == f"cityweaver.cli.{module}":
                return None
            raise
        return getattr(mod, func)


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
