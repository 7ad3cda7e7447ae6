"""Solids as planar polygons with a surface type (:class:`Shell`), and their CityJSON form.

Both generators end here: the procedural baselines hand over planar polygons directly, the
model hands over triangles (decoded tokens, already snapped to the footprint by
:mod:`cityweaver.generate.candidates`). Triangles are welded, and coplanar neighbours of the
same surface type are merged back into one polygon wherever the merged region is bounded by a
single loop, so the output keeps the look of a hand-made LoD2.0 model (a roof plane is one
polygon, not dozens of triangles) without ever producing a polygon that would make the solid
invalid (holes and pinched regions stay triangulated). :func:`solid_geometry` writes a shell
as a CityJSON ``Solid`` with Roof/Wall/Ground semantics.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from cityweaver.geometry.surfaces import SEMANTIC_NAMES
from cityweaver.geometry.tjunctions import ring_edges, split_rings

WELD_TOL = 1e-3      # metres: below the writer's millimetre quantum, vertices are one vertex
PLANE_ANGLE_TOL = 1e-4  # 1 - cos(angle) under which two triangles count as coplanar
PLANE_DIST_TOL = 2e-3   # metres between the planes of two triangles that may merge


@dataclass
class Shell:
    """Closed boundary of one solid: planar polygons (rings of vertex ids) with a surface type.

    ``polygons[k]`` is a list of rings (the first is the exterior, any others are holes), each
    a list of indices into ``vertices``; rings are oriented so the normal points outwards.
    """

    vertices: np.ndarray                      # (n, 3) float64, real coordinates
    polygons: list[list[list[int]]] = field(default_factory=list)
    types: list[int] = field(default_factory=list)

    def add(self, rings: list[list[int]], surface_type: int) -> None:
        self.polygons.append(rings)
        self.types.append(surface_type)


def weld(vertices: np.ndarray, tol: float = WELD_TOL) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices closer than ``tol`` (chains of close pairs become one); (unique, inverse).

    Pairs come from a k-d tree, so two points a hair apart are merged even when they straddle
    a grid cell boundary (grid rounding would miss them and leave a crack in the shell).
    """
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    if not len(v):
        return v, np.zeros(0, np.int64)
    pairs = cKDTree(v).query_pairs(tol, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(v), len(v)))
    _, labels = connected_components(graph, directed=False)
    _, first, inverse = np.unique(labels, return_index=True, return_inverse=True)
    return v[first], np.asarray(inverse).reshape(-1)


def _clean_ring(ring: list[int]) -> list[int]:
    """Drop consecutive repeats (including last == first) that welding may create."""
    out = [i for k, i in enumerate(ring) if i != ring[k - 1]] if len(ring) > 1 else list(ring)
    return out


def compact(shell: Shell, tol: float = WELD_TOL) -> Shell:
    """Weld the shell's vertices, drop degenerate rings/polygons and unused vertices."""
    uniq, inv = weld(shell.vertices, tol)
    polys: list[list[list[int]]] = []
    types: list[int] = []
    for rings, t in zip(shell.polygons, shell.types, strict=True):
        new = [_clean_ring([int(inv[i]) for i in r]) for r in rings]
        if len(new[0]) < 3:
            continue
        polys.append([new[0]] + [r for r in new[1:] if len(r) >= 3])
        types.append(t)
    used = sorted({i for rings in polys for r in rings for i in r})
    remap = {old: k for k, old in enumerate(used)}
    polys = [[[remap[i] for i in r] for r in rings] for rings in polys]
    return Shell(uniq[used] if used else uniq[:0], polys, types)


def fix_t_junctions(shell: Shell, tol: float = WELD_TOL) -> Shell:
    """Insert every vertex that lies on the inside of a ring edge into that edge.

    Two faces that meet along an edge must share its vertices for the shell to be closed
    (val3dity 302/303); generated faces often meet a neighbour's vertex mid-edge. Every
    vertex is tested against every edge, by :mod:`cityweaver.geometry.tjunctions`' rule; a
    vertex a ring has already is inserted again (the callers reject such a face).
    """
    rings = [[np.asarray(r, np.int64) for r in p] for p in shell.polygons]
    split, _ = split_rings(shell.vertices, rings, ring_edges(rings),
                           np.arange(len(shell.vertices)), tol, repeats=True)
    return Shell(shell.vertices, [[r.tolist() for r in p] for p in split], list(shell.types))


# --- triangles (model output) -> shell -----------------------------------------------------

def triangle_normals(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals and areas of triangles (zero normal for degenerate ones)."""
    tri = vertices[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(cross, axis=1)
    unit = np.divide(cross, norm[:, None], out=np.zeros_like(cross), where=norm[:, None] > 0)
    return unit, norm / 2


def shell_from_triangles(vertices: np.ndarray, faces: np.ndarray, face_type: np.ndarray,
                         merge: bool = True) -> Shell:
    """A shell from triangles; coplanar same-type neighbours merged into single-loop polygons.

    Degenerate triangles (repeated vertices after welding) are dropped first.
    """
    verts, inv = weld(vertices)
    f = inv[np.asarray(faces, dtype=np.int64).reshape(-1, 3)]
    t = np.asarray(face_type, dtype=np.int64).reshape(-1)
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    f, t = f[keep], t[keep]
    normals, areas = triangle_normals(verts, f)
    keep = areas > 1e-9
    f, t, normals = f[keep], t[keep], normals[keep]
    shell = Shell(verts)
    if not len(f):
        return shell
    labels = _coplanar_groups(verts, f, t, normals) if merge else np.arange(len(f))
    order = np.argsort(labels, kind="stable")
    bounds = np.flatnonzero(np.diff(labels[order])) + 1
    for group in np.split(order, bounds):
        ring = _single_loop(f[group]) if len(group) > 1 else f[group[0]].tolist()
        if ring is None:
            for g in group:
                shell.add([f[g].tolist()], int(t[g]))
        else:
            shell.add([ring], int(t[group[0]]))
    return shell


def _coplanar_groups(verts: np.ndarray, f: np.ndarray, t: np.ndarray,
                     normals: np.ndarray) -> np.ndarray:
    """Connected components of triangles joined across shared edges when coplanar, same type."""
    m = len(f)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    owner = np.tile(np.arange(m), 3)
    key = np.sort(e, axis=1)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inv = np.asarray(inv).reshape(-1)
    manifold = counts[inv] == 2
    order = np.argsort(inv[manifold], kind="stable")
    pairs = owner[manifold][order].reshape(-1, 2)
    a, b = pairs[:, 0], pairs[:, 1]
    offsets = np.einsum("ij,ij->i", normals, verts[f[:, 0]])
    ok = (t[a] == t[b]) & (np.einsum("ij,ij->i", normals[a], normals[b]) > 1 - PLANE_ANGLE_TOL)
    ok &= np.abs(offsets[a] - offsets[b]) < PLANE_DIST_TOL
    graph = coo_matrix((np.ones(int(ok.sum())), (a[ok], b[ok])), shape=(m, m))
    _, labels = connected_components(graph, directed=False)
    return labels


def _single_loop(tris: np.ndarray) -> list[int] | None:
    """The boundary of a triangle group as one ring, or None (holes, pinches, bad orientation)."""
    half = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    fwd = {(int(a), int(b)) for a, b in half}
    if len(fwd) != len(half):
        return None  # a half-edge used twice: inconsistent orientation
    boundary = [(a, b) for a, b in fwd if (b, a) not in fwd]
    nxt: dict[int, int] = {}
    for a, b in boundary:
        if a in nxt:
            return None  # pinch vertex: the region touches itself
        nxt[a] = b
    start = boundary[0][0]
    ring = [start]
    while True:
        n = nxt[ring[-1]]
        if n == start:
            break
        ring.append(n)
        if len(ring) > len(boundary):
            return None
    return ring if len(ring) == len(boundary) else None


# --- shell -> CityJSON ---------------------------------------------------------------------

def solid_geometry(shell: Shell, offset: int = 0, lod: str = "2.0") -> dict[str, Any]:
    """A CityJSON Solid dict (indices shifted by ``offset``) with one semantic surface per type."""
    present = sorted({t for t in shell.types if t in SEMANTIC_NAMES})
    slot = {t: k for k, t in enumerate(present)}
    surfaces = [[[i + offset for i in ring] for ring in rings] for rings in shell.polygons]
    values = [slot.get(t) for t in shell.types]
    return {
        "type": "Solid",
        "lod": lod,
        "boundaries": [surfaces],
        "semantics": {"surfaces": [{"type": SEMANTIC_NAMES[t]} for t in present],
                      "values": [values]},
    }


def is_closed(shell: Shell) -> bool:
    """Every directed ring edge has its reverse exactly once (closed, consistently oriented)."""
    half: dict[tuple[int, int], int] = {}
    for rings in shell.polygons:
        for ring in rings:
            for k, a in enumerate(ring):
                e = (a, ring[(k + 1) % len(ring)])
                half[e] = half.get(e, 0) + 1
    return all(c == 1 and half.get((b, a)) == 1 for (a, b), c in half.items())
