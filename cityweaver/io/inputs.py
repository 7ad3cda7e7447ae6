"""One entry point for "read buildings from whatever the user gave us".

Every command that reads buildings (validate, dataset, generate, evaluate, render-ortho) calls
:func:`open_buildings`, so CityGML files/folders/zips, CityJSON documents, CityJSONSeq files and
stdin are accepted alike everywhere.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from cityweaver.io.features import Feature
from cityweaver.io.cityjson.reader import CityJSONStream, is_cityjson_path
from cityweaver.errors import InputError


class ChainStream:
    """Features of several streams in turn; the CRS is the first stream's.

    A later stream in another CRS is an error rather than silently mixed coordinates.
    """

    def __init__(self, streams: Sequence[Any]):
        self.streams = list(streams)
        self.epsg: int | None = None
        self.metadata: dict[str, Any] = {}
        self.stats: dict[str, Any] = {}

    def __iter__(self) -> Iterator[Feature]:
        for stream in self.streams:
            for i, feature in enumerate(stream):
                if i == 0:
                    self._adopt(stream)
                yield feature
            self._merge_stats(stream)

    def _adopt(self, stream: Any) -> None:
        if self.epsg is None:
            self.epsg = stream.epsg
            self.metadata = dict(stream.metadata)
        elif stream.epsg is not None and stream.epsg != self.epsg:
            raise InputError(f"CRS EPSG:{stream.epsg} differs from the first input's "
                             f"EPSG:{self.epsg}; convert the inputs separately",
                             getattr(stream, "path", None))

    def _merge_stats(self, stream: Any) -> None:
        for k, v in getattr(stream, "stats", {}).items():
            if isinstance(v, (int, float)):
                self.stats[k] = self.stats.get(k, 0) + v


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
        from cityweaver.io.citygml import read_citygml

        streams.insert(0, read_citygml(gml, **citygml_options))
    return ChainStream(streams)
