"""BMQI calibration: ground-truth LoD2 buildings score high, broken copies rank below them.

Used by ``tests/test_bmqi.py`` (a sample) and ``bench/bmqi_calibration.py`` (the whole corpus,
whose folders ``bench/corpus_sources.py`` names).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cityweaver.geometry import BuildingMesh, footprint, mesh_from_feature
from cityweaver.io.inputs import open_buildings
from cityweaver.quality import bmqi
from cityweaver.quality.breakage import BREAKAGES


def iter_meshes(files: list[Path], limit: int | None = None) -> Iterator[tuple[str, BuildingMesh]]:
    """(building id, LoD≥2 mesh) of every building of the files that has one."""
    n = 0
    for path in files:
        for feature in open_buildings([path]):
            mesh = mesh_from_feature(feature)
            if mesh is None or len(mesh.faces) == 0:
                continue
            yield feature.id, mesh
            n += 1
            if limit is not None and n >= limit:
                return


@dataclass
class Calibration:
    """Scores of originals and broken copies for one set of buildings."""

    original: list[float] = field(default_factory=list)
    broken: dict[str, list[float]] = field(default_factory=lambda: {k: [] for k in BREAKAGES})

    def add(self, mesh: BuildingMesh) -> None:
        fp = footprint(mesh)
        self.original.append(bmqi.score(mesh, fp).bmqi)
        for name, breaker in BREAKAGES.items():
            self.broken[name].append(bmqi.score(breaker(mesh, fp), fp).bmqi)

    def ranked_right(self) -> dict[str, float]:
        """Per breakage, the share of buildings whose broken copy scores strictly lower."""
        orig = np.asarray(self.original)
        return {k: float(np.mean(np.asarray(v) < orig)) if len(orig) else float("nan")
                for k, v in self.broken.items()}

    def pairs_ranked_right(self) -> float:
        orig = np.asarray(self.original)
        if not len(orig):
            return float("nan")
        return float(np.mean([np.asarray(v) < orig for v in self.broken.values()]))

    def summary(self) -> dict[str, float]:
        o = np.asarray(self.original)
        if not len(o):
            return {"n": 0}
        return {"n": len(o), "median": float(np.median(o)), "p10": float(np.percentile(o, 10)),
                "p90": float(np.percentile(o, 90)), "min": float(o.min()),
                "share_ge_0.95": float(np.mean(o >= 0.95)),
                **{f"median_{k}": float(np.median(v)) for k, v in self.broken.items()}}
