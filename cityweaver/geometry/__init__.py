"""Geometry core: CityJSON surfaces → triangle meshes with surface types, footprints, topology.

See :mod:`cityweaver.geometry.mesh` for the mesh and the semantics-free face classification,
:mod:`cityweaver.geometry.triangulate` for the in-plane earcut, and
:mod:`cityweaver.geometry.footprint` for footprints.
"""

from cityweaver.geometry.footprint import footprint, projected_union
from cityweaver.geometry.mesh import (
    CLASSIFY,
    SNAP_TOLERANCE,
    BuildingMesh,
    classify_polygons,
    feature_geometries,
    lod_value,
    mesh_from_feature,
    mesh_from_geometry,
    mesh_from_surfaces,
    pick_geometry,
)
from cityweaver.geometry.surfaces import (
    SURFACE_GROUND,
    SURFACE_NAMES,
    SURFACE_OTHER,
    SURFACE_ROOF,
    SURFACE_WALL,
    SurfaceSet,
    flatten_geometries,
    flatten_geometry,
)
from cityweaver.geometry.triangulate import newell_normals, plane_frames, triangulate_polygon


def face_normals(mesh: BuildingMesh):
    """Unit normal per face (zero for zero-area faces)."""
    return mesh.face_normals


def face_areas(mesh: BuildingMesh):
    """Area per face in square units of the CRS."""
    return mesh.face_areas


def edge_adjacency(mesh: BuildingMesh):
    """(edges (k, 2), faces per edge (k,), face → edge indices (m, 3))."""
    return mesh.edges, mesh.edge_face_count, mesh.face_edges


def connected_components(mesh: BuildingMesh):
    """Component label per face."""
    return mesh.components


__all__ = [
    "CLASSIFY",
    "SNAP_TOLERANCE",
    "SURFACE_GROUND",
    "SURFACE_NAMES",
    "SURFACE_OTHER",
    "SURFACE_ROOF",
    "SURFACE_WALL",
    "BuildingMesh",
    "SurfaceSet",
    "classify_polygons",
    "connected_components",
    "edge_adjacency",
    "face_areas",
    "face_normals",
    "feature_geometries",
    "flatten_geometries",
    "flatten_geometry",
    "footprint",
    "lod_value",
    "mesh_from_feature",
    "mesh_from_geometry",
    "mesh_from_surfaces",
    "newell_normals",
    "pick_geometry",
    "plane_frames",
    "projected_union",
    "triangulate_polygon",
]
