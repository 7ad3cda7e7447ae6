"""Volumes and closedness of triangle meshes (divergence theorem, with a 2.5D fallback)."""

from __future__ import annotations

import numpy as np

from cityweaver.geometry.surfaces import SURFACE_GROUND, SURFACE_ROOF


def signed_volume(tris: np.ndarray) -> float:
    """Volume enclosed by an outward-oriented closed surface (divergence theorem).

    Coordinates are shifted to the triangles' mean first: projected city coordinates are large
    (10^5 m), and the triple products would otherwise lose most significant digits.
    """
    t = tris - tris.reshape(-1, 3).mean(axis=0)
    return float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0)


def _directed_edges(faces: np.ndarray) -> np.ndarray:
    return faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)


def faces_closed(faces: np.ndarray) -> bool:
    """Whether every undirected edge of the triangles is shared by exactly two of them."""
    if len(faces) == 0:
        return False
    _, counts = np.unique(np.sort(_directed_edges(faces), axis=1), axis=0, return_counts=True)
    return bool(np.all(counts == 2))


def is_oriented_closed(faces: np.ndarray) -> bool:
    """Closed, and every edge is walked once in each direction (consistent orientation)."""
    if not faces_closed(faces):
        return False
    _, counts = np.unique(_directed_edges(faces), axis=0, return_counts=True)
    return bool(np.all(counts == 1))


def _projected_areas(tris: np.ndarray) -> np.ndarray:
    d1, d2 = tris[:, 1, :2] - tris[:, 0, :2], tris[:, 2, :2] - tris[:, 0, :2]
    return 0.5 * np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])


def building_volume(vertices: np.ndarray, faces: np.ndarray, face_type: np.ndarray) -> float:
    """Enclosed volume (m^3) of a building mesh.

    Closed, consistently oriented meshes use the divergence theorem (exact, overhangs
    included). Real LoD2 data often is neither (open MultiSurfaces, party walls left out,
    flipped rings), where that formula is meaningless; those use the 2.5D volume instead: the
    roof faces' projected area times their mean height, minus the same for the ground faces
    (or the lowest z under the roof when there are none).
    """
    tris = np.asarray(vertices, dtype=np.float64)[np.asarray(faces, dtype=np.int64)]
    if len(tris) == 0:
        return 0.0
    if is_oriented_closed(np.asarray(faces)):
        return abs(signed_volume(tris))
    ft = np.asarray(face_type)
    z0 = float(tris[:, :, 2].min())
    roof, ground = tris[ft == SURFACE_ROOF], tris[ft == SURFACE_GROUND]
    up = float((_projected_areas(roof) * (roof[:, :, 2].mean(axis=1) - z0)).sum())
    down = float((_projected_areas(ground) * (ground[:, :, 2].mean(axis=1) - z0)).sum())
    return up - down
