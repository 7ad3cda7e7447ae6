"""Distances between triangle surfaces: area-uniform samples, exact point-to-triangle distance.

``cityweaver evaluate`` measures a generated building against its ground truth with these:

* ``SAMPLES`` points (default 2048) are drawn uniformly *by area* on each surface with a fixed
  seed (``SEED``; the first surface uses ``seed``, the second ``seed + 1``), so two runs on the
  same files give the same numbers;
* each sample's distance to the *other* surface is the exact point-to-triangle distance
  (closest point on every triangle, Ericson's region test, vectorised over point x triangle
  pairs in bounded chunks), in both directions;
* ``rmse`` = sqrt(mean(d^2)) over both directions' distances together; ``chamfer`` = the mean
  of the two directions' mean distances (metres, not squared); ``hausdorff`` = the largest
  sampled distance in either direction (a sampled estimate, hence a lower bound of the exact
  Hausdorff distance).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

SAMPLES = 2048
SEED = 0
# Point x triangle pairs examined at once (box test, then exact distance); bounds memory.
PAIR_CHUNK = 100_000


def triangle_areas(tris: np.ndarray) -> np.ndarray:
    """Area of each triangle of an (m, 3, 3) array."""
    cross = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    return 0.5 * np.linalg.norm(cross, axis=1)


def sample_surface(tris: np.ndarray, n: int, seed: int) -> np.ndarray:
    """``n`` points uniformly distributed by area over the triangles (deterministic per seed).

    A triangle is picked with probability proportional to its area, then a point inside it with
    the square-root barycentric rule, which is uniform within the triangle.
    """
    areas = triangle_areas(tris)
    total = float(areas.sum())
    if not np.isfinite(total) or total <= 0.0:
        raise ValueError("surface has no area to sample")
    rng = np.random.default_rng(seed)
    cdf = np.cumsum(areas) / total
    idx = np.minimum(np.searchsorted(cdf, rng.random(n), side="right"), len(tris) - 1)
    r1 = np.sqrt(rng.random(n))[:, None]
    r2 = rng.random(n)[:, None]
    a, b, c = tris[idx, 0], tris[idx, 1], tris[idx, 2]
    return (1.0 - r1) * a + r1 * (1.0 - r2) * b + r1 * r2 * c


def _dot(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", u, v)


def closest_points_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray,
                                c: np.ndarray) -> np.ndarray:
    """Closest point of triangle (a_i, b_i, c_i) to p_i, for k pairs at once ((k, 3) arrays).

    Ericson's Voronoi-region test (Real-Time Collision Detection, 5.1.5): the result is the
    interior projection unless one of the vertex or edge regions applies; regions are written
    from lowest to highest priority so that the first matching test of the scalar algorithm
    wins. Triangles must not be degenerate (callers drop zero-area ones).
    """
    ab, ac = b - a, c - a
    ap, bp, cp = p - a, p - b, p - c
    d1, d2 = _dot(ab, ap), _dot(ac, ap)
    d3, d4 = _dot(ab, bp), _dot(ac, bp)
    d5, d6 = _dot(ab, cp), _dot(ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        out = a + ab * (vb / denom)[:, None] + ac * (vc / denom)[:, None]
        w_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        m = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
        out[m] = (b + (c - b) * w_bc[:, None])[m]
        w_ac = d2 / (d2 - d6)
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        out[m] = (a + ac * w_ac[:, None])[m]
        m = (d6 >= 0) & (d5 <= d6)
        out[m] = c[m]
        v_ab = d1 / (d1 - d3)
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        out[m] = (a + ab * v_ab[:, None])[m]
        m = (d3 >= 0) & (d4 <= d3)
        out[m] = b[m]
        m = (d1 <= 0) & (d2 <= 0)
        out[m] = a[m]
    return out


def nondegenerate(tris: np.ndarray, rel_eps: float = 1e-12) -> np.ndarray:
    """The triangles whose area is not negligible (relative to the squared mesh extent)."""
    if len(tris) == 0:
        return tris
    extent = float(np.ptp(tris.reshape(-1, 3), axis=0).max()) or 1.0
    return tris[triangle_areas(tris) > rel_eps * extent * extent]


def _candidate_pairs(points: np.ndarray, lo: np.ndarray, hi: np.ndarray, upper: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(point, triangle) index pairs whose bounding-box distance is within the point's bound.

    The exact nearest triangle always passes: its distance is at most ``upper`` (the distance
    to a point known to lie on the surface) and a box is never farther than what it contains.
    Returned sorted by point index.
    """
    gap = np.maximum(np.maximum(lo[None] - points[:, None], points[:, None] - hi[None]), 0.0)
    bound = upper * (1.0 + 1e-9) + 1e-9
    pi, ti = np.nonzero(np.einsum("ijk,ijk->ij", gap, gap) <= (bound * bound)[:, None])
    return pi, ti


def point_surface_distance(points: np.ndarray, tris: np.ndarray,
                           surface_points: np.ndarray | None = None,
                           chunk: int = PAIR_CHUNK) -> np.ndarray:
    """Exact distance from each point to the nearest of the (non-degenerate) triangles.

    A k-d tree over points known to lie on the surface (its vertices, triangle centroids and
    any ``surface_points``, e.g. samples drawn on it) bounds each distance from above; only
    triangles whose bounding box is within that bound get the exact point-triangle test. LoD2
    buildings have tens to thousands of triangles, so this stays a few vectorised passes;
    points go ``chunk // triangles`` at a time, so memory stays bounded even when a surface is
    far from the other and every triangle is a candidate.
    """
    tris = nondegenerate(np.asarray(tris, dtype=np.float64))
    points = np.asarray(points, dtype=np.float64)
    if len(tris) == 0:
        return np.full(len(points), np.nan)
    anchors = [tris.reshape(-1, 3), tris.mean(axis=1)]
    if surface_points is not None:
        anchors.append(np.asarray(surface_points, dtype=np.float64))
    upper, _ = cKDTree(np.concatenate(anchors)).query(points)
    lo, hi = tris.min(axis=1), tris.max(axis=1)
    out = upper.copy()
    step = max(1, chunk // len(tris))
    for s in range(0, len(points), step):
        pts = points[s:s + step]
        pi, ti = _candidate_pairs(pts, lo, hi, upper[s:s + step])
        if len(pi) == 0:  # cannot happen (see _candidate_pairs); keep the upper bound
            continue
        q = closest_points_on_triangles(pts[pi], tris[ti, 0], tris[ti, 1], tris[ti, 2])
        diff = pts[pi] - q
        d2 = np.einsum("ij,ij->i", diff, diff)
        starts = np.flatnonzero(np.r_[True, pi[1:] != pi[:-1]])
        out[s + pi[starts]] = np.sqrt(np.minimum.reduceat(d2, starts))
    return out


def surface_distances(tris_a: np.ndarray, tris_b: np.ndarray, samples: int = SAMPLES,
                      seed: int = SEED) -> tuple[np.ndarray, np.ndarray]:
    """Distances of A's samples to B and of B's samples to A (each ``samples`` long)."""
    pa = sample_surface(tris_a, samples, seed)
    pb = sample_surface(tris_b, samples, seed + 1)
    return point_surface_distance(pa, tris_b, pb), point_surface_distance(pb, tris_a, pa)


def distance_metrics(tris_a: np.ndarray, tris_b: np.ndarray, samples: int = SAMPLES,
                     seed: int = SEED) -> dict[str, float]:
    """RMSE, Chamfer and (sampled) Hausdorff distance between two triangle surfaces, metres."""
    d_ab, d_ba = surface_distances(tris_a, tris_b, samples, seed)
    both = np.concatenate([d_ab, d_ba])
    return {
        "rmse": float(np.sqrt(np.mean(both * both))),
        "chamfer": float(0.5 * (d_ab.mean() + d_ba.mean())),
        "hausdorff": float(both.max()),
    }
