"""The in-memory shape every cityweaver command passes around.

A :class:`Feature` is one top-level CityObject (a Building) together with its children
(BuildingParts, BuildingInstallations), exactly as a CityJSONFeature holds them, except that
``vertices`` are real coordinates (float64, in the stream's CRS, metres for projected CRSs)
rather than quantised integers. Geometry boundaries index into ``vertices``. Keeping real
coordinates in memory means geometry code never needs to know about ``transform``; the writer
quantises once, at the end.

A *feature stream* is any iterable of Features that also tells the CRS (``epsg``) and carries
``metadata`` to merge into the output header. ``epsg`` may only be known once the first feature
has been produced (the CityGML reader learns it from the first srsName), so writers pull the first
feature before they write a header.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from cityweaver.errors import InputError


@dataclass
class Feature:
    """One building (the root CityObject ``id``) with its children, real-coordinate vertices."""

    id: str
    city_objects: dict[str, dict[str, Any]]
    vertices: np.ndarray  # (n, 3) float64

    @property
    def root(self) -> dict[str, Any]:
        return self.city_objects[self.id]

    def geometries(self) -> Iterator[tuple[str, dict[str, Any]]]:
        """Every (city object id, geometry) pair of the feature, root first."""
        for oid, obj in self.city_objects.items():
            for geom in obj.get("geometry", []) or []:
                yield oid, geom


class FeatureStream(Protocol):
    """An iterable of Features with the stream's CRS and header metadata."""

    epsg: int | None
    metadata: dict[str, Any]

    def __iter__(self) -> Iterator[Feature]: ...


@dataclass
class ListStream:
    """A FeatureStream over features already in memory (tests, small transforms)."""

    features: Iterable[Feature]
    epsg: int | None = None
    metadata: dict[str, Any] = field(default_factory=dict)

    def __iter__(self) -> Iterator[Feature]:
        return iter(self.features)


class ChainStream:
    """Features of several streams in turn; the CRS is the first stream's.

    A later stream in another CRS is an error rather than silently mixed coordinates.
    """

    def __init__(self, streams: Sequence[Any]):
        self.streams = list(streams)
        self.epsg: int | None = None
        self.metadata: dict[str, Any] = {}
        self.stats: dict[str, Any] = {}
        self._current: Any = None

    @property
    def current_source(self) -> str | None:
        """The input file the last feature came from (a CityGML stream's own document, a
        CityJSON stream's path): generation starts a new chunk where it changes."""
        s = self._current
        return getattr(s, "current_source", None) or getattr(s, "path", None)

    def __iter__(self) -> Iterator[Feature]:
        for stream in self.streams:
            self._current = stream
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
