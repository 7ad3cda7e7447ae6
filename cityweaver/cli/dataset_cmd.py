"""``cityweaver dataset``: tokenised LoD2 buildings with image crops, in shards + manifest."""

from __future__ import annotations

import click

from cityweaver.cli.common import EXIT_INVALID, handle_errors, quiet_option
from cityweaver.data.build import BuildOptions, build_dataset


@click.command("dataset")
@click.argument("inputs", nargs=-1, required=True, type=click.Path())
@click.option("-o", "--output", "out_dir", required=True, metavar="DATASET_DIR",
              help="Folder to write manifest.json, train/ and val/ shards into (replaced).")
@click.option("--images", default=None, metavar="TILES_DIR",
              help="Folder of image tiles (world files, GeoTIFF or mesh-code names).")
@click.option("--images-crs", default=None, metavar="EPSG:N",
              help="CRS of world-file tiles that have no .prj.")
@click.option("--max-faces", default=None, type=click.IntRange(min=1),
              help="Skip buildings with more triangles than this (kept after the tokenizer "
                   "drops degenerate ones). Default and upper bound: what --max-len holds.")
@click.option("--max-len", default=2048, show_default=True, type=click.IntRange(min=16),
              help="Context of the model to train, in tokens (tiny/small 2048, base 4096).")
@click.option("--split", default=0.9, show_default=True, type=float,
              help="Share of each source's areas (by bytes) that goes to training.")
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
def dataset(inputs: tuple[str, ...], out_dir: str, images: str | None, images_crs: str | None,
            max_faces: int | None, max_len: int, split: float, bins: int, mode: str,
            image_size: int, margin: float,
            mask_outside: bool, validate_mode: str, quiet: bool) -> None:
    """Build a training dataset from every LoD2 building of INPUT (CityGML, CityJSON, folders).

    Train and validation are split by area (PLATEAU mesh code, else source file).

    \b
    Examples:
      cityweaver render-ortho data/samples -o tiles
      cityweaver dataset data/samples --images tiles -o ds
      cityweaver dataset plateau_download/ cityjson_folder/ -o ds --max-faces 150
    """
    opts = BuildOptions(images=images, images_crs=images_crs, max_faces=max_faces,
                        max_len=max_len, split=split, bins=bins, mode=mode,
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
