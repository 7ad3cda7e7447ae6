"""``cityweaver render-ortho``: stand-in orthophoto tiles rendered from LoD2 (else LoD1) models."""

from __future__ import annotations

import click

from cityweaver.cli.common import EXIT_INVALID, handle_errors, quiet_option
from cityweaver.imagery.render import render_ortho as run_render


@click.command("render-ortho")
@click.argument("inputs", nargs=-1, required=True, type=click.Path())
@click.option("-o", "--output", "out_dir", required=True, metavar="TILES_DIR",
              help="Folder to write the tiles (image + world file + .prj) into.")
@click.option("--gsd", default=0.25, show_default=True, type=float, metavar="M",
              help="Ground sampling distance: metres per pixel.")
@click.option("--format", "fmt", default="jpg", show_default=True,
              type=click.Choice(["jpg", "png"]), help="Tile image format.")
@click.option("--seed", default=0, show_default=True, type=int, help="Seed of the noise.")
@quiet_option("No summary, progress or warnings on stderr.")
@handle_errors
def render_ortho(inputs: tuple[str, ...], out_dir: str, gsd: float, fmt: str, seed: int,
                 quiet: bool) -> None:
    """Render the buildings of INPUT (CityGML, CityJSON, folders) into orthophoto-like tiles.

    Roofs are shaded by their normal under a fixed south-east sun over a neutral ground. In
    Japan the tiles are JIS X 0410 third-order mesh cells named by their code (e.g.
    52350302.jpg, EPSG:6668); elsewhere 1 km squares of the data's CRS (tile_EPSG<n>_E<km>_N<km>).

    \b
    Examples:
      cityweaver render-ortho data/samples -o tiles
      cityweaver render-ortho osaka.city.json -o tiles --gsd 0.5 --format png
    """
    s = run_render(list(inputs), out_dir, gsd=gsd, fmt=fmt, seed=seed, progress=not quiet)
    if not quiet:
        mpx = s.pixels / 1e6
        click.echo(f"render-ortho: {len(s.tiles)} tiles ({mpx:.1f} Mpx at {gsd} m) from "
                   f"{s.buildings} buildings, {s.triangles} roof triangles; "
                   f"{s.no_geometry} buildings without geometry; {len(s.failed)} unreadable "
                   f"files; {s.seconds:.1f} s", err=True)
    if s.failed:
        raise SystemExit(EXIT_INVALID)
