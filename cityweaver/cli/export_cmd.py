"""``cityweaver export``: footprints to GeoPackage / GeoJSON, meshes to glTF binary / OBJ."""

from __future__ import annotations

from pathlib import Path

import click

from cityweaver import log
from cityweaver.cli.common import handle_errors, quiet_option
from cityweaver.errors import InputError
from cityweaver.export.common import metric_features
from cityweaver.export.footprints import write_footprints
from cityweaver.export.meshes import mesh_set, write_glb, write_obj
from cityweaver.geo.crs import parse_epsg_option
from cityweaver.io.atomic import refuse_input_as_output
from cityweaver.io.inputs import open_buildings

FORMATS = ("gpkg", "geojson", "glb", "obj")
SUFFIXES = {".gpkg": "gpkg", ".geojson": "geojson", ".json": "geojson", ".glb": "glb",
            ".obj": "obj"}


def _format_of(fmt: str | None, output: str | None) -> str:
    if fmt:
        return fmt
    suffix = Path(output).suffix.lower() if output and output != "-" else ""
    if suffix not in SUFFIXES:
        raise click.UsageError("give --format (gpkg, geojson, glb, obj): it cannot be told "
                               f"from the output name {output or 'stdout'!r}")
    return SUFFIXES[suffix]


@click.command("export")
@click.argument("inputs", nargs=-1, required=True)
@click.option("-f", "--format", "fmt", type=click.Choice(FORMATS), default=None,
              help="gpkg / geojson: footprints with attributes (GDAL via pyogrio); glb: glTF "
                   "binary meshes (trimesh); obj: Wavefront OBJ meshes. Default: from the "
                   "-o suffix.")
@click.option("-o", "--output", default=None,
              help="Output file (default: stdout; then --format is needed).")
@click.option("--crs", "crs", default=None, metavar="EPSG:N",
              help="gpkg / geojson: reproject the footprints to this CRS (EPSG:4326 writes "
                   "RFC 7946 GeoJSON). Default: the input's horizontal CRS.")
@click.option("--lod", default=None, metavar="LOD",
              help="glb / obj: the LoD to export, as written in the file (2.0 = generated, 2, "
                   "1). Default: each object's highest, a generated 2.0 before an imported 2.")
@quiet_option("No summary or warnings on stderr.")
@handle_errors
def export(inputs: tuple[str, ...], fmt: str | None, output: str | None, crs: str | None,
           lod: str | None, quiet: bool) -> None:
    """Export the buildings of INPUT (CityJSON, CityJSONSeq, CityGML, -) for GIS tools.

    gpkg / geojson: one 2D footprint (MultiPolygon) per building with its attributes
    (id, lod, height, ground_z, roof_type, every cw_* and input attribute), in the input's
    CRS from metadata.referenceSystem (its horizontal part: EPSG:10167 is written as
    EPSG:6674). glb: one mesh per building coloured by surface type, y-up, relative to an
    origin stored in the scene's extras with the CRS. obj: real coordinates, one object per
    building, a group per surface type.

    \b
    Examples:
      cityweaver export gen.city.json -o gen.gpkg              # open in QGIS
      cityweaver export gen.city.json --format geojson --crs EPSG:4326 > gen.geojson
      cityweaver export gen.city.json -o gen.glb               # Blender, three.js, 3D viewers
      cityweaver export gen.city.json -o gen.obj --lod 2.0    # only the generated solids

    Exit codes: 0 written, 2 bad usage or unreadable input (nothing written).
    """
    fmt = _format_of(fmt, output)
    if crs is not None and fmt not in ("gpkg", "geojson"):
        raise click.UsageError("--crs is for --format gpkg and geojson")
    if lod is not None and fmt not in ("glb", "obj"):
        raise click.UsageError("--lod is for --format glb and obj")
    dst = parse_epsg_option(crs) if crs is not None else None
    refuse_input_as_output(inputs, [output])
    stream = open_buildings(list(inputs))
    if fmt in ("gpkg", "geojson"):
        table = write_footprints(metric_features(stream, inputs[0]), lambda: stream.epsg,
                                 output, fmt, crs=dst)
        written, skipped, what = len(table.rows), table.skipped, "footprints"
    else:
        meshes = mesh_set(metric_features(stream, inputs[0]), lod)
        if not meshes.meshes:
            raise InputError("no building has LoD1/LoD2 surfaces to export", inputs[0])
        (write_glb if fmt == "glb" else write_obj)(meshes, stream.epsg, output)
        written, skipped, what = len(meshes.meshes), meshes.skipped, "meshes"
    for line in skipped[:5]:
        log.warn(f"not exported: {line}")
    if not quiet:
        more = f", {len(skipped)} buildings without one" if skipped else ""
        click.echo(f"export: {written} building {what} -> {output or 'stdout'} ({fmt}){more}",
                   err=True)
