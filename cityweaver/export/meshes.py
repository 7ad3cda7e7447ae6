"""Building meshes to glTF binary (trimesh) and Wavefront OBJ.

Each building (with its BuildingParts) is one mesh of one geometry per object
(:func:`select_lod`: its highest LoD ≥ 1, a generated ``"2.0"`` before an imported ``"2"``;
or exactly the LoD asked), triangulated
(:func:`cityweaver.geometry.mesh.mesh_from_feature`), named by the building id, its faces
coloured by surface type (roof red, wall light grey, ground dark grey, other blue).

glTF is y-up in metres and holds 32-bit floats, so coordinates are written relative to an
origin (the data's bounding-box centre, rounded to the metre): glTF x = easting − ox,
y = height − oz, z = −(northing − oy). The origin, the CRS and that axis rule are in the
scene's ``extras`` (``cw_origin``, ``cw_crs``, ``cw_axes``); each mesh's ``extras`` holds the
building id and its scalar ``cw_*`` attributes.

OBJ is text in float64: it keeps the real coordinates (x = easting, y = northing, z =
height, the CityJSON axes), one ``o`` object per building, one ``g roof|wall|ground|other``
group per surface type.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cityweaver.export.common import lod_order
from cityweaver.geometry.mesh import BuildingMesh, lod_value, mesh_from_feature
from cityweaver.geometry.surfaces import (
    SURFACE_GROUND,
    SURFACE_NAMES,
    SURFACE_OTHER,
    SURFACE_ROOF,
    SURFACE_WALL,
)
from cityweaver.io.atomic import atomic_output
from cityweaver.io.features import Feature

COLOURS = {SURFACE_GROUND: (90, 90, 90, 255), SURFACE_WALL: (225, 225, 220, 255),
           SURFACE_ROOF: (200, 70, 55, 255), SURFACE_OTHER: (70, 110, 200, 255)}
PALETTE = np.array([COLOURS[k] for k in sorted(COLOURS)], np.uint8)  # indexed by code
AXES = "x = easting - ox, y = height - oz, z = -(northing - oy)  (glTF: y up, metres)"


@dataclass
class MeshSet:
    """The buildings' meshes (real coordinates) in input order, and those without one."""

    ids: list[str] = field(default_factory=list)
    meshes: list[BuildingMesh] = field(default_factory=list)
    attributes: list[dict[str, Any]] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)

    def origin(self) -> np.ndarray:
        """The bounding-box centre of every vertex, rounded to the metre."""
        if not self.meshes:
            return np.zeros(3)
        lo = np.min([m.vertices.min(axis=0) for m in self.meshes], axis=0)
        hi = np.max([m.vertices.max(axis=0) for m in self.meshes], axis=0)
        return np.round((lo + hi) / 2)


def select_lod(feature: Feature, lod: str | None = None) -> Feature:
    """A copy of ``feature`` whose objects keep one surface geometry each: the one of LoD
    ``lod`` (as written, e.g. ``"2.0"``), else the highest, ``"2.0"`` beating ``"2"``."""
    objects = {}
    for oid, obj in feature.city_objects.items():
        geoms = [g for g in obj.get("geometry") or []
                 if g.get("type") != "GeometryInstance" and lod_value(g.get("lod")) >= 1]
        if lod is not None:
            geoms = [g for g in geoms if str(g.get("lod")) == lod]
        best = max(geoms, key=lambda g: lod_order(g.get("lod")), default=None)
        objects[oid] = {**obj, "geometry": [best] if best is not None else []}
    return Feature(feature.id, objects, feature.vertices)


def mesh_set(features: Iterable[Feature], lod: str | None = None) -> MeshSet:
    out = MeshSet()
    for f in features:
        mesh = mesh_from_feature(select_lod(f, lod), min_lod=1)
        if mesh is None or not len(mesh.faces):
            out.skipped.append(f"{f.id}: no {'LoD ' + lod if lod else 'LoD1/LoD2'} surfaces")
            continue
        out.ids.append(f.id)
        out.meshes.append(mesh)
        attrs = f.root.get("attributes") or {}
        out.attributes.append({k: v for k, v in attrs.items() if k.startswith("cw_")
                               and isinstance(v, (str, int, float, bool))})
    return out


def write_glb(meshes: MeshSet, epsg: int | None, target: str | Path | None) -> np.ndarray:
    """The meshes as one glTF binary scene at ``target`` (atomically); returns the origin."""
    import trimesh

    origin = meshes.origin()
    scene = trimesh.Scene()
    for bid, mesh, attrs in zip(meshes.ids, meshes.meshes, meshes.attributes, strict=True):
        v = mesh.vertices - origin
        gl = np.column_stack([v[:, 0], v[:, 2], -v[:, 1]])
        codes = np.where(np.isin(mesh.face_type, list(COLOURS)), mesh.face_type, SURFACE_OTHER)
        colours = PALETTE[codes.astype(np.int64)]
        tm = trimesh.Trimesh(gl, mesh.faces, face_colors=colours, process=False,
                             metadata={"id": bid, **attrs})
        scene.add_geometry(tm, geom_name=bid, node_name=bid)
    scene.metadata.update({"cw_origin": [float(c) for c in origin],
                           "cw_crs": f"EPSG:{epsg}" if epsg else None, "cw_axes": AXES})
    data = scene.export(file_type="glb")
    with atomic_output(target, "wb") as fh:
        fh.write(data)
    return origin


def _fmt(v: float) -> str:
    return f"{v:.3f}".rstrip("0").rstrip(".") if np.isfinite(v) else "nan"


def write_obj(meshes: MeshSet, epsg: int | None, target: str | Path | None) -> None:
    """The meshes as one OBJ (real coordinates, see the module text) at ``target``."""
    with atomic_output(target, "w") as fh:
        fh.write("# cityweaver export: x = easting, y = northing, z = height, metres"
                 f"{f', EPSG:{epsg}' if epsg else ''}\n")
        base = 1
        for bid, mesh in zip(meshes.ids, meshes.meshes, strict=True):
            fh.write(f"o {bid}\n")
            fh.writelines(f"v {_fmt(x)} {_fmt(y)} {_fmt(z)}\n" for x, y, z in mesh.vertices)
            for code, name in SURFACE_NAMES.items():
                sel = mesh.faces[mesh.face_type == code]
                if not len(sel):
                    continue
                fh.write(f"g {name}\n")
                fh.writelines(f"f {a + base} {b + base} {c + base}\n" for a, b, c in sel)
            base += len(mesh.vertices)


__all__ = ["AXES", "COLOURS", "MeshSet", "mesh_set", "select_lod", "write_glb", "write_obj"]
