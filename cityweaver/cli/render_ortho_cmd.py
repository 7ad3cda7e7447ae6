"""``cityweaver render-ortho``: stand-in orthophoto tiles rendered from LoD2 (else LoD1) models."""

from __future__ import annotations

from dataclasses import replace

import click
import numpy as np

from cityweaver.cli.common import EXIT_INVALID, handle_errors, quiet_option
from cityweaver.imagery.render import render_ortho as run_render
from cityweaver.imagery.style import Style, random_style


@click.command("render-ortho")
@click.argument("inputs", nargs=-1, required=True, type=click.Path())
@click.option("-o", "--output", "out_dir", required=True, metavar="TILES_DIR",
              help="Folder to write the tiles (image + world file + .prj) into.")
@click.option("--gsd", default=0.25, show_default=True, type=float, metavar="M",
              help="Ground sampling distance: metres per pixel.")
@click.option("--format", "fmt", default="jpg", show_default=True,
              type=click.Choice(["jpg", "png"]), help="Tile image format.")
@click.option("--seed", default=0, show_default=True, type=int,
              help="Seed of the noise (and, with --style train, of each tile's style).")
@click.option("--style", default="default", show_default=True,
              type=click.Choice(["default", "train", "unseen"]),
              help="default: the fixed south-east sun and six roof colours; train: each tile "
                   "a random sun (east to west), colours, texture, trees and cars, shadows, "
                   "blur, noise and JPEG; unseen: a north-west low sun and colours no roof "
                   "model was trained on.")
@click.option("--sun-azimuth", type=click.FloatRange(0, 360), default=None,
              help="Override the style's sun azimuth (degrees from north, clockwise).")
@click.option("--sun-elevation", type=click.FloatRange(1, 90), default=None,
              help="Override the style's sun elevation (degrees).")
@quiet_option("No summary, progress or warnings on stderr.")
@handle_errors
def render_ortho(inputs: tuple[str, ...], out_dir: str, gsd: float, fmt: str, seed: int,
                 style: str, sun_azimuth: float | None, sun_elevation: float | None,
                 quiet: bool) -> None:
    """Render the buildings of INPUT (CityGML, CityJSON, folders) into orthophoto-like tiles.

    Roofs are shaded by their normal under the style's sun over a ground. In Japan the tiles
    are JIS X 0410 third-order mesh cells named by their code (e.g. 52350302.jpg, EPSG:6668);
    elsewhere 1 km squares of the data's CRS (tile_EPSG<n>_E<km>_N<km>).

    \b
    Examples:
      cityweaver render-ortho data/samples -o tiles
      cityweaver render-ortho osaka.city.json -o tiles --gsd 0.5 --format png
      cityweaver render-ortho city.city.json -o tiles_test --style unseen   # held-out look
    """
    look: str | Style = style
    if sun_azimuth is not None or sun_elevation is not None:
        base = random_style(np.random.default_rng(seed), style)
        look = replace(base, sun_azimuth=base.sun_azimuth if sun_azimuth is None
                       else sun_azimuth, sun_elevation=base.sun_elevation
                       if sun_elevation is None else sun_elevation)
    s = run_render(list(inputs), out_dir, gsd=gsd, fmt=fmt, seed=seed, progress=not quiet,
                   style=look)
    if not quiet:
        mpx = s.pixels / 1e6
        click.echo(f"render-ortho: {len(s.tiles)} tiles ({mpx:.1f} Mpx at {gsd} m) from "
                   f"{s.buildings} buildings, {s.triangles} roof triangles; "
                   f"{s.no_geometry} buildings without geometry; {len(s.failed)} unreadable "
                   f"files; {s.seconds:.1f} s", err=True)
    if s.failed:
        raise SystemExit(EXIT_INVALID)
