"""CityJSON geometry boundaries flattened into numpy arrays of rings and polygons.

CityJSON nests boundaries as lists (MultiSurface: surface → ring → vertex; Solid: shell →
surface → ring → vertex; MultiSolid/CompositeSolid: one level more). Walking those nested Python
lists is the only per-surface Python loop; everything after works on the flat arrays built here:

- ``ring_verts``: all ring vertex indices concatenated, ``ring_start``/``ring_len`` per ring,
- ``ring_poly``: the polygon (surface) each ring belongs to (ring 0 of a polygon = exterior),
- per polygon: ``poly_solid``, ``poly_shell``, ``poly_face`` (its index in its shell or in the
  MultiSurface, as val3dity reports it), ``poly_sem`` (index into ``semantics.surfaces``, -1 if
  none) and ``poly_type`` (SURFACE_* code from the semantics, -1 if none).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

SURFACE_GROUND, SURFACE_WALL, SURFACE_ROOF, SURFACE_OTHER = 0, 1, 2, 3
SURFACE_NAMES = {SURFACE_GROUND: "ground", SURFACE_WALL: "wall", SURFACE_ROOF: "roof",
                 SURFACE_OTHER: "other"}
SEMANTIC_CODES = {"GroundSurface": SURFACE_GROUND, "WallSurface": SURFACE_WALL,
                  "RoofSurface": SURFACE_ROOF}

SURFACE_TYPES = ("MultiSurface", "CompositeSurface")
SOLID_TYPES = ("Solid",)
MULTISOLID_TYPES = ("MultiSolid", "CompositeSolid")
MESH_TYPES = SURFACE_TYPES + SOLID_TYPES + MULTISOLID_TYPES


@dataclass
class SurfaceSet:
    """The polygons of one or more geometries as flat arrays (see the module docstring)."""

    ring_verts: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    ring_len: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    ring_poly: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    poly_solid: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    poly_shell: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    poly_face: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    poly_sem: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    poly_type: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int8))
    poly_geom: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    @property
    def n_polys(self) -> int:
        return len(self.poly_face)

    @property
    def ring_start(self) -> np.ndarray:
        return np.concatenate([[0], np.cumsum(self.ring_len)[:-1]]).astype(np.int64) \
            if len(self.ring_len) else np.zeros(0, np.int64)


class _Builder:
    """Accumulates rings and polygons while the nested boundaries are walked."""

    def __init__(self) -> None:
        self.verts: list[int] = []
        self.ring_len: list[int] = []
        self.ring_poly: list[int] = []
        self.polys: list[tuple[int, int, int, int, int, int]] = []

    def add_surface(self, surface: list, solid: int, shell: int, face: int, sem: int,
                    stype: int, geom: int) -> None:
        pid = len(self.polys)
        self.polys.append((solid, shell, face, sem, stype, geom))
        for ring in surface:
            self.verts.extend(ring)
            self.ring_len.append(len(ring))
            self.ring_poly.append(pid)

    def build(self) -> SurfaceSet:
        p = np.asarray(self.polys, dtype=np.int64).reshape(-1, 6)
        return SurfaceSet(
            ring_verts=np.asarray(self.verts, dtype=np.int64),
            ring_len=np.asarray(self.ring_len, dtype=np.int64),
            ring_poly=np.asarray(self.ring_poly, dtype=np.int64),
            poly_solid=p[:, 0].copy(), poly_shell=p[:, 1].copy(), poly_face=p[:, 2].copy(),
            poly_sem=p[:, 3].copy(), poly_type=p[:, 4].astype(np.int8), poly_geom=p[:, 5].copy())


def _semantic_types(geometry: dict[str, Any]) -> list[int]:
    surfaces = (geometry.get("semantics") or {}).get("surfaces") or []
    return [SEMANTIC_CODES.get(s.get("type"), SURFACE_OTHER) if isinstance(s, dict)
            else SURFACE_OTHER for s in surfaces]


def _sem_index(values: Any, *path: int) -> int:
    """``values[path...]`` or -1 where semantics are absent / null at that place."""
    v = values
    for i in path:
        if not isinstance(v, list) or i >= len(v):
            return -1
        v = v[i]
    return v if isinstance(v, int) else -1


def _add_geometry(b: _Builder, geometry: dict[str, Any], geom: int) -> None:
    gtype = geometry.get("type")
    bnd = geometry.get("boundaries") or []
    types = _semantic_types(geometry)
    values = (geometry.get("semantics") or {}).get("values")

    def code(s: int) -> int:
        return types[s] if 0 <= s < len(types) else -1

    if gtype in SURFACE_TYPES:
        for f, surf in enumerate(bnd):
            s = _sem_index(values, f)
            b.add_surface(surf, 0, 0, f, s, code(s), geom)
    elif gtype in SOLID_TYPES:
        for sh, shell in enumerate(bnd):
            for f, surf in enumerate(shell):
                s = _sem_index(values, sh, f)
                b.add_surface(surf, 0, sh, f, s, code(s), geom)
    elif gtype in MULTISOLID_TYPES:
        for so, solid in enumerate(bnd):
            for sh, shell in enumerate(solid):
                for f, surf in enumerate(shell):
                    s = _sem_index(values, so, sh, f)
                    b.add_surface(surf, so, sh, f, s, code(s), geom)


def flatten_geometries(geometries: list[dict[str, Any]]) -> SurfaceSet:
    """Flatten surface/solid geometries (others are skipped); ``poly_geom`` = list position."""
    b = _Builder()
    for gi, g in enumerate(geometries):
        _add_geometry(b, g, gi)
    return b.build()


def flatten_geometry(geometry: dict[str, Any]) -> SurfaceSet:
    """Flatten one MultiSurface / CompositeSurface / Solid / MultiSolid / CompositeSolid."""
    return flatten_geometries([geometry])
