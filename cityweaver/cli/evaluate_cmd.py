"""``cityweaver evaluate``: generated buildings against ground truth (RMSE, Chamfer, BMQI)."""

from __future__ import annotations

import sys

import click

from cityweaver.cli.common import EXIT_INVALID, EXIT_OK, handle_errors
from cityweaver.evaluate import plots
from cityweaver.evaluate.matching import evaluate as evaluate_files
from cityweaver.evaluate.metrics import SAMPLES, SEED, STATUS_ERROR, STATUS_NO_MESH_GENERATED
from cityweaver.evaluate.report import markdown_report, write_json, write_text
from cityweaver.io.atomic import refuse_input_as_output


@click.command("evaluate")
@click.argument("generated")
@click.argument("ground_truth", nargs=-1, required=True)
@click.option("--report", "report", default=None, metavar="R.md",
              help="Write the Markdown report here (default: print it to stdout when no "
                   "--json is given either).")
@click.option("--json", "json_path", default=None, metavar="R.json",
              help="Write the JSON report (summary per area and every building's metrics).")
@click.option("--plots", "plots_dir", default=None, metavar="DIR",
              help="Write PNG figures here.")
@click.option("--samples", type=click.IntRange(16, 1_000_000), default=SAMPLES,
              show_default=True, help="Points sampled per surface (each direction).")
@click.option("--seed", type=int, default=SEED, show_default=True,
              help="Seed of the surface sampling (same seed, same numbers).")
@click.option("--method", "label", default=None,
              help="Name of the method in the report (default: the buildings' cw_method).")
@handle_errors
def evaluate(generated, ground_truth, report, json_path, plots_dir, samples, seed, label) -> None:
    """Compare GENERATED buildings with GROUND_TRUTH, matched by building id.

    Per pair: RMSE, Chamfer and Hausdorff distance of area-uniform surface samples (exact
    point-to-triangle distances, both directions), volume and roof-area difference, BMQI of
    both and validity. Tables per area (one per ground-truth file, named by its mesh code)
    and overall, each cell mean / median, like the paper's Table 1; buildings present on one
    side only are counted.

    \b
    Examples:
      cityweaver evaluate generated.city.json truth.city.json --report eval.md --plots figs/
      cityweaver evaluate lod1.city.jsonl truth_folder/ --json eval.json

    Exit codes: 0 evaluated, 1 some buildings could not be measured, 2 bad input.
    """
    refuse_input_as_output([generated, *ground_truth], [report, json_path])
    ev = evaluate_files([generated], list(ground_truth), method=label, samples=samples,
                        seed=seed)
    figures: list[str] = []
    if plots_dir:
        figures = plots.evaluation_figures({ev.method: ev}, plots_dir)
    text = markdown_report(ev, figures)
    if report:
        write_text(report, text)
    if json_path:
        write_json(json_path, ev)
    if not report and not json_path:
        click.echo(text, nl=False)
    s = ev.summary()["overall"]
    rmse = s.get("rmse", {}).get("mean")
    click.echo(f"cityweaver: evaluated {s['pairs']} of {s['ground_truth']} ground-truth "
               f"buildings ({ev.method}); statuses {s['status']}; mean RMSE "
               + (f"{rmse:.3f} m" if rmse is not None else "n/a"), err=True)
    broken = sum(s["status"].get(k, 0) for k in (STATUS_ERROR, STATUS_NO_MESH_GENERATED))
    sys.exit(EXIT_INVALID if broken else EXIT_OK)
