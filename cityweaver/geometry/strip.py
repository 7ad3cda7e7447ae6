"""A ground-truth building as a user without its LoD2 holds it: what held-out measurements and
the roof dataset give the generator.

``height="attribute"`` (the realistic input, the default): every LoD2+ geometry is dropped;
LoD0 and LoD1 geometries and every attribute are kept, so a PLATEAU building keeps its LoD1
solid and its ``measuredHeight`` (which is often not the top of its LoD2 roof); an object left
with no geometry gets a LoD0 footprint made from its LoD2 solid, at the solid's lowest z; a
missing or unusable ``measuredHeight`` becomes the LoD2 height span.

``height="span"`` (the protocol of the first experiments): only that LoD0 footprint is kept
and ``measuredHeight`` is always the LoD2 height span, so the height input is the true top.

Installations and other non-building children are dropped; the Building / BuildingPart
hierarchy is kept.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from shapely.geometry.polygon import orient

from cityweaver.geometry.extrude import polygons_of, ring_coords
from cityweaver.geometry.footprint import footprint
from cityweaver.geometry.mesh import mesh_from_geometry, pick_geometry
from cityweaver.geometry.targets import BUILDING_TYPES
from cityweaver.io.features import Feature

HEIGHT_MODES = ("attribute", "span")


def strip_lod2(feature: Feature, height: str = "attribute") -> Feature | None:
    """The feature without LoD2 (see the module docstring); None when no object has LoD2 or
    the top-level object is not a Building."""
    if height not in HEIGHT_MODES:
        raise ValueError(f"height must be one of {HEIGHT_MODES}, not {height!r}")
    if feature.root.get("type") != "Building":  # e.g. 3DBAG's test-edited "BuildingZ"
        return None
    objects: dict[str, dict[str, Any]] = {}
    extra: list[np.ndarray] = []
    base = len(feature.vertices) if height == "attribute" else 0  # span: only new vertices
    any_lod2 = False
    for oid, obj in feature.city_objects.items():
        if obj.get("type") not in BUILDING_TYPES:
            continue
        new = {k: v for k, v in obj.items() if k not in ("geometry", "children", "parents")}
        attrs = new["attributes"] = dict(obj.get("attributes") or {})
        geoms = obj.get("geometry") or []
        keep = [g for g in geoms if str(g.get("lod", ""))[:1] in ("0", "1")] \
            if height == "attribute" else []
        gi = pick_geometry(obj, 2)
        mesh = mesh_from_geometry(geoms[gi], feature.vertices) if gi is not None else None
        if mesh is not None and len(mesh.faces):
            any_lod2 = True
            z = mesh.vertices[:, 2]
            if not keep:
                surfaces, v = _footprint_surface(footprint(mesh), float(z.min()),
                                                 base + sum(len(x) for x in extra))
                if surfaces:
                    extra += v
                    keep = [{"type": "MultiSurface", "lod": "0", "boundaries": surfaces}]
            if height == "span" or not _usable_height(attrs.get("measuredHeight")):
                attrs["measuredHeight"] = round(float(np.ptp(z)), 3)
        new["geometry"] = keep
        objects[oid] = new
    if not any_lod2:
        return None
    for oid, obj in feature.city_objects.items():
        if oid in objects:
            kids = [c for c in obj.get("children") or [] if c in objects]
            if kids:
                objects[oid]["children"] = kids
            parents = [p for p in obj.get("parents") or [] if p in objects]
            if parents:
                objects[oid]["parents"] = parents
    if height == "span":
        verts = np.concatenate(extra)
    else:
        verts = np.concatenate([feature.vertices, *extra]) if extra else feature.vertices
    return Feature(feature.id, objects, verts)


def _usable_height(value: Any) -> bool:
    return (isinstance(value, int | float) and not isinstance(value, bool)
            and math.isfinite(value) and value > 0)


def _footprint_surface(fp: Any, z: float, base: int) -> tuple[list, list[np.ndarray]]:
    """MultiSurface boundaries of a footprint at height z (one surface per polygon)."""
    surfaces, verts, n = [], [], base
    for poly in polygons_of(fp):
        poly = orient(poly, 1.0)
        rings = []
        for ring in [poly.exterior, *poly.interiors]:
            xy = ring_coords(ring.coords)
            verts.append(np.c_[xy, np.full(len(xy), z)])
            rings.append(list(range(n, n + len(xy))))
            n += len(xy)
        surfaces.append(rings)
    return surfaces, verts


__all__ = ["HEIGHT_MODES", "strip_lod2"]
