"""Rasterising triangles from above: which triangle is highest at each pixel, and its height.

The stand-in orthophotos (:mod:`cityweaver.imagery.render`) and the roof height maps the roof
model learns from (:func:`surface_heights`) both need this, vectorised: no Python loop over
triangles, candidate pixels enumerated in bounded chunks.
"""

from __future__ import annotations

import numpy as np

CHUNK = 1 << 22  # candidate pixels per rasterisation step (bounds memory)


def zbuffer(uv: np.ndarray, z: np.ndarray, height: int, width: int,
            chunk: int = CHUNK) -> np.ndarray:
    """Index of the highest triangle covering each pixel centre, -1 where none (h, w) int32.

    ``uv`` (k, 3, 2) continuous pixel coordinates, ``z`` (k, 3) heights. Candidate pixels of
    each triangle's bounding box are enumerated in chunks, tested with barycentric
    coordinates, and reduced to the maximum height per pixel.
    """
    best_z = np.full(height * width, -np.inf, dtype=np.float64)
    best_t = np.full(height * width, -1, dtype=np.int32)
    if not len(uv):
        return best_t.reshape(height, width)
    u, v = uv[..., 0], uv[..., 1]
    i0 = np.clip(np.ceil(u.min(1) - 0.5), 0, width).astype(np.int64)
    i1 = np.clip(np.floor(u.max(1) - 0.5), -1, width - 1).astype(np.int64)
    j0 = np.clip(np.ceil(v.min(1) - 0.5), 0, height).astype(np.int64)
    j1 = np.clip(np.floor(v.max(1) - 0.5), -1, height - 1).astype(np.int64)
    ni, nj = i1 - i0 + 1, j1 - j0 + 1
    area2 = (u[:, 1] - u[:, 0]) * (v[:, 2] - v[:, 0]) - (u[:, 2] - u[:, 0]) * (v[:, 1] - v[:, 0])
    count = np.where((ni > 0) & (nj > 0) & (np.abs(area2) > 1e-12), ni * nj, 0)
    bounds = _chunks(count, chunk)
    for a, b in bounds:
        _raster_chunk(a, b, count, i0, j0, ni, uv, z, area2, width, best_z, best_t)
    return best_t.reshape(height, width)


def _chunks(count: np.ndarray, chunk: int) -> list[tuple[int, int]]:
    cum = np.cumsum(count)
    out, a = [], 0
    while a < len(count):
        base = cum[a - 1] if a else 0
        b = int(np.searchsorted(cum, base + chunk, side="right"))
        b = max(b, a + 1)
        out.append((a, b))
        a = b
    return out


def _raster_chunk(a: int, b: int, count: np.ndarray, i0: np.ndarray, j0: np.ndarray,
                  ni: np.ndarray, uv: np.ndarray, z: np.ndarray, area2: np.ndarray,
                  width: int, best_z: np.ndarray, best_t: np.ndarray) -> None:
    n = count[a:b]
    total = int(n.sum())
    if total == 0:
        return
    t = np.repeat(np.arange(a, b), n)
    start = np.cumsum(n) - n
    r = np.arange(total) - np.repeat(start, n)
    px = i0[t] + r % ni[t]
    py = j0[t] + r // ni[t]
    cx, cy = px + 0.5, py + 0.5
    u, v = uv[t, :, 0], uv[t, :, 1]
    w1 = ((cx - u[:, 0]) * (v[:, 2] - v[:, 0]) - (u[:, 2] - u[:, 0]) * (cy - v[:, 0])) / area2[t]
    w2 = ((u[:, 1] - u[:, 0]) * (cy - v[:, 0]) - (cx - u[:, 0]) * (v[:, 1] - v[:, 0])) / area2[t]
    w0 = 1.0 - w1 - w2
    eps = -1e-9
    inside = (w0 >= eps) & (w1 >= eps) & (w2 >= eps)
    t, px, py = t[inside], px[inside], py[inside]
    zt = z[t]
    zz = w0[inside] * zt[:, 0] + w1[inside] * zt[:, 1] + w2[inside] * zt[:, 2]
    pid = py * width + px
    order = np.lexsort((zz, pid))
    ps = pid[order]
    last = np.ones(len(ps), dtype=bool)
    last[:-1] = ps[1:] != ps[:-1]
    sel = order[last]
    p, zs = pid[sel], zz[sel]
    better = zs > best_z[p]
    best_z[p[better]] = zs[better]
    best_t[p[better]] = t[sel][better]


def plane_coefficients(tris: np.ndarray) -> np.ndarray:
    """(k, 3) coefficients of z = a·x + b·y + c of each triangle (k, 3, 3) (vertical: huge)."""
    p0 = tris[:, 0]
    n = np.cross(tris[:, 1] - p0, tris[:, 2] - p0)
    nz = np.where(np.abs(n[:, 2]) > 1e-12, n[:, 2], 1e-12)
    a, b = -n[:, 0] / nz, -n[:, 1] / nz
    return np.stack([a, b, p0[:, 2] - a * p0[:, 0] - b * p0[:, 1]], axis=1)


def surface_heights(tris: np.ndarray, x0: float, y1: float, pixel: float, size: int,
                    min_abs_nz: float = 0.02) -> np.ndarray:
    """(size, size) height of the highest non-vertical triangle at each pixel centre of the
    north-up square window whose north-west corner is (x0, y1), NaN where there is none."""
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    up = np.abs(n[:, 2]) > min_abs_nz * np.linalg.norm(n, axis=1)
    tris = tris[up]
    uv = np.stack([(tris[..., 0] - x0) / pixel, (y1 - tris[..., 1]) / pixel], axis=-1)
    top = zbuffer(uv, tris[..., 2], size, size)
    z = np.full((size, size), np.nan)
    hit = top >= 0
    if hit.any():
        rows, cols = np.nonzero(hit)
        coef = plane_coefficients(tris)[top[hit]]
        px, py = x0 + (cols + 0.5) * pixel, y1 - (rows + 0.5) * pixel
        z[hit] = coef[:, 0] * px + coef[:, 1] * py + coef[:, 2]
    return z


__all__ = ["CHUNK", "plane_coefficients", "surface_heights", "zbuffer"]
