"""One entry point for "read buildings from whatever the user gave us".

Every command that reads buildings (validate, dataset, generate, evaluate, render-ortho) calls
:func:`open_buildings`, so CityGML files/folders/zips, CityJSON documents, CityJSONSeq files and
stdin are accepted alike everywhere.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from cityweaver.errors import InputError
from cityweaver.io.cityjson.reader import CityJSONStream, is_cityjson_path
from cityweaver.io.features import ChainStream


def open_buildings(inputs: Sequence[str | Path], **citygml_options: Any) -> ChainStream:
    """A FeatureStream over every building in ``inputs`` (CityGML, CityJSON, CityJSONSeq, ``-``).

    ``citygml_options`` (lod, crs, crs_override, ...) go to the CityGML reader.
    """
    if not inputs:
        raise InputError("no input given")
    streams: list[Any] = []
    gml: list[str] = []
    for p in map(str, inputs):
        if is_cityjson_path(p):
            if p != "-" and not Path(p).exists():
                raise InputError("no such file", p)
            streams.append(CityJSONStream(p))
        else:
            gml.append(p)
    if gml:
        # by name, so that lxml and the CityGML reader load only where there is CityGML
        citygml = importlib.import_module("cityweaver.io.citygml")
        streams.insert(0, citygml.read_citygml(gml, **citygml_options))
    return ChainStream(streams)


__all__ = ["open_buildings"]
