"""The LoD1 prism: a footprint extruded between two heights, the one definition of it.

The ``lod1`` generation method, the procedural roofs' walls and flat fallback, the model's
floor and the LoD1 reference of the evaluation all build on :func:`prism` (and
:func:`add_walls`), so a LoD1 box is the same solid wherever it comes from.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from shapely.geometry import Polygon
from shapely.geometry.polygon import orient

from cityweaver.geometry.shell import Shell, solid_geometry
from cityweaver.geometry.surfaces import SURFACE_GROUND, SURFACE_ROOF, SURFACE_WALL
from cityweaver.io.features import Feature


def ring_coords(coords: Any) -> np.ndarray:
    """Ring coordinates as (k, 2) without the closing repeat."""
    a = np.asarray(coords, dtype=np.float64)[:, :2]
    return a[:-1] if len(a) > 1 and np.allclose(a[0], a[-1]) else a


def add_walls(shell: Shell, bottom: list[int], top: list[list[int]]) -> None:
    """Wall polygons between a bottom ring and, per edge, the top vertices from a to b.

    ``top[k]`` lists the vertex ids along the top of edge k, from its start to its end
    (two for a plain quad, more where a gable or T-junction rises above the edge).
    """
    n = len(bottom)
    for k in range(n):
        a, b = bottom[k], bottom[(k + 1) % n]
        shell.add([[a, b, *reversed(top[k])]], SURFACE_WALL)


def prism(footprint: Polygon, ground_z: float, top_z: float) -> Shell:
    """LoD1 block of an oriented footprint (exterior counter-clockwise, holes clockwise):
    floor, flat roof and walls, holes included."""
    rings = [ring_coords(footprint.exterior.coords)]
    rings += [ring_coords(r.coords) for r in footprint.interiors]
    verts: list[np.ndarray] = []
    ids_lo: list[list[int]] = []
    ids_hi: list[list[int]] = []
    base = 0
    for r in rings:
        n = len(r)
        verts += [np.c_[r, np.full(n, ground_z)], np.c_[r, np.full(n, top_z)]]
        ids_lo.append(list(range(base, base + n)))
        ids_hi.append(list(range(base + n, base + 2 * n)))
        base += 2 * n
    shell = Shell(np.vstack(verts))
    shell.add([list(reversed(ids_lo[0]))] + [list(reversed(r)) for r in ids_lo[1:]],
              SURFACE_GROUND)
    shell.add(ids_hi, SURFACE_ROOF)
    for lo, hi in zip(ids_lo, ids_hi, strict=True):
        n = len(lo)
        add_walls(shell, lo, [[hi[k], hi[(k + 1) % n]] for k in range(n)])
    return shell


def floor(footprint: Polygon, ground_z: float) -> Shell:
    """The footprint as one downward-facing ground polygon (with its holes): the prism's."""
    box = prism(footprint, ground_z, ground_z + 1.0)
    ground = box.types.index(SURFACE_GROUND)
    used = sorted({i for r in box.polygons[ground] for i in r})
    remap = {o: k for k, o in enumerate(used)}
    return Shell(box.vertices[used], [[[remap[i] for i in r] for r in box.polygons[ground]]],
                 [SURFACE_GROUND])


def polygons_of(geom: Any) -> list[Polygon]:
    """The polygons of a shapely geometry (footprints can come out as collections)."""
    if geom is None or geom.is_empty:
        return []
    if geom.geom_type == "Polygon":
        return [geom]
    return [p for g in getattr(geom, "geoms", []) for p in polygons_of(g)]


def prism_feature(feature_id: str, footprint: Any, z0: float, z1: float) -> Feature:
    """A LoD1 building: the footprint extruded from ``z0`` to ``z1``, with semantics.

    A multi-part footprint becomes a CompositeSolid of one prism per part (the evaluation's
    LoD1 reference: footprint plus maximum height, nothing else).
    """
    parts = [orient(p, 1.0) for p in polygons_of(footprint) if p.area > 0]
    if not parts:
        raise ValueError(f"{feature_id}: empty footprint")
    solids, verts, base = [], [], 0
    for p in parts:
        shell = prism(p, z0, z1)
        solids.append(solid_geometry(shell, offset=base, lod="1"))
        verts.append(shell.vertices)
        base += len(shell.vertices)
    geom = solids[0]
    if len(solids) > 1:
        geom = {"type": "CompositeSolid", "lod": "1",
                "boundaries": [s["boundaries"] for s in solids],
                "semantics": {"surfaces": solids[0]["semantics"]["surfaces"],
                              "values": [s["semantics"]["values"] for s in solids]}}
    obj = {"type": "Building", "attributes": {"cw_method": "lod1"}, "geometry": [geom]}
    return Feature(feature_id, {feature_id: obj}, np.concatenate(verts))


__all__ = ["add_walls", "floor", "polygons_of", "prism", "prism_feature", "ring_coords"]
