"""``cityweaver validate``: LoD2.0 conformance (val3dity checks + LoD2.0 findings) and BMQI."""

from __future__ import annotations

import json
import sys
import time
from collections import Counter
from typing import TYPE_CHECKING, Any

import click
import orjson

from cityweaver.cli import cluster_runs
from cityweaver.cli.cluster_job import cluster_options
from cityweaver.cli.common import EXIT_INVALID, EXIT_OK, fail, handle_errors, quiet_option
from cityweaver.io.atomic import atomic_output, refuse_input_as_output
from cityweaver.io.cityjson import CityJSONWriter
from cityweaver.io.inputs import open_buildings
from cityweaver.io.jsonable import jsonable
from cityweaver.io.names import shareable_name
from cityweaver.quality import bmqi
from cityweaver.quality.annotate import annotate_feature
from cityweaver.quality.validate import build_report, parameters, validate_stream

if TYPE_CHECKING:
    from cityweaver.cluster.engine import JobResult


def summary_lines(report: dict[str, Any], seconds: float, worst: int = 5) -> list[str]:
    """The human summary on stderr: counts per code, the worst buildings by BMQI."""
    ov = report["features_overview"][0]
    lines = [f"buildings validated {ov['total']}, valid {ov['valid']}, invalid "
             f"{ov['total'] - ov['valid']}"
             + (f", without LoD≥{report['parameters']['min_lod']:g} geometry "
                f"{ov['skipped_no_lod2']} (not validated)" if ov["skipped_no_lod2"] else "")]
    for e in report["errors_overview"]:
        n_b = sum(any(x["code"] == e["code"] for x in f["errors"]) for f in report["features"])
        lines.append(f"  {e['code']} {e['description']}: {e['count']} in {n_b} buildings")
    warn = Counter(w["code"] for f in report["features"] for w in f["warnings"])
    for code, n in sorted(warn.items()):
        lines.append(f"  warning {code} LOD2_NO_ROOF: {n} buildings")
    b = report.get("bmqi_overview") or {}
    if b:
        lines.append(f"BMQI median {b['median']:.3f}, mean {b['mean']:.3f}, min {b['min']:.3f}")
        scored = sorted((f for f in report["features"] if "bmqi" in f),
                        key=lambda f: f["bmqi"]["bmqi"])[:worst]
        for f in scored:
            s = f["bmqi"]
            codes = sorted({e["code"] for e in f["errors"]})
            lines.append(f"  worst: {f['id']} BMQI {s['bmqi']:.3f} (r_aa {s['r_aa']:.2f}, "
                         f"r_fv {s['r_fv']:.2f}, r_oe {s['r_oe']:.2f}) errors {codes or 'none'}")
    lines.append(f"not checked: {', '.join(str(c['code']) for c in report['not_checked'])}")
    rate = ov["total"] / seconds if seconds > 0 else 0.0
    lines.append(f"done in {seconds:.1f} s ({rate:.0f} buildings/s)")
    return lines


def _dumps(report: dict[str, Any]) -> str:
    """The report as JSON text: orjson (a sixth of json's time on a large report; NaN
    becomes null, as JSON requires), json of :func:`jsonable` where orjson cannot encode a
    value."""
    try:
        return orjson.dumps(report, option=orjson.OPT_INDENT_2 | orjson.OPT_SERIALIZE_NUMPY
                            | orjson.OPT_NON_STR_KEYS).decode("utf-8")
    except TypeError:
        return json.dumps(jsonable(report), ensure_ascii=False, indent=1)


@click.command("validate")
@click.argument("inputs", metavar="INPUT", nargs=-1, required=True,
                type=click.Path(allow_dash=True))
@click.option("--report", "report_path", default=None, metavar="R.json",
              help="Write the report (val3dity's JSON shape plus BMQI) to this file.")
@click.option("-o", "--output", default=None, metavar="ANNOTATED",
              help="Write the input back as CityJSON with cw_* attributes (.jsonl = "
                   "CityJSONSeq).")
@click.option("--tilt-tol", default=1.0, show_default=True, type=click.FloatRange(0, 90),
              metavar="DEG", help="Largest tilt of a facade from vertical.")
@click.option("--protrusion-tol", default=0.1, show_default=True, type=click.FloatRange(0),
              metavar="M", help="How far a surface may reach beyond the footprint.")
@click.option("--fail-on", default="error", show_default=True,
              type=click.Choice(["error", "never"]),
              help="error: exit 1 when a building is invalid; never: exit 0 anyway.")
@click.option("--min-lod", default=2.0, show_default=True, type=float,
              help="Validate geometries of this LoD and above (1 for LoD1 checks).")
@cluster_options
@quiet_option("No summary or warnings on stderr.")
@handle_errors
def validate(inputs: tuple[str, ...], report_path: str | None, output: str | None,
             tilt_tol: float, protrusion_tol: float, fail_on: str, min_lod: float,
             cluster: str | None, force: bool, quiet: bool) -> None:
    """Validate the LoD2 buildings of INPUT (CityJSON 1.1/2.0, CityJSONSeq, `-`, CityGML).

    Every Building / BuildingPart geometry of LoD ≥ 2 gets val3dity's checks (codes 101-405,
    902, at val3dity's tolerances; 601 between a building's solids), the LoD2.0 findings 1001
    (facade tilted more than --tilt-tol), 1002 (surface beyond the footprint by more than
    --protrusion-tol), warning 1003 (no roof), and its BMQI.

    \b
    Examples:
      cityweaver validate osaka.city.json --report report.json
      cityweaver import x.gml --seq | cityweaver validate - -o annotated.city.jsonl
      cityweaver validate 52350301_bldg_6697_op.gml --tilt-tol 2 --fail-on never

      cityweaver validate plateau_zips/ --cluster local:4 -o checked_job/

    With --cluster, INPUT may be several inputs and -o is a folder: one annotated shard, one
    report (NAME.report.json) and one record per input, and manifest.json.

    Exit codes: 0 all valid, 1 some building invalid, 2 bad input.
    """
    if cluster:
        if report_path:
            fail("--report is per unit with --cluster (OUT_DIR/NAME.report.json)")
        options = {"tilt_tol": tilt_tol, "protrusion_tol": protrusion_tol, "min_lod": min_lod}
        sys.exit(_validate_cluster(list(inputs), output, options, fail_on, cluster, force,
                                   quiet))
    if len(inputs) != 1:
        fail("validate takes one INPUT (several with --cluster)")
    input_ = inputs[0]
    refuse_input_as_output([input_], [output, report_path])
    start = time.perf_counter()
    stream = open_buildings([input_], lod="all")
    reports, skipped = [], 0
    writer = None
    if output:
        seq = output.endswith((".jsonl", ".cjseq"))
        writer = CityJSONWriter(output, seq=seq,
                                metadata={"cw_bmqi_definition": bmqi.definition()})
        writer.__enter__()
    try:
        for i, (feature, rep) in enumerate(validate_stream(stream, tilt_tol, protrusion_tol,
                                                           min_lod)):
            if writer is not None:
                if i == 0:
                    writer.epsg = stream.epsg
                    writer.extra_metadata = {**stream.metadata, **writer.extra_metadata}
                writer.write(annotate_feature(feature, rep))
            if rep is None:
                skipped += 1
            else:
                reports.append(rep)
    except BaseException as e:
        if writer is not None:
            writer.__exit__(type(e), e, e.__traceback__)
        raise
    if writer is not None:
        writer.__exit__(None, None, None)
    report = build_report(reports, parameters(tilt_tol, protrusion_tol, min_lod), skipped,
                          shareable_name(input_))
    if report_path:
        with atomic_output(report_path, "w") as fh:
            fh.write(_dumps(report))
    if not quiet:
        for line in summary_lines(report, time.perf_counter() - start):
            click.echo(f"cityweaver validate: {line}", err=True)
    sys.stdout.flush()
    invalid = not report["validity"]
    sys.exit(EXIT_INVALID if invalid and fail_on == "error" else EXIT_OK)


def _validate_cluster(inputs: list[str], output: str | None, options: dict[str, Any],
                      fail_on: str, cluster: str, force: bool, quiet: bool) -> int:
    """validate --cluster."""
    cr = cluster_runs()

    def summarise(result: JobResult) -> tuple[list[str], bool]:
        records = cr.done_records(result)
        invalid = cr.invalid_buildings(records) > 0 and fail_on == "error"
        return cr.validate_lines(records, result.seconds), invalid

    return int(cr.run_cluster("validate", inputs, output, options, cluster, force, quiet,
                              summarise, cr.validate_work))
