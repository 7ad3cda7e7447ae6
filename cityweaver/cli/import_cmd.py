"""``cityweaver import``: CityGML 1.0/2.0 (PLATEAU, NRW, ...) → CityJSON 2.0 / CityJSONSeq."""

from __future__ import annotations

import sys
import time
from typing import TYPE_CHECKING, Any

import click

from cityweaver.cli import cluster_runs
from cityweaver.cli.cluster_job import cluster_options
from cityweaver.cli.common import Progress, handle_errors, quiet_option
from cityweaver.io.atomic import refuse_input_as_output
from cityweaver.io.citygml import read_citygml
from cityweaver.io.cityjson import write_stream

if TYPE_CHECKING:
    from cityweaver.cluster.engine import JobResult


def summary_lines(stats: dict[str, Any], epsg: int | None, seconds: float) -> list[str]:
    """The stderr summary: what was read, what was written, and what was not."""
    lods = ", ".join(f"LoD{i} {stats[f'lod{i}']}" for i in range(5) if stats.get(f"lod{i}"))
    mb = stats.get("bytes", 0) / 1e6
    lines = [
        (f"files {stats['files']} ({mb:.1f} MB), buildings {stats['buildings']}, "
         f"parts {stats['parts']}, installations {stats['installations']}"),
        (f"geometries {stats['geometries']} ({lods or 'none'}), surfaces {stats['surfaces']}, "
         f"attributes {stats['attributes']} ({stats['attributes_decoded']} decoded from code "
         f"lists)"),
        f"CRS EPSG:{epsg}" if epsg else "CRS unknown",
    ]
    problems = [f"{k.replace('_', ' ')} {stats[k]}" for k in
                ("open_shells", "duplicate_points", "degenerate_rings", "unresolved_xlinks")
                if stats.get(k)]
    if problems:
        lines.append(f"geometry problems {stats['geometry_problems']} (kept as they are): "
                     + ", ".join(problems))
    if stats.get("surfaces_outside_solid"):
        lines.append(f"boundary surfaces not part of any solid (not written): "
                     f"{stats['surfaces_outside_solid']}")
    if stats.get("unknown_elements"):
        top = ", ".join(f"{t} {n}" for t, n in stats["unknown_tags"].most_common(6))
        lines.append(f"unknown elements {stats['unknown_elements']} (not converted): {top}")
    if stats.get("skipped_elements"):
        lines.append(f"skipped elements {stats['skipped_elements']} (terrain intersections, "
                     f"curves, appearances, interiors)")
    if stats.get("other_objects"):
        lines.append(f"non-building city objects skipped {stats['other_objects']}")
    if stats.get("warnings"):
        lines.append(f"warnings {stats['warnings']}")
    rate = stats["buildings"] / seconds if seconds > 0 else 0.0
    lines.append(f"done in {seconds:.1f} s ({rate:.0f} buildings/s, {mb / max(seconds, 1e-9):.1f}"
                 f" MB/s)")
    return lines


@click.command("import")
@click.argument("inputs", nargs=-1, required=True, type=click.Path())
@click.option("-o", "--output", default=None, metavar="FILE",
              help="CityJSON file to write (atomically); stdout when omitted.")
@click.option("--seq", is_flag=True, help="Write CityJSONSeq (one building per line, streamed).")
@click.option("--lod", default="highest", show_default=True,
              type=click.Choice(["highest", "all", "0", "1", "2", "3"]),
              help="Which LoD to keep per city object.")
@click.option("--crs", default="auto", show_default=True, metavar="auto|keep|EPSG:N",
              help="auto: geographic input → JGD2011 plane-rectangular zone (x=easting, "
                   "y=northing), projected input kept; keep: input CRS; EPSG:N: reproject.")
@click.option("--crs-override", default=None, metavar="EPSG:N",
              help="Use this CRS for the input instead of its srsName (unknown or missing).")
@cluster_options
@quiet_option("No progress lines, warnings or summary on stderr.")
@handle_errors
def import_(inputs: tuple[str, ...], output: str | None, seq: bool, lod: str, crs: str,
            crs_override: str | None, cluster: str | None, force: bool, quiet: bool) -> None:
    """Import CityGML 1.0/2.0 buildings (files, folders, PLATEAU zips) into CityJSON 2.0.

    \b
    Examples:
      cityweaver import data/samples/52350301_bldg_6697_op.gml -o osaka.city.json
      cityweaver import 13100_tokyo23-ku_2022_citygml_1_op.zip --seq > tokyo.city.jsonl
      cityweaver import LoD2_32_360_5641_1_NW.gml --lod 2 -o nrw.city.json
      cityweaver import plateau_zips/ --cluster local:4 -o tokyo_job/   # then: cityweaver merge

    With --cluster, -o is a folder: one CityJSONSeq shard and one record per input document
    (a file or a zip member), and manifest.json; a rerun skips the units already done.
    """
    if cluster:
        sys.exit(_import_cluster(list(inputs), output, lod, crs, crs_override, cluster, force,
                                 quiet))
    refuse_input_as_output(inputs, [output])
    start = time.perf_counter()
    stream = read_citygml(list(inputs), lod=lod, crs=crs, crs_override=crs_override)
    write_stream(stream if quiet else Progress(stream, "import"), output, seq=seq)
    if not quiet:
        for line in summary_lines(stream.stats, stream.epsg, time.perf_counter() - start):
            click.echo(f"cityweaver import: {line}", err=True)
    sys.stdout.flush()


def _import_cluster(inputs: list[str], output: str | None, lod: str, crs: str,
                    crs_override: str | None, cluster: str, force: bool, quiet: bool) -> int:
    """import --cluster."""
    cr = cluster_runs()
    # --crs auto: the zone of the first building, for every unit (as one process does)
    options = {"lod": lod, "crs": cr.job_crs(cr.unit_sources(inputs), crs, crs_override),
               "crs_override": crs_override}

    def summarise(result: JobResult) -> tuple[list[str], bool]:
        records = cr.done_records(result)
        epsg = next((r.get("epsg") for r in records if r.get("epsg")), None)
        return summary_lines(cr.import_stats(records), epsg, result.seconds), False

    return int(cr.run_cluster("import", inputs, output, options, cluster, force, quiet,
                              summarise, cr.import_work))
