"""306 SHELL_SELF_INTERSECTION: do two faces of one triangulated shell meet other than at the
edges and vertices they share?

This follows CGAL's ``Polygon_mesh_processing::does_self_intersect``, which val3dity 2.6.0 runs
on every shell that passed 301-305: two triangles that share an edge intersect only when they
fold onto each other (coplanar, the two far corners on the same side of the edge); two that
share a vertex intersect when the edge opposite that vertex in one meets the other triangle;
any other two intersect when they meet at all, touching included.

CGAL decides with exact predicates; here every test is a signed distance in metres, and a
distance within :data:`TOUCH` counts as zero. Distinct points are at least the snap tolerance
(1 mm) apart after snapping, so a tolerance a thousand times smaller tells touching from
missing without the float noise of a building's coordinates (about 1e-10 m) deciding either.
Where a segment and a triangle share a plane, what counts is the distance between them, not
on which side of a line a point lies: for nearly collinear edges the sides are ill-posed.
Triangles of one polygon are never tested against each other: a polygon that passed the 2xx
checks is triangulated without overlaps, and its triangles are coplanar neighbours whose only
contacts are their shared edges and vertices.

Candidate pairs come from one sweep over every shell of a batch at once (triangles sorted by
shell, then by their low end on the axis where their boxes overlap least), so the cost is a
few numpy calls per batch, not per shell.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cityweaver.geometry.triangulate import cross

TOUCH = 1e-6  # m: closer than this is touching (see the module docstring)
_MAX_PAIRS = 1_000_000  # candidate pairs generated per sweep step (bounds the memory)


def self_intersections(pts: np.ndarray, faces: np.ndarray, face_shell: np.ndarray,
                       face_poly: np.ndarray, n_shells: int
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Per shell, how many pairs of its triangles intersect (see the module docstring), and
    one triangle of such a pair as a face index (-1 where none).

    ``faces`` (m, 3) index ``pts``; ``face_shell`` and ``face_poly`` give each triangle's shell
    (0 .. n_shells-1) and polygon (any ids unique across shells)."""
    count = np.zeros(n_shells, np.int64)
    first = np.full(n_shells, -1, np.int64)
    if len(faces) < 2:
        return count, first
    t = _Triangles.of(pts, faces, face_shell, n_shells)
    # everything in sweep order, so that the pairs' gathers read nearby memory
    sweep = _sweep(t.corners, face_shell)
    order = sweep.order
    t = t.take(order)
    faces, face_poly = faces[order], face_poly[order]
    # a zero-area triangle (collinear corners) has no plane to test against; CGAL's
    # predicates would call every segment through it touching
    for i, j in _candidate_pairs(sweep, np.where(t.solid, face_poly, -1)):
        hit = _intersect(t, faces, i, j)
        if not hit.any():
            continue
        sh = sweep.shell[i[hit]]
        count += np.bincount(sh, minlength=n_shells)
        new, at = np.unique(sh, return_index=True)
        fresh = first[new] < 0
        first[new[fresh]] = order[i[hit][at[fresh]]]
    return count, first


@dataclass
class _Triangles:
    """Every triangle's corners and the planes the tests measure against, computed once.

    Each shell is moved so that its lowest corner is at the origin: differences of
    coordinates near 0 instead of near 400,000 keep the tests' float error far below
    :data:`TOUCH`."""

    corners: np.ndarray   # (m, 3, 3)
    normal: np.ndarray    # (m, 3) unit, the corners counter-clockwise about it
    offset: np.ndarray    # (m,) normal . corner 0
    inward: np.ndarray    # (m, 3, 3) unit in-plane normal of edge k (corner k to k+1), inwards
    edge_off: np.ndarray  # (m, 3) inward[k] . corner k
    solid: np.ndarray     # (m,) not degenerate

    @classmethod
    def of(cls, pts: np.ndarray, faces: np.ndarray, face_shell: np.ndarray, n_shells: int
           ) -> _Triangles:
        c = pts[faces]
        low = np.full((n_shells, 3), np.inf)
        np.minimum.at(low, face_shell, np.minimum(np.minimum(c[:, 0], c[:, 1]), c[:, 2]))
        c = c - low[face_shell][:, None, :]
        n = cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
        area2 = np.linalg.norm(n, axis=1)
        n = n / np.where(area2 > 0, area2, 1.0)[:, None]
        inward = np.empty_like(c)
        for k in range(3):
            m = cross(n, c[:, (k + 1) % 3] - c[:, k])
            length = np.linalg.norm(m, axis=1)
            inward[:, k] = m / np.where(length > 0, length, 1.0)[:, None]
        return cls(c, n, np.einsum("mj,mj->m", c[:, 0], n), inward,
                   np.einsum("mkj,mkj->mk", inward, c), area2 > TOUCH * TOUCH)

    def take(self, order: np.ndarray) -> _Triangles:
        return _Triangles(self.corners[order], self.normal[order], self.offset[order],
                          self.inward[order], self.edge_off[order], self.solid[order])


def _boxes(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each triangle's bounding box, grown by :data:`TOUCH`: (m, 3) lows and highs."""
    c0, c1, c2 = corners[:, 0], corners[:, 1], corners[:, 2]
    return (np.minimum(np.minimum(c0, c1), c2) - TOUCH,
            np.maximum(np.maximum(c0, c1), c2) + TOUCH)


@dataclass
class _Sweep:
    """The sweep :func:`_candidate_pairs` walks: the triangles' order (by shell, then by the
    low end of their boxes on ``axis``), and in that order their shells, boxes and how many
    triangles after each start before it ends (:func:`_pairs_after`)."""

    axis: int
    order: np.ndarray
    shell: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    n_after: np.ndarray


def _sweep(corners: np.ndarray, face_shell: np.ndarray) -> _Sweep:
    """The sweep along the axis, of x, y and z, whose intervals overlap least, counted.
    Along a shell long in x whose triangles are long in x too (a cylinder lying along x), an
    x sweep pairs nearly every triangle with every other."""
    lo, hi = _boxes(corners)
    best: tuple[int, int, np.ndarray, np.ndarray] | None = None
    for axis in range(3):
        order = np.lexsort((lo[:, axis], face_shell))
        n_after = _pairs_after(lo[order, axis], hi[order, axis], face_shell[order])
        n = int(n_after.sum())
        if best is None or n < best[0]:
            best = (n, axis, order, n_after)
    assert best is not None
    _, axis, order, n_after = best
    return _Sweep(axis, order, face_shell[order], lo[order], hi[order], n_after)


def _pairs_after(lo: np.ndarray, hi: np.ndarray, shell: np.ndarray) -> np.ndarray:
    """For triangles sorted by (shell, lo), how many after each start before it ends (same
    shell): the sweep's candidate count per triangle. Shells are kept apart by the key
    shell × width + lo, width exceeding every shell's extent (the coordinates are local)."""
    width = float(hi.max() - min(float(lo.min()), 0.0)) + 1.0
    key = shell * width + lo
    end = np.searchsorted(key, shell * width + hi, side="right")
    return np.maximum(end - np.arange(len(key)) - 1, 0)


def _candidate_pairs(sweep: _Sweep, face_poly: np.ndarray):
    """Yield (i, j) arrays of triangle pairs of one shell, from different polygons, whose
    bounding boxes overlap (grown by :data:`TOUCH`), as positions in the sweep's order
    (``face_poly`` in that order too); a triangle of polygon -1 is left out.

    Each test narrows the pairs before the next one gathers (the two other axes, then
    polygons): the sweep's pairs overlap on its axis only, and most go at the first test."""
    lo, hi, n_after = sweep.lo, sweep.hi, sweep.n_after
    (alo, ahi), (blo, bhi) = ((np.ascontiguousarray(lo[:, k]), np.ascontiguousarray(hi[:, k]))
                              for k in range(3) if k != sweep.axis)
    total_after = np.cumsum(n_after)
    start = 0
    while start < len(n_after):
        done = int(total_after[start - 1]) if start else 0
        stop = max(start + 1, int(np.searchsorted(total_after, done + _MAX_PAIRS)))
        cnt = n_after[start:stop]
        total = int(total_after[stop - 1]) - done
        if total:
            a = np.repeat(np.arange(start, stop), cnt)
            b = np.arange(total) - np.repeat(np.cumsum(cnt) - cnt, cnt) + a + 1
            k = (alo[a] <= ahi[b]) & (alo[b] <= ahi[a])
            a, b = a[k], b[k]
            k = (blo[a] <= bhi[b]) & (blo[b] <= bhi[a])
            a, b = a[k], b[k]
            pa, pb = face_poly[a], face_poly[b]
            k = (pa != pb) & (pa >= 0) & (pb >= 0)
            yield a[k], b[k]
        start = stop


def _intersect(t: _Triangles, faces: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """Whether each candidate pair (i, j) intersects, by how many corners it shares.

    Written column by column (no reductions over axes of length 3, which numpy does slowly):
    most pairs are neighbours that the plane test below rules out, so it must be cheap."""
    fi, fj = faces[i], faces[j]
    # whatever the corners shared, a pair where the corners one triangle does not share lie
    # all on one side of the other's plane (further than TOUCH) meets only in what it shares;
    # j's corners against i's plane first, i's against j's only for the pairs left
    flat = t.corners.reshape(-1, 9)
    in_j = [(fi[:, 0] == fj[:, b]) | (fi[:, 1] == fj[:, b]) | (fi[:, 2] == fj[:, b])
            for b in range(3)]  # corner b of j is one of i's
    k = np.flatnonzero(~_apart(flat[j], t.normal[i], t.offset[i], in_j))
    fi, fj = fi[k], fj[k]
    in_i = [(fi[:, a] == fj[:, 0]) | (fi[:, a] == fj[:, 1]) | (fi[:, a] == fj[:, 2])
            for a in range(3)]
    live = np.flatnonzero(~_apart(flat[i[k]], t.normal[j[k]], t.offset[j[k]], in_i))
    hit = np.zeros(len(i), bool)
    if len(live) == 0:
        return hit
    k = k[live]
    i, j = i[k], j[k]
    ins_i = np.stack([c[live] for c in in_i], axis=1)
    ins_j = np.stack([c[k] for c in in_j], axis=1)
    shared = ins_i.sum(axis=1)
    sub = np.zeros(len(k), bool)
    m = np.flatnonzero(shared == 0)
    sub[m] = _triangles_meet(t, i[m], j[m])
    m = np.flatnonzero(shared == 1)
    if len(m):
        sub[m] = _vertex_neighbours_meet(t, i[m], j[m], ins_i[m].argmax(axis=1),
                                         ins_j[m].argmax(axis=1))
    m = np.flatnonzero(shared == 2)
    if len(m):
        sub[m] = _folded(t, i[m], j[m], ins_i[m].argmin(axis=1), ins_j[m].argmin(axis=1))
    hit[k] = sub
    return hit  # three shared corners: the same triangle twice, a 303 / 307 already


def _apart(corners: np.ndarray, n: np.ndarray, offset: np.ndarray, skip: list[np.ndarray]
           ) -> np.ndarray:
    """The corners (p, 9: three x, y, z) not marked in ``skip`` (three (p,) masks) lie all on
    one side of the planes n . x = offset (unit normals), further than :data:`TOUCH`."""
    above = below = None
    for c in range(3):
        d = (corners[:, 3 * c] * n[:, 0] + corners[:, 3 * c + 1] * n[:, 1]
             + corners[:, 3 * c + 2] * n[:, 2] - offset)
        up, down = (d > TOUCH) | skip[c], (d < -TOUCH) | skip[c]
        above = up if above is None else above & up
        below = down if below is None else below & down
    assert above is not None and below is not None
    return above | below


def _triangles_meet(t: _Triangles, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """Closed triangles i and j meet: if they do, some edge of one meets the other (the ends
    of their common segment, or the edges of the one lying inside the other)."""
    a, b = t.corners[i], t.corners[j]
    starts = np.concatenate([a[:, 0], a[:, 1], a[:, 2], b[:, 0], b[:, 1], b[:, 2]])
    ends = np.concatenate([a[:, 1], a[:, 2], a[:, 0], b[:, 1], b[:, 2], b[:, 0]])
    other = np.concatenate([j, j, j, i, i, i])
    hit = _segment_meets_triangle(t, starts, ends, other).reshape(6, len(i))
    return np.logical_or.reduce(hit, axis=0)


def _vertex_neighbours_meet(t: _Triangles, i: np.ndarray, j: np.ndarray, ai: np.ndarray,
                            bj: np.ndarray) -> np.ndarray:
    """Triangles i and j sharing corner ai of i, bj of j, meet elsewhere: as CGAL, the edge of
    one opposite the shared corner meets the other triangle."""
    c = t.corners
    starts = np.concatenate([c[j, (bj + 1) % 3], c[i, (ai + 1) % 3]])
    ends = np.concatenate([c[j, (bj + 2) % 3], c[i, (ai + 2) % 3]])
    hit = _segment_meets_triangle(t, starts, ends, np.concatenate([i, j])).reshape(2, len(i))
    return hit[0] | hit[1]


def _segment_meets_triangle(t: _Triangles, s: np.ndarray, e: np.ndarray, k: np.ndarray
                            ) -> np.ndarray:
    """Closed segments s-e (p, 3) meet closed triangles k, touching included."""
    n, off = t.normal[k], t.offset[k]
    ds = np.einsum("pj,pj->p", s, n) - off
    de = np.einsum("pj,pj->p", e, n) - off
    zs, ze = np.abs(ds) <= TOUCH, np.abs(de) <= TOUCH
    hit = np.zeros(len(s), bool)
    # a segment reaches the plane when one end is on it or its ends lie on either side
    q = np.flatnonzero((zs | ze | ((ds > 0) != (de > 0))) & ~(zs & ze))
    if len(q):
        w = np.where(zs[q], 0.0, np.where(ze[q], 1.0, ds[q] / (ds[q] - de[q])))
        hit[q] = _inside(t, s[q] + (e[q] - s[q]) * w[:, None], k[q])
    flat = np.flatnonzero(zs & ze)
    if len(flat):
        hit[flat] = _coplanar_segment_meets(t, s[flat], e[flat], k[flat])
    return hit


def _edge_distances(t: _Triangles, x: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Signed in-plane distance of points x (p, 3) from the three edge lines of triangles k,
    positive inwards."""
    return np.einsum("pj,pkj->pk", x, t.inward[k]) - t.edge_off[k]


def _inside(t: _Triangles, x: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Points x, in the planes of triangles k, lie within :data:`TOUCH` of them.

    Inside every edge's line is inside; a point outside by at most TOUCH from every edge
    line is measured to the edges themselves (near a sliver's obtuse corner the lines reach
    far beyond the triangle)."""
    d = _edge_distances(t, x, k)
    inside = (d[:, 0] >= 0) & (d[:, 1] >= 0) & (d[:, 2] >= 0)
    q = np.flatnonzero(~inside & (d[:, 0] >= -TOUCH) & (d[:, 1] >= -TOUCH)
                       & (d[:, 2] >= -TOUCH))
    if len(q):
        c = t.corners[k[q]]
        inside[q] = np.minimum.reduce([_point_segment_distance(x[q], c[:, e], c[:, (e + 1) % 3])
                                       for e in range(3)]) <= TOUCH
    return inside


def _point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of points p (n, 3) from segments a-b."""
    ab = b - a
    length2 = np.einsum("pj,pj->p", ab, ab)
    w = np.clip(np.einsum("pj,pj->p", p - a, ab) / np.where(length2 > 0, length2, 1.0), 0, 1)
    return np.linalg.norm(p - (a + ab * w[:, None]), axis=1)


def _coplanar_segment_meets(t: _Triangles, s: np.ndarray, e: np.ndarray, k: np.ndarray
                            ) -> np.ndarray:
    """In the plane of triangles k: segments s-e come within :data:`TOUCH` of them (an end
    inside, or the segment crosses or nears an edge)."""
    hit = _inside(t, s, k) | _inside(t, e, k)
    ds, de = _edge_distances(t, s, k), _edge_distances(t, e, k)
    u = e - s
    length = np.linalg.norm(u, axis=1)
    across = cross(t.normal[k], u) / np.where(length > 0, length, 1.0)[:, None]
    for c in range(3):
        a, b = t.corners[k, c], t.corners[k, (c + 1) % 3]
        # a proper crossing: the edge's ends strictly on either side of the segment's line,
        # and the segment's ends strictly on either side of the edge's line
        da = np.einsum("pj,pj->p", a - s, across)
        db = np.einsum("pj,pj->p", b - s, across)
        crossing = (da * db < 0) & (ds[:, c] * de[:, c] < 0)
        # otherwise (apart, touching, or nearly collinear, where the sides are ill-posed):
        # the distance between the two segments is that of one of the four ends
        q = np.flatnonzero(~crossing & ~hit)
        if len(q):
            near = np.minimum.reduce([
                _point_segment_distance(s[q], a[q], b[q]),
                _point_segment_distance(e[q], a[q], b[q]),
                _point_segment_distance(a[q], s[q], e[q]),
                _point_segment_distance(b[q], s[q], e[q])]) <= TOUCH
            crossing[q] = near
        hit |= crossing
    return hit


def _folded(t: _Triangles, i: np.ndarray, j: np.ndarray, ri: np.ndarray, rj: np.ndarray
            ) -> np.ndarray:
    """Triangles i and j sharing an edge (their far corners ri, rj) fold onto each other:
    j's far corner lies in i's plane, on the same side of the shared edge as i's far corner
    (inwards of i's edge from corner ri+1 to ri+2)."""
    far = t.corners[j, rj]
    on_plane = np.abs(np.einsum("pj,pj->p", far, t.normal[i]) - t.offset[i]) <= TOUCH
    edge = (ri + 1) % 3
    side = np.einsum("pj,pj->p", far, t.inward[i, edge]) - t.edge_off[i, edge]
    return on_plane & (side > TOUCH)
