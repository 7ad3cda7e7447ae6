"""The extent of a unit's real coordinates, for the merged document's header.

A CityJSONSeq shard has no ``geographicalExtent`` in its header, and one computed from the
shard's rounded vertices would differ in the last digits from the one a single-process
document writer computes from the real coordinates; so each unit notes its own as it writes,
in its record, and ``merge`` writes the min / max of those.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np

from cityweaver.io.features import Feature


class Extent:
    """A feature stream passed through unchanged, noting the min / max of its real vertex
    coordinates as the document writer does: a shard (CityJSONSeq) has no extent in its
    header, so the record keeps it and ``merge`` writes the extent a single run writes."""

    def __init__(self, stream: Any) -> None:
        self._stream = stream
        self.lo = np.full(3, np.inf)
        self.hi = np.full(3, -np.inf)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._stream, name)

    def __iter__(self) -> Iterator[Feature]:
        for feature in self._stream:
            self.add(feature)
            yield feature

    def add(self, feature: Feature) -> None:
        verts = np.asarray(feature.vertices, dtype=np.float64).reshape(-1, 3)
        if len(verts):
            self.lo = np.minimum(self.lo, verts.min(axis=0))
            self.hi = np.maximum(self.hi, verts.max(axis=0))

    def value(self) -> list[float] | None:
        """[xmin, ymin, zmin, xmax, ymax, zmax], or None for a unit without vertices."""
        if not np.all(np.isfinite(self.lo)):
            return None
        return [*map(float, self.lo), *map(float, self.hi)]


__all__ = ["Extent"]
