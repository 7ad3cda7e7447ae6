"""``cityweaver view``: one self-contained HTML page showing the buildings in 3D."""

from __future__ import annotations

import time

import click

from cityweaver.cli.common import handle_errors, quiet_option
from cityweaver.io.atomic import refuse_input_as_output
from cityweaver.view.legend import SCHEMES
from cityweaver.view.page import PageSummary, ViewOptions, build_page, write_page


def summary_line(summary: PageSummary, size: int, seconds: float, target: str | None) -> str:
    """One line on stderr: what is in the page and how big it is."""
    parts = [f"{summary.buildings[k]} {'' if k == 'buildings' else k + ' '}buildings "
             f"({summary.triangles[k]} triangles"
             + (f", {summary.skipped[k]} without surfaces skipped" if summary.skipped[k] else "")
             + ")" for k in summary.buildings]
    ground = (f", ground image {summary.ground.coverage:.0%} covered"
              if summary.ground is not None else "")
    where = target if target and target != "-" else "stdout"
    return (f"{', '.join(parts)} in {summary.chunks} meshes{ground}; {size / 1e6:.1f} MB "
            f"written to {where} in {seconds:.1f} s")


@click.command("view")
@click.argument("inputs", metavar="INPUT...", nargs=-1, required=True,
                type=click.Path(allow_dash=True))
@click.option("-o", "--output", default=None, metavar="VIEW.html",
              help="The page to write (default: stdout).")
@click.option("--color-by", default="cw_bmqi", show_default=True, type=click.Choice(SCHEMES),
              help="The attribute the buildings are coloured by first (the page can switch).")
@click.option("--report", "reports", multiple=True, metavar="R.json",
              help="A validate --report or evaluate --json report: findings and RMSE per "
                   "building (repeatable).")
@click.option("--compare", "compare", multiple=True, metavar="GT.city.json",
              help="Ground truth to show beside the input or toggled with it (repeatable).")
@click.option("--images", default=None, metavar="TILES",
              help="A folder of ortho tiles (any kind generate's --images takes, XYZ "
                   "included): their crop is laid on the ground.")
@click.option("--title", default=None, help="The page's title (default: the first input's name).")
@click.option("--min-lod", default=1.0, show_default=True, type=float,
              help="Show each building's highest geometry of this LoD or above.")
@quiet_option("No summary or warnings on stderr.")
@handle_errors
def view(inputs: tuple[str, ...], output: str | None, color_by: str, reports: tuple[str, ...],
         compare: tuple[str, ...], images: str | None, title: str | None, min_lod: float,
         quiet: bool) -> None:
    """Write one HTML page that shows the buildings of INPUT in 3D.

    The page is self-contained (three.js is inlined; no server, no network): open it from
    disk in a browser. Buildings are coloured by --color-by with a legend (switchable in the
    page), a north arrow shows the heading, and a click on a building shows its id, its
    attributes and the validator's findings (cw_errors, or --report's).

    \b
    Examples:
      cityweaver validate osaka.city.json -o checked.city.json --fail-on never
      cityweaver view checked.city.json -o view.html
      cityweaver view gen.city.json --compare osaka.city.json --report eval.json \\
          --color-by rmse -o compare.html
      cityweaver view gen.city.json --images data/samples/tiles --color-by cw_roof_type \\
          -o view.html

    Exit codes: 0 success, 2 bad usage or unreadable input (nothing is written).
    """
    refuse_input_as_output([*inputs, *compare, *reports], [output])
    start = time.perf_counter()
    options = ViewOptions(color_by=color_by, reports=reports, compare=compare, images=images,
                          title=title, min_lod=min_lod)
    html, summary = build_page(inputs, options)
    size = write_page(html, output)
    if not quiet:
        line = summary_line(summary, size, time.perf_counter() - start, output)
        click.echo(f"cityweaver view: {line}", err=True)
