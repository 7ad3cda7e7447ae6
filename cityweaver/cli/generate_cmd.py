"""``cityweaver generate``: LoD2.0 solids for every building, into CityJSON / CityJSONSeq."""

from __future__ import annotations

import sys
from dataclasses import replace
from typing import TYPE_CHECKING

import click

from cityweaver import log
from cityweaver.cli import cluster_runs
from cityweaver.cli.cluster_job import cluster_options
from cityweaver.cli.common import (
    EXIT_INVALID,
    EXIT_OK,
    EXIT_USAGE,
    Progress,
    check_zoom,
    handle_errors,
    quiet_option,
    zoom_option,
)
from cityweaver.generate import (
    METHODS,
    GenerateOptions,
    ModelUnavailable,
    RoofParams,
    generate_stream,
)
from cityweaver.generate.methods import Method, create
from cityweaver.io.atomic import refuse_input_as_output
from cityweaver.io.cityjson import write_stream
from cityweaver.io.inputs import open_buildings
from cityweaver.model.kinds import method_of_model

if TYPE_CHECKING:
    from cityweaver.cluster.engine import JobResult


@click.command("generate")
@click.argument("inputs", nargs=-1, required=True)
@click.option("--images", type=click.Path(), default=None,
              help="Folder of aerial tiles: world files / GeoTIFF / mesh-code names, or an "
                   "XYZ web-map folder {z}/{x}/{y}.jpg|png (EPSG:3857).")
@zoom_option
@click.option("--model", "model_path", type=click.Path(), default=None,
              help="Model folder (default: the method's shipped one, cityweaver/models/roof/ "
                   "for model, cityweaver/models/mesh/ for mesh).")
@click.option("-o", "--output", default=None, help="Output file (default: stdout).")
@click.option("--seq", is_flag=True, help="Write CityJSONSeq (one feature per line).")
@click.option("--method", type=click.Choice(METHODS), default=None,
              help="model: the roof model (default when it is available); mesh: the paper's "
                   "triangle-token model; procedural: hip/gable/flat by footprint; lod1: the "
                   "footprint extruded to the height.")
@click.option("--max-rounds", type=click.IntRange(1, 100), default=10, show_default=True,
              help="mesh: sampling rounds per building before keeping the best candidate.")
@click.option("--patience", type=click.IntRange(0, 100), default=1, show_default=True,
              help="mesh: give a building up to the procedural fallback after this many "
                   "rounds in a row in which none of its candidates closed a solid (0 = always "
                   "run --max-rounds).")
@click.option("--simplify", type=click.FloatRange(0, 10), default=1.0, show_default=True,
              help="mesh: footprint corners closer than this many quantisation steps to the line "
                   "through their neighbours are dropped before the model sees the footprint "
                   "(0 = off); the model's solid stands on that footprint.")
@click.option("--candidates", type=click.IntRange(1, 64), default=4, show_default=True,
              help="model: best-ranked fitted roofs scored per building; mesh: candidates "
                   "sampled per building and round (one batch).")
@click.option("--bmqi-threshold", type=click.FloatRange(0, 1), default=0.95, show_default=True,
              help="Stop at the first valid candidate with at least this BMQI.")
@click.option("--top-p", type=click.FloatRange(0, 1, min_open=True), default=0.95,
              show_default=True, help="mesh: nucleus sampling mass.")
@click.option("--temperature", type=click.FloatRange(0, min_open=True), default=1.0,
              show_default=True)
@click.option("--roof", type=click.Choice(["auto", "hip", "gable", "flat"]), default="auto",
              show_default=True, help="Procedural roof shape (auto: gable/hip/flat by footprint).")
@click.option("--pitch", type=click.FloatRange(1, 80), default=30.0, show_default=True,
              help="Procedural roof pitch in degrees.")
@click.option("--ignore-attributes", is_flag=True,
              help="Let the image alone decide each roof: do not weigh the roof type the "
                   "input's attributes give (NRW's roofType codes, Vienna's FLACHDACH ...).")
@click.option("--replace-lods", is_flag=True, help="Drop the input's other LoDs.")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="cpu",
              show_default=True, help="Where the model runs.")
@click.option("--seed", type=int, default=0, show_default=True, help="Sampling seed.")
@click.option("--threads", type=click.IntRange(0, 256), default=1, show_default=True,
              help="CPU threads for the model (0 = torch's default).")
@click.option("--max-faces", type=click.IntRange(4, 2000), default=200, show_default=True,
              help="Length cap of a generated building, in triangles.")
@click.option("--precision", type=click.Choice(["fp32", "bf16", "int8", "int4"]),
              default="fp32", show_default=True,
              help="Arithmetic of the model's sampling steps: bf16 is fastest for batches of "
                   "candidates, int8 / int4 for one at a time; each changes the logits slightly "
                   "(README: generate, performance).")
@click.option("--jobs", "-j", type=click.IntRange(1, 256), default=1, show_default=True,
              help="Worker processes (each loads the model once); about N times faster on N "
                   "cores.")
@cluster_options
@quiet_option("No progress lines or per-building warnings.")
@handle_errors
def generate(inputs, images, zoom, model_path, output, seq, method, max_rounds, patience, simplify,
             candidates, bmqi_threshold, top_p, temperature, roof, pitch, ignore_attributes,
             replace_lods, device,
             seed, threads, max_faces, precision, jobs, cluster, force, quiet) -> None:
    """Generate a LoD2.0 solid (Roof/Wall/Ground semantics, BMQI attributes) per building.

    \b
    Examples:
      cityweaver generate city.city.json --images tiles/ -o city_lod2.city.json
      cityweaver generate city.city.json --method procedural --seq | cjio --suppress_msg stdin info
      cityweaver generate city.city.json --images tiles/ --jobs 4 -o city_lod2.city.json
      cityweaver generate city.city.json --images gsi_xyz/ --zoom 18 -o city_lod2.city.json
      cityweaver generate city.city.json --images tiles/ --method mesh -o paper.city.json
      cityweaver generate job_import/*.city.jsonl --cluster local:4 -o job_generate/

    With --cluster, -o is a folder: one shard and one record per input, and manifest.json;
    each worker loads the model once, and seeds follow the unit, so the output does not
    depend on the workers (--jobs is not used).

    Without --method, the model is used when one is available; otherwise the procedural
    baseline is used, with a warning and exit code 1.

    Where the input gives a roof type (NRW's AdV roofType, Vienna's FLACHDACH / SATTELDACH
    ...), the model weighs it with the image: a roof the data call gable is written pitched
    even where the image shows no slope. --ignore-attributes turns that off.

    Exit codes: 0 all generated, 1 some buildings failed (others still written) or no model
    (procedural used instead), 2 bad input or an unusable --model.
    """
    options = GenerateOptions(zoom=zoom, max_rounds=max_rounds, patience=patience,
                              simplify=simplify,
                              candidates=candidates,
                              bmqi_threshold=bmqi_threshold, top_p=top_p,
                              temperature=temperature, replace_lods=replace_lods,
                              use_attributes=not ignore_attributes,
                              device=device, seed=seed,
                              max_faces=max_faces, threads=threads or None, jobs=jobs,
                              precision=precision,
                              roof=RoofParams(pitch_deg=pitch, shape=roof))
    check_zoom(zoom, images)
    chosen = method or (method_of_model(model_path) if model_path else "model")
    if cluster:
        sys.exit(_generate_cluster(list(inputs), output, options, chosen, method, images,
                                   model_path, cluster, force, quiet))
    refuse_input_as_output(inputs, [output])
    try:
        gen = generate_stream(open_buildings(list(inputs)), images=images, method=chosen,
                              model=model_path, options=options)
    except ModelUnavailable as e:
        if method in ("model", "mesh") or model_path is not None:
            click.echo(f"cityweaver: error: {e}", err=True)
            sys.exit(EXIT_USAGE)
        # no explicit choice: say clearly that the baseline is used instead, and exit 1
        log.warn(f"{e}; generating with --method procedural instead (exit code 1)")
        gen = generate_stream(open_buildings(list(inputs)), method="procedural", options=options)
        fell_back = True
    else:
        fell_back = False
    if images and gen.options.method not in ("model", "mesh"):
        click.echo("cityweaver: note: --images is only used by --method model and mesh",
                   err=True)
    s = gen.summary
    write_stream(gen if quiet else Progress(
        gen, "generate", count=lambda: s.buildings,
        extra=lambda: f", {s.fallbacks} model fallbacks, {s.failed} failed"), output, seq=seq)
    click.echo(gen.summary_text(), err=True)
    sys.exit(EXIT_INVALID if gen.summary.failed or fell_back else EXIT_OK)


def _generate_cluster(inputs: list[str], output: str | None, options: GenerateOptions,
                      chosen: str, method: str | None, images: str | None,
                      model_path: str | None, cluster: str, force: bool, quiet: bool) -> int:
    """generate --cluster: the method is set up here once, to fail (or fall back to the
    procedural baseline) before any unit runs, and to put its model's hash into the job's
    options hash; each worker then sets up its own copy once."""
    cr = cluster_runs()
    opts = replace(options, method=chosen, jobs=1, images=str(images) if images else None,
                   model=str(model_path) if model_path else None)
    fell_back = False
    try:
        local: Method = create(opts)
    except ModelUnavailable as e:
        if method in ("model", "mesh") or model_path is not None:
            click.echo(f"cityweaver: error: {e}", err=True)
            return EXIT_USAGE
        log.warn(f"{e}; generating with --method procedural instead (exit code 1)")
        opts = replace(opts, method="procedural", images=None, model=None)
        local, fell_back = create(opts), True
    hashed = {**opts.header(), **local.metadata()}

    def summarise(result: JobResult) -> tuple[list[str], bool]:
        summary, counters = cr.generate_summary(cr.done_records(result), result.seconds)
        lines = [summary.text(), *local.summary_lines(counters)]
        return "\n".join(lines).splitlines(), bool(summary.failed) or fell_back

    return int(cr.run_cluster("generate", inputs, output, hashed, cluster, force, quiet,
                              summarise, cr.generate_work, opts))
