"""What both exports need: buildings in metres."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from cityweaver.errors import InputError
from cityweaver.geo.crs import is_geographic
from cityweaver.io.features import Feature


def metric_features(stream: Any, name: str | None = None) -> Iterator[Feature]:
    """The stream's features, or an InputError (naming ``name``) once its CRS turns out to be
    geographic: footprints and meshes are built with millimetre tolerances."""
    for k, feature in enumerate(stream):
        if k == 0 and is_geographic(stream.epsg):
            raise InputError(f"EPSG:{stream.epsg} is geographic (degrees); export needs "
                             "metres: import with the default --crs auto", name)
        yield feature


__all__ = ["metric_features"]
