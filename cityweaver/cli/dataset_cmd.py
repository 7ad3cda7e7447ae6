"""``cityweaver dataset``: training data from LoD2 buildings, in shards + manifest.

``--kind roof`` (default): the roof model's samples (:mod:`cityweaver.data.roofset`);
``--kind mesh``: the triangle-token model's (:mod:`cityweaver.data.build`).
"""

from __future__ import annotations

import click

from cityweaver.cli.common import (
    EXIT_INVALID,
    check_zoom,
    handle_errors,
    quiet_option,
    zoom_option,
)
from cityweaver.data.build import BuildOptions, build_dataset
from cityweaver.data.roofset import RoofBuildOptions, build_roof_dataset


@click.command("dataset")
@click.argument("inputs", nargs=-1, required=True, type=click.Path())
@click.option("-o", "--output", "out_dir", required=True, metavar="DATASET_DIR",
              help="Folder to write manifest.json, train/ and val/ shards into (replaced).")
@click.option("--kind", default="roof", show_default=True, type=click.Choice(["roof", "mesh"]),
              help="roof: samples of the roof model (--method model); mesh: of the "
                   "triangle-token model (--method mesh).")
@click.option("--images", default=None, metavar="TILES_DIR",
              help="Folder of image tiles (world files, GeoTIFF, mesh-code names, or an XYZ "
                   "web-map folder {z}/{x}/{y}.jpg|png). roof: one crop each from them "
                   "instead of rendered stand-in crops.")
@zoom_option
@click.option("--images-crs", default=None, metavar="EPSG:N",
              help="CRS of world-file tiles that have no .prj.")
@click.option("--max-faces", default=None, type=click.IntRange(min=1),
              help="Skip buildings with more triangles than this (kept after the tokenizer "
                   "drops degenerate ones). Default and upper bound: what --max-len holds.")
@click.option("--max-len", default=2048, show_default=True, type=click.IntRange(min=16),
              help="Context of the model to train, in tokens (tiny/small 2048, base 4096).")
@click.option("--split", default=None, type=click.FloatRange(0, 1, min_open=True),
              help="Share of each source's LoD2 buildings (estimated, whole areas) that goes "
                   "to training (default: roof 0.8, mesh 0.9).")
@click.option("--styles", default=2, show_default=True, type=click.IntRange(min=1),
              help="roof: rendered crops per building (training: styles of the 'train' "
                   "family; validation: one of them and one 'unseen').")
@click.option("--height", default="attribute", show_default=True,
              type=click.Choice(["attribute", "span"]),
              help="roof: the height the generator is given: the input's measuredHeight "
                   "(LoD1 kept) or the LoD2 height span.")
@click.option("--seed", default=0, show_default=True, type=int, help="roof: style draws.")
@click.option("--jobs", "-j", default=1, show_default=True, type=click.IntRange(min=1),
              help="roof: worker processes (a file each).")
@click.option("--bins", default=128, show_default=True, type=int,
              help="Quantisation levels per axis.")
@click.option("--vocab", "mode", default="axis", show_default=True,
              type=click.Choice(["axis", "unified"]),
              help="axis: separate x/y/z token ranges; unified: one shared range (MeshXL).")
@click.option("--image-size", default=64, show_default=True, type=int,
              help="Crop size in pixels (square, RGB).")
@click.option("--margin", default=0.1, show_default=True, type=float,
              help="Crop margin around the footprint, as a share of its longer side.")
@click.option("--mask-outside", is_flag=True, help="Black out crop pixels outside the footprint.")
@click.option("--validate", "validate_mode", default="shell", show_default=True,
              type=click.Choice(["shell", "strict", "minimal"]),
              help="Which validator errors skip a building: shell/solid errors (3xx-4xx), "
                   "any error, or none (only the minimal volume check; fastest).")
@quiet_option("No progress, warnings or summary on stderr.")
@handle_errors
def dataset(inputs: tuple[str, ...], out_dir: str, kind: str, images: str | None,
            zoom: int | None,
            images_crs: str | None, max_faces: int | None, max_len: int, split: float | None,
            styles: int, height: str, seed: int, jobs: int, bins: int, mode: str,
            image_size: int, margin: float,
            mask_outside: bool, validate_mode: str, quiet: bool) -> None:
    """Build a training dataset from every LoD2 building of INPUT (CityGML, CityJSON, folders).

    Train and validation are split by area (PLATEAU mesh code, else source file).

    \b
    Examples:
      cityweaver dataset data/samples -o ds                          # roof model, rendered crops
      cityweaver dataset plateau_download/ cityjson_folder/ -o ds --jobs 2
      cityweaver render-ortho data/samples -o tiles
      cityweaver dataset data/samples --kind mesh --images tiles -o ds_mesh --max-faces 150
    """
    _refuse_options_of_the_other_kind(kind)
    check_zoom(zoom, images)
    if kind == "roof":
        share = 0.8 if split is None else split
        _roof(inputs, out_dir, RoofBuildOptions(styles=styles, split=share, seed=seed,
                                                images=images, zoom=zoom, height=height, jobs=jobs,
                                                progress=not quiet), quiet)
        return
    opts = BuildOptions(images=images, images_crs=images_crs, zoom=zoom, max_faces=max_faces,
                        max_len=max_len, split=0.9 if split is None else split, bins=bins,
                        mode=mode,
                        image_size=image_size, margin=margin, mask_outside=mask_outside,
                        validate=validate_mode,
                        progress=not quiet)
    m = build_dataset(list(inputs), out_dir, opts)
    c = m["counts"]
    if not quiet:
        per = ", ".join(f"{s} {v['train']}+{v['val']}" for s, v in sorted(c["per_source"].items()))
        skipped = ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in m["skipped"].items() if v)
        click.echo(f"dataset: {c['train']} train + {c['val']} val samples ({per}); "
                   f"{c['with_image']} with image, {c['without_image']} without; "
                   f"skipped: {skipped or 'none'}; {len(m['failed_files'])} unreadable files; "
                   f"{m['seconds']} s -> {out_dir}", err=True)
    if m["failed_files"]:
        raise SystemExit(EXIT_INVALID)


MESH_ONLY = ("images_crs", "max_faces", "max_len", "bins", "mode", "image_size", "margin",
             "mask_outside", "validate_mode")
ROOF_ONLY = ("styles", "height", "seed", "jobs")


def _refuse_options_of_the_other_kind(kind: str) -> None:
    """A usage error (exit 2) for an option the chosen --kind ignores, named as typed."""
    ctx = click.get_current_context()
    other = MESH_ONLY if kind == "roof" else ROOF_ONLY
    given = [p for p in ctx.command.params if p.name in other
             and ctx.get_parameter_source(p.name) == click.core.ParameterSource.COMMANDLINE]
    if given:
        names = ", ".join(max(p.opts, key=len) for p in given)
        wanted = "mesh" if kind == "roof" else "roof"
        raise click.UsageError(f"{names}: only for --kind {wanted}")


def _roof(inputs: tuple[str, ...], out_dir: str, opts: RoofBuildOptions, quiet: bool) -> None:
    m = build_roof_dataset(list(inputs), out_dir, opts)
    c = m["counts"]
    if not quiet:
        per = ", ".join(f"{s} {v['train']}+{v['val']}" for s, v in sorted(c["per_source"].items()))
        kinds = ", ".join(f"{k} {v}" for k, v in c["kinds"].items())
        skipped = ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in m["skipped"].items() if v)
        click.echo(f"dataset: {c['train']} train + {c['val']} val samples ({per}); roofs: "
                   f"{kinds}; skipped: {skipped or 'none'}; {len(m['failed_files'])} "
                   f"unreadable files; {m['seconds']} s -> {out_dir}", err=True)
    if m["failed_files"]:
        raise SystemExit(EXIT_INVALID)
