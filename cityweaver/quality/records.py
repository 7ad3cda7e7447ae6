"""What a geometry check finds: val3dity's codes, the per-geometry record, the batch.

Codes, names and meaning follow val3dity (https://val3dity.readthedocs.io, "Errors"), at its
default tolerances (:data:`PLANARITY_D2P_TOL`, :data:`PLANARITY_N_TOL`, snap 0.001).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from cityweaver.geometry.surfaces import MULTISOLID_TYPES, SOLID_TYPES, SurfaceSet

PLANARITY_D2P_TOL = 0.01
PLANARITY_N_TOL = 20.0

DESCRIPTIONS = {
    101: "TOO_FEW_POINTS", 102: "CONSECUTIVE_POINTS_SAME", 103: "RING_NOT_CLOSED",
    104: "RING_SELF_INTERSECTION", 201: "INTERSECTION_RINGS", 202: "DUPLICATED_RINGS",
    203: "NON_PLANAR_POLYGON_DISTANCE_PLANE", 204: "NON_PLANAR_POLYGON_NORMALS_DEVIATION",
    205: "POLYGON_INTERIOR_DISCONNECTED", 206: "INNER_RING_OUTSIDE", 207: "INNER_RINGS_NESTED",
    208: "ORIENTATION_RINGS_SAME", 301: "TOO_FEW_POLYGONS", 302: "SHELL_NOT_CLOSED",
    303: "NON_MANIFOLD_CASE", 305: "MULTIPLE_CONNECTED_COMPONENTS",
    306: "SHELL_SELF_INTERSECTION", 307: "POLYGON_WRONGLY_ORIENTED",
    401: "INTERSECTION_SHELLS", 402: "DUPLICATED_SHELLS", 403: "INNER_SHELL_OUTSIDE",
    404: "SOLID_INTERIOR_DISCONNECTED", 405: "WRONG_ORIENTATION_SHELL",
    501: "INTERSECTION_SOLIDS", 502: "DUPLICATED_SOLIDS", 503: "DISCONNECTED_SOLIDS",
    601: "BUILDINGPARTS_OVERLAP", 902: "EMPTY_PRIMITIVE",
}
IMPLEMENTED = [101, 102, 104, 201, 202, 203, 204, 205, 206, 207, 208, 301, 302, 303, 305, 306,
               307, 405, 902]
BUILDING_CODES = [601]  # checked per building, over its geometries (quality.overlap)
NOT_IMPLEMENTED = [103, 401, 402, 403, 404, 501, 502, 503]


@dataclass
class GeometryCheck:
    """Errors of one geometry plus per-polygon measurements reused by the LoD2 checks."""

    errors: list[dict[str, Any]] = field(default_factory=list)
    surfaces: SurfaceSet = field(default_factory=SurfaceSet)
    normals: np.ndarray | None = None     # (P, 3) fitted unit normal per polygon
    poly_ok: np.ndarray | None = None     # (P,) no 1xx/2xx error
    mesh_parts: dict[str, Any] | None = None  # snapped vertices, triangles: reused for BMQI
    poly_errors: list[tuple[int, int]] = field(default_factory=list)  # (error index, polygon)

    def add(self, code: int, where: str, info: str = "", surface: Any = None,
            value: float | None = None) -> None:
        e = {"code": code, "description": DESCRIPTIONS[code], "id": where, "info": info}
        if surface is not None:
            e["surface"] = surface
        if value is not None:
            e["value"] = round(float(value), 6)
        self.errors.append(e)

    def add_at(self, p: int, code: int, where: str, info: str = "", surface: Any = None,
               value: float | None = None) -> None:
        """:meth:`add` for an error of polygon ``p`` (remembered, see :func:`_reuse`)."""
        self.add(code, where, info, surface, value)
        self.poly_errors.append((len(self.errors) - 1, p))


def surface_path(ss: SurfaceSet, p: int, gtype: str) -> tuple[str, list[int]]:
    if gtype in MULTISOLID_TYPES:
        path = [int(ss.poly_solid[p]), int(ss.poly_shell[p]), int(ss.poly_face[p])]
        return f"solid={path[0]}|shell={path[1]}|face={path[2]}", path
    if gtype in SOLID_TYPES:
        path = [int(ss.poly_shell[p]), int(ss.poly_face[p])]
        return f"shell={path[0]}|face={path[1]}", path
    return f"face={int(ss.poly_face[p])}", [int(ss.poly_face[p])]


@dataclass
class CheckBatch:
    """The polygons of several geometries as one SurfaceSet over one snapped point array.

    Every geometry has its own snapped points (geometries never share a point index), so the
    per-ring and per-polygon checks run once for the whole batch and give, polygon by polygon,
    what they give geometry by geometry. Errors are routed back to each geometry's
    :class:`GeometryCheck` in the order they are found, which is the single-geometry order.
    """

    ss: SurfaceSet                # ring_verts index ``pts`` (snapped); poly_geom = batch geometry
    pts: np.ndarray               # snapped points of all geometries, geometry by geometry
    outs: list[GeometryCheck]
    gtypes: list[str]
    poly_start: np.ndarray        # (G + 1,) first polygon of each batch geometry
    vert_start: np.ndarray        # (G + 1,) first snapped point of each batch geometry
    normals: np.ndarray | None = None
    xy: np.ndarray | None = None  # in-plane coordinates of every ring point, once computed
    mesh_parts: dict[str, Any] | None = None  # faces, face → polygon, cleaned rings (batch)

    @cached_property
    def ring_start(self) -> np.ndarray:
        return self.ss.ring_start

    @cached_property
    def _poly_geom(self) -> list[int]:
        return np.repeat(np.arange(len(self.poly_start) - 1), np.diff(self.poly_start)).tolist()

    def geom_of(self, p: int) -> int:
        return self._poly_geom[p]

    def add_at(self, p: int, code: int, info: str, value: float | None = None) -> None:
        g = self.geom_of(p)
        where, path = surface_path(self.ss, p, self.gtypes[g])
        self.outs[g].add_at(p - int(self.poly_start[g]), code, where, info, path, value)
