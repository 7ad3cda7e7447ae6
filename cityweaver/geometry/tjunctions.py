"""T-junctions: a vertex of one polygon lying on the inside of a neighbour's edge.

Two faces that meet along an edge must share its vertices for a shell to be closed (val3dity
302/303), but real and generated solids often meet a neighbour's vertex mid-edge (edge A-B on
one side, A-M and M-B on the other). Inserting M into the ring that lacks it changes no
coordinate, only the topology. One rule decides what "on the inside of an edge" means, for
every user (the shells the generators build, the repair of training data, BMQI's edge count):

    a point P lies on edge A-B when it is within ``tol`` of the line A-B, and its foot on the
    line lies more than ``tol`` from A and from B (closer, it would have been snapped to them).

``tol`` is the snap tolerance everywhere (1 mm, val3dity's), :data:`T_JUNCTION_TOL`.
"""

from __future__ import annotations

import numpy as np

from cityweaver.geometry.mesh import SNAP_TOLERANCE

T_JUNCTION_TOL = SNAP_TOLERANCE
PAIR_CHUNK = 1_000_000  # (edge, candidate) pairs tested at once: bounds memory
Splits = dict[tuple[int, int], np.ndarray]  # (a, b) → vertex ids to insert, in order from a


def on_edge(a: np.ndarray, b: np.ndarray, p: np.ndarray, tol: float = T_JUNCTION_TOL
            ) -> tuple[np.ndarray, np.ndarray]:
    """For pairs of edges ``a``-``b`` and points ``p`` ((k, 3) each): whether each point lies
    on the inside of its edge (the module's rule), and its position ``t`` along it (0 at a)."""
    ab = b - a
    ll = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300)
    t = np.einsum("ij,ij->i", p - a, ab) / ll
    foot = a + t[:, None] * ab - p
    d2 = np.einsum("ij,ij->i", foot, foot)
    length = np.sqrt(ll)
    return (d2 <= tol * tol) & (t * length > tol) & ((1 - t) * length > tol), t


def edge_splits(points: np.ndarray, edges: np.ndarray, candidates: np.ndarray,
                tol: float = T_JUNCTION_TOL, pairs: int = PAIR_CHUNK) -> Splits:
    """(a, b) → the ``candidates`` (vertex ids) lying on the inside of directed edge a-b,
    ordered from a, for every edge that has some; an edge's own ends never count. Edges are
    tested ``pairs // len(candidates)`` at a time, so memory stays bounded."""
    out: Splits = {}
    if len(edges) == 0 or len(candidates) == 0:
        return out
    c = len(candidates)
    step = max(1, pairs // c)
    for start in range(0, len(edges), step):
        part = edges[start:start + step]
        e = np.repeat(np.arange(len(part)), c)
        v = np.tile(candidates, len(part))
        on, t = on_edge(points[part[e, 0]], points[part[e, 1]], points[v], tol)
        on &= (v != part[e, 0]) & (v != part[e, 1])
        hit = np.flatnonzero(on)
        if not len(hit):
            continue
        order = hit[np.lexsort((t[hit], e[hit]))]  # by edge, then along it
        firsts = np.flatnonzero(np.r_[True, e[order][1:] != e[order][:-1]])
        for run in np.split(order, firsts[1:]):
            a, b = part[e[run[0]]]
            out[(int(a), int(b))] = v[run]
    return out


def insert_splits(ring: np.ndarray, splits: Splits, repeats: bool = False) -> np.ndarray:
    """The ring with the split vertices inserted after each edge's start.

    A vertex the ring has already is inserted again only with ``repeats``: the ring then
    touches itself there, which is what the generators want to see (such a roof face fails
    their own check and the roof is built flat instead), while the repair of real data
    leaves it out (the other edge keeps the vertex, and the opening is filled or reported).
    """
    have = set(ring.tolist())
    out: list[int] = []
    for a, b in zip(ring.tolist(), np.roll(ring, -1).tolist(), strict=True):
        out.append(a)
        new = [int(v) for v in splits.get((a, b), ()) if repeats or v not in have]
        out += new
        have.update(new)
    return np.array(out, np.int64)


def ring_edges(polygons: list[list[np.ndarray]]) -> np.ndarray:
    """Directed edges (k, 2) of every ring of ``polygons``, each ring closed (last → first)."""
    rings = [np.asarray(r, np.int64) for p in polygons for r in p if len(r) >= 2]
    if not rings:
        return np.zeros((0, 2), np.int64)
    return np.concatenate([np.stack([r, np.roll(r, -1)], axis=1) for r in rings])


def split_rings(points: np.ndarray, polygons: list[list[np.ndarray]], edges: np.ndarray,
                candidates: np.ndarray, tol: float = T_JUNCTION_TOL, repeats: bool = False
                ) -> tuple[list[list[np.ndarray]], int]:
    """``polygons`` (rings of vertex ids into ``points``) with the ``candidates`` lying on
    ``edges`` inserted (:func:`insert_splits`); returns them and how many were inserted."""
    splits = edge_splits(points, edges, candidates, tol)
    if not splits:
        return polygons, 0
    before = sum(len(r) for p in polygons for r in p)
    out = [[insert_splits(np.asarray(r, np.int64), splits, repeats) for r in p]
           for p in polygons]
    return out, sum(len(r) for p in out for r in p) - before


__all__ = ["T_JUNCTION_TOL", "edge_splits", "insert_splits", "on_edge", "ring_edges",
           "split_rings"]
