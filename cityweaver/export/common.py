"""What both exports need: buildings in metres, and one order of LoDs."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from cityweaver.errors import InputError
from cityweaver.geo.crs import is_geographic
from cityweaver.geometry.mesh import lod_value
from cityweaver.io.features import Feature


def lod_order(lod: Any) -> tuple[float, int]:
    """Sort key of a geometry's ``lod`` as written: by value, and at equal value the longer
    text later, so a generated ``"2.0"`` comes after an imported ``"2"``."""
    text = str(lod)
    return lod_value(text), len(text)


def metric_features(stream: Any, name: str | None = None) -> Iterator[Feature]:
    """The stream's features, or an InputError (naming ``name``) once its CRS turns out to be
    geographic: footprints and meshes are built with millimetre tolerances."""
    for k, feature in enumerate(stream):
        if k == 0 and is_geographic(stream.epsg):
            raise InputError(f"EPSG:{stream.epsg} is geographic (degrees); export needs "
                             "metres: import with the default --crs auto", name)
        yield feature


__all__ = ["lod_order", "metric_features"]
