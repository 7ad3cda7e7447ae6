"""``cityweaver tiles-to-xyz``: cut georeferenced tiles into a ``{z}/{x}/{y}`` web-map pyramid."""

from __future__ import annotations

import time
from pathlib import Path

import click

from cityweaver.cli.common import handle_errors, quiet_option
from cityweaver.imagery.tiles import TileIndex
from cityweaver.imagery.xyz import tile_span, write_pyramid


@click.command("tiles-to-xyz")
@click.argument("tiles_dir", type=click.Path())
@click.option("-o", "--output", "out_dir", required=True, metavar="XYZ_DIR",
              help="Folder to write {z}/{x}/{y}.png into (must not exist, or be empty).")
@click.option("--zoom", type=click.IntRange(0, 30), default=None,
              help="Finest zoom level (default: the lowest whose pixels are no larger than "
                   "the source's).")
@click.option("--min-zoom", type=click.IntRange(0, 30), default=None,
              help="Also write the coarser levels down to this one, each from its 2 x 2 "
                   "children (default: --zoom only).")
@click.option("--format", "fmt", default="png", show_default=True,
              type=click.Choice(["png", "jpg"]),
              help="png: RGBA, transparent where the source has no pixel; jpg: RGB, black "
                   "there.")
@click.option("--bbox", default=None, metavar="W,S,E,N",
              help="Only the tiles meeting this box (longitude, latitude in degrees).")
@click.option("--crs", "crs", default=None, metavar="EPSG:N",
              help="CRS of world-file tiles that have no .prj.")
@quiet_option("No summary on stderr.")
@handle_errors
def tiles_to_xyz(tiles_dir: str, out_dir: str, zoom: int | None, min_zoom: int | None,
                 fmt: str, bbox: str | None, crs: str | None, quiet: bool) -> None:
    """Cut the tiles of TILES_DIR (world files, GeoTIFF, mesh-code names) into an XYZ
    web-map pyramid in Web Mercator (EPSG:3857), as GSI and PLATEAU serve orthophotos.

    Each tile pixel is sampled bilinearly from the source at its centre, reprojected with
    pyproj; the result is what `--images` reads back as an XYZ folder.

    \b
    Examples:
      cityweaver tiles-to-xyz data/samples/tiles -o xyz
      cityweaver tiles-to-xyz tiles -o xyz --zoom 19 --min-zoom 15 --format jpg
      cityweaver tiles-to-xyz tiles -o xyz --bbox 135.40,34.65,135.41,34.66
      cityweaver generate data/samples/osaka_51357382.city.json --images xyz -o out.city.json
    """
    t0 = time.perf_counter()
    box = _bbox(bbox) if bbox else None
    index = TileIndex(Path(tiles_dir), crs=crs)
    s = write_pyramid(index, out_dir, zoom=zoom, min_zoom=min_zoom, fmt=fmt, bbox=box)
    if not quiet:
        levels = ", ".join(f"z{z} {n}" for z, n in sorted(s.tiles.items(), reverse=True))
        px = tile_span(s.zoom) / 256
        click.echo(f"tiles-to-xyz: {sum(s.tiles.values())} tiles ({levels}; {px:.3f} m "
                   f"Web Mercator pixels at z{s.zoom}) from {len(index)} source tiles in "
                   f"{time.perf_counter() - t0:.1f} s -> {out_dir}", err=True)


def _bbox(text: str) -> tuple[float, float, float, float]:
    try:
        w, s, e, n = (float(v) for v in text.split(","))
    except ValueError:
        raise click.BadParameter(f"{text!r}: expected W,S,E,N in degrees",
                                 param_hint="--bbox") from None
    if not (w < e and s < n):
        raise click.BadParameter(f"{text!r}: W must be below E and S below N",
                                 param_hint="--bbox")
    return w, s, e, n
