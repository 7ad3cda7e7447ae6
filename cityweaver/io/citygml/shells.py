"""Open shells and duplicate points counted while importing, for the summary (nothing repaired).

The import reports geometry problems as it finds them in the input: a solid whose shell does
not use every edge exactly twice counts as open, consecutive ring points that coincide within
the tolerance as duplicates. The buildings themselves are written as they were read.
"""

from __future__ import annotations

import numpy as np


def canonical_ids(verts: np.ndarray, tol: float) -> np.ndarray:
    """Per-vertex id shared by vertices that coincide within ``tol``.

    The snapped integer coordinates of one building span far less than 2**21 steps, so they
    pack into one int64 key and a 1-D ``np.unique`` (much faster than ``unique(axis=0)``).
    """
    if len(verts) == 0:
        return np.zeros(0, dtype=np.int64)
    q = np.round(verts / tol).astype(np.int64)
    q -= q.min(axis=0)
    if q.max() < (1 << 21):
        key = (q[:, 0] << 42) | (q[:, 1] << 21) | q[:, 2]
        _, canon = np.unique(key, return_inverse=True)
    else:
        _, canon = np.unique(q, axis=0, return_inverse=True)
    return np.asarray(canon).reshape(-1)


class ShellChecker:
    """Open shells and duplicate points of many buildings, counted in batches.

    The counts only feed the summary, so they need not be ready when a building is yielded:
    buildings are queued (vertices, ring starts, geometry vertex ranges) and checked a few
    hundred at a time with one set of numpy calls, instead of ~30 small calls per building.
    Every geometry's rings were stored consecutively while it was parsed, so its ring
    structure is just the ring start offsets inside its vertex range; a closed 2-manifold
    shell uses every undirected edge exactly twice, anything else counts as an open shell.
    """

    def __init__(self, tol: float, batch_vertices: int = 200_000):
        self.tol = tol
        self.batch_vertices = batch_vertices
        self.verts: list[np.ndarray] = []
        self.starts: list[int] = []  # ring start offsets in the batch's vertex array
        self.ranges: list[tuple[int, int, bool]] = []  # (first, end vertex, is solid)
        self.n = 0
        self.open_shells = 0
        self.duplicates = 0

    def add(self, verts: np.ndarray, ring_starts: list[int],
            ranges: list[tuple[str, int, int]]) -> None:
        if not ranges or len(verts) == 0:
            return
        self.verts.append(verts)
        n = self.n
        self.starts += [s + n for s in ring_starts]  # one array per batch, not per building
        self.ranges += [(v0 + self.n, v1 + self.n, kind != "MultiSurface")
                        for kind, v0, v1 in ranges]
        self.n += len(verts)
        if self.n >= self.batch_vertices:
            self.flush()

    def flush(self) -> None:
        if not self.ranges:
            return
        shells, dups = _batch_problems(np.concatenate(self.verts),
                                       np.array(self.starts, dtype=np.int64), self.ranges,
                                       self.tol)
        self.open_shells += shells
        self.duplicates += dups
        self.verts, self.starts, self.ranges, self.n = [], [], [], 0


def _batch_problems(verts: np.ndarray, starts: np.ndarray,
                    ranges: list[tuple[int, int, bool]], tol: float) -> tuple[int, int]:
    n = len(verts)
    canon = canonical_ids(verts, tol)
    nxt = np.arange(1, n + 1)
    nxt[np.append(starts[1:], n) - 1] = starts  # last vertex of a ring → its first
    same = canon == canon[nxt]
    owner = np.full(n, -1, dtype=np.int64)  # geometry of each vertex (-1: none)
    for g, (v0, v1, _) in enumerate(ranges):
        owner[v0:v1] = g
    in_geom = owner >= 0
    dups = int((same & in_geom).sum())
    solid = np.array([is_solid for _, _, is_solid in ranges], dtype=bool)
    use = in_geom & ~same
    use[use] = solid[owner[use]]
    if not use.any():
        return 0, dups
    a, b, g = canon[use], canon[nxt[use]], owner[use]
    m = int(canon.max()) + 1
    if len(ranges) * m * m < 2**62:
        keys = (g * m + np.minimum(a, b)) * m + np.maximum(a, b)
        uniq, counts = np.unique(keys, return_counts=True)
        bad = uniq[counts != 2] // (m * m)
    else:  # too many distinct vertices to pack: unique over rows instead
        rows = np.column_stack([g, np.minimum(a, b), np.maximum(a, b)])
        uniq, counts = np.unique(rows, axis=0, return_counts=True)
        bad = uniq[counts != 2][:, 0]
    # ``bad`` is sorted (np.unique output, geometry index leading): count its runs rather
    # than call np.unique again, whose no-index form imports numpy.ma (~20 ms once)
    return int(np.count_nonzero(bad[1:] != bad[:-1])) + (len(bad) > 0), dups
