"""CityJSON geometry boundaries flattened into numpy arrays of rings and polygons.

CityJSON nests boundaries as lists (MultiSurface: surface → ring → vertex; Solid: shell →
surface → ring → vertex; MultiSolid/CompositeSolid: one level more). Walking those nested Python
lists is the only per-surface Python loop; everything after works on the flat arrays built here:

- ``ring_verts``: all ring vertex indices concatenated, ``ring_start``/``ring_len`` per ring,
- ``ring_poly``: the polygon (surface) each ring belongs to (ring 0 of a polygon = exterior),
- per polygon: ``poly_solid``, ``poly_shell``, ``poly_face`` (its index in its shell or in the
  MultiSurface, as val3dity reports it), ``poly_sem`` (index into ``semantics.surfaces``, -1 if
  none) and ``poly_type`` (SURFACE_* code from the semantics, -1 if none).

The ``SURFACE_*`` codes defined here are the only surface-type codes of the package: meshes,
shells, tokens (their face groups) and evaluation all use them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import chain
from typing import Any

import numpy as np

SURFACE_GROUND, SURFACE_WALL, SURFACE_ROOF, SURFACE_OTHER = 0, 1, 2, 3
SURFACE_NAMES = {SURFACE_GROUND: "ground", SURFACE_WALL: "wall", SURFACE_ROOF: "roof",
                 SURFACE_OTHER: "other"}
SEMANTIC_CODES = {"GroundSurface": SURFACE_GROUND, "WallSurface": SURFACE_WALL,
                  "RoofSurface": SURFACE_ROOF}
SEMANTIC_NAMES = {code: name for name, code in SEMANTIC_CODES.items()}  # what a Shell writes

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
    """Accumulates rings and polygons while the nested boundaries are walked.

    Surfaces are added a list at a time (a MultiSurface, or one shell), with list
    comprehensions and list repetition instead of a method call per surface; numpy arrays are
    made once for all geometries, in :meth:`arrays`.
    """

    def __init__(self) -> None:
        self.verts: list[int] = []
        self.ring_len: list[int] = []
        self.nrings: list[int] = []     # rings of each polygon (ring_poly is made from it)
        self.solid: list[int] = []
        self.shell: list[int] = []
        self.face: list[int] = []
        self.sem: list[int] = []
        self.stype: list[int] = []
        self.geom: list[int] = []
        self.n_local = 0                # polygons of the current geometry so far
        self.bounds: list[tuple[int, int, int]] = [(0, 0, 0)]  # (verts, rings, polys) ends

    def add_surfaces(self, surfaces: list, solid: int, shell: int, values: Any,
                     types: list[int], geom: int) -> None:
        """Surfaces ``0..k-1`` of one shell / MultiSurface; ``values`` their semantic indices
        (a list; anything else = none)."""
        k = len(surfaces)
        self.n_local += k
        self.nrings += map(len, surfaces)
        rings = list(chain.from_iterable(surfaces))  # C-level walks, no Python loop per ring
        self.ring_len += map(len, rings)
        self.verts += chain.from_iterable(rings)
        vals = values[:k] if isinstance(values, list) else []
        sem = [v if isinstance(v, int) else -1 for v in vals] + [-1] * (k - len(vals))
        nt = len(types)
        self.sem += sem
        self.stype += [types[v] if 0 <= v < nt else -1 for v in sem]
        self.solid += [solid] * k
        self.shell += [shell] * k
        self.face += range(k)
        self.geom += [geom] * k

    def end_geometry(self) -> None:
        self.bounds.append((len(self.verts), len(self.ring_len), len(self.face)))
        self.n_local = 0

    def arrays(self) -> dict[str, np.ndarray]:
        def i64(x):
            return np.asarray(x, dtype=np.int64)
        nr = i64(self.nrings)
        b = np.asarray(self.bounds)
        # polygon of each ring, counted within its geometry
        poly_first = np.repeat(b[:-1, 2], np.diff(b[:, 2])) if len(b) > 1 else nr[:0]
        local = np.arange(len(nr)) - poly_first[:len(nr)]
        ring_poly = np.repeat(local, nr)
        return {"ring_verts": i64(self.verts), "ring_len": i64(self.ring_len),
                "ring_poly": ring_poly, "poly_solid": i64(self.solid),
                "poly_shell": i64(self.shell), "poly_face": i64(self.face),
                "poly_sem": i64(self.sem), "poly_type": np.asarray(self.stype, dtype=np.int8),
                "poly_geom": i64(self.geom)}

    def build(self) -> SurfaceSet:
        """All geometries as one SurfaceSet (ring_poly counted over all of them)."""
        a = self.arrays()
        b = np.asarray(self.bounds)
        a["ring_poly"] = a["ring_poly"] + np.repeat(b[:-1, 2], np.diff(b[:, 1]))
        return SurfaceSet(**a)

    def build_each(self) -> list[SurfaceSet]:
        """One SurfaceSet per geometry (views of shared arrays; poly_geom 0 in each)."""
        a = self.arrays()
        zeros = np.zeros(len(self.face), np.int64)
        out = []
        for (v0, r0, p0), (v1, r1, p1) in zip(self.bounds[:-1], self.bounds[1:], strict=True):
            out.append(SurfaceSet(a["ring_verts"][v0:v1], a["ring_len"][r0:r1],
                                  a["ring_poly"][r0:r1], a["poly_solid"][p0:p1],
                                  a["poly_shell"][p0:p1], a["poly_face"][p0:p1],
                                  a["poly_sem"][p0:p1], a["poly_type"][p0:p1], zeros[p0:p1]))
        return out


def _semantic_types(geometry: dict[str, Any]) -> list[int]:
    surfaces = (geometry.get("semantics") or {}).get("surfaces") or []
    return [SEMANTIC_CODES.get(str(s.get("type")), SURFACE_OTHER) if isinstance(s, dict)
            else SURFACE_OTHER for s in surfaces]


def _sub(values: Any, i: int) -> Any:
    """``values[i]`` where it exists, else None (semantics absent at that level)."""
    return values[i] if isinstance(values, list) and i < len(values) else None


def _add_geometry(b: _Builder, geometry: dict[str, Any], geom: int) -> None:
    gtype = geometry.get("type")
    bnd = geometry.get("boundaries") or []
    types = _semantic_types(geometry)
    values = (geometry.get("semantics") or {}).get("values")
    if gtype in SURFACE_TYPES:
        b.add_surfaces(bnd, 0, 0, values, types, geom)
    elif gtype in SOLID_TYPES:
        for sh, shell in enumerate(bnd):
            b.add_surfaces(shell, 0, sh, _sub(values, sh), types, geom)
    elif gtype in MULTISOLID_TYPES:
        for so, solid in enumerate(bnd):
            for sh, shell in enumerate(solid):
                b.add_surfaces(shell, so, sh, _sub(_sub(values, so), sh), types, geom)


def flatten_geometries(geometries: list[dict[str, Any]]) -> SurfaceSet:
    """Flatten surface/solid geometries (others are skipped); ``poly_geom`` = list position."""
    b = _Builder()
    for gi, g in enumerate(geometries):
        _add_geometry(b, g, gi)
        b.end_geometry()
    return b.build()


def flatten_each(geometries: list[dict[str, Any]]) -> list[SurfaceSet]:
    """:func:`flatten_geometry` of every geometry, with one set of numpy conversions for all
    (the validator flattens every geometry of a batch: per geometry they cost more than the
    walk)."""
    b = _Builder()
    for g in geometries:
        _add_geometry(b, g, 0)
        b.end_geometry()
    return b.build_each()


def flatten_geometry(geometry: dict[str, Any]) -> SurfaceSet:
    """Flatten one MultiSurface / CompositeSurface / Solid / MultiSolid / CompositeSolid."""
    return flatten_geometries([geometry])
