"""val3dity's point merging: each point joins the first point kept before it within the snap
tolerance (``d² < tol²`` in double precision), group by group, vectorised.

:func:`cityweaver.geometry.mesh.snap_points` / ``snap_groups`` merge on a grid (what meshes
use); :func:`snap_first` is the validator's rule, which is val3dity's ``Surface::add_point``.
"""

from __future__ import annotations

import numpy as np

from cityweaver.io.arrays import sorted_unique


def snap_first(pts: np.ndarray, group: np.ndarray, snap: float) -> tuple[np.ndarray, np.ndarray]:
    """Merge points as val3dity does, group by group: (kept points, index of each input point's
    kept point).

    Points are taken in the given order (sorted by group); a point joins the *first* point
    kept so far in its group whose squared distance to it is below ``snap²`` — computed as
    ``(dx² + dy²) + dz²`` in double precision, val3dity's ``d² < tol²`` (so two points exactly
    1 mm apart usually merge at snap 0.001, their d² being 9.99999979e-7) — else it is kept.
    Kept points come in input order. The few points with a neighbour within ``snap`` are
    resolved one by one; everything else in a few numpy calls.
    """
    n = len(pts)
    if n == 0:
        return np.zeros((0, 3)), np.zeros(0, np.int64)
    group = np.asarray(group, np.int64)
    # a point equal to an earlier one shares its fate (the first kept point within snap of
    # the one is that of the other): only the first of each set of equal points goes on
    same = _first_equal(pts, group)
    if (same != np.arange(n)).any():
        u = np.flatnonzero(same == np.arange(n))
        kept, idx = snap_first(pts[u], group[u], snap)
        where = np.empty(n, np.int64)
        where[u] = np.arange(len(u))
        return kept, idx[where[same]]
    rep = np.arange(n)
    if snap > 0 and n > 1:
        pairs = _close_pairs(pts, group, snap)
        if len(pairs):
            d = pts[pairs[:, 0]] - pts[pairs[:, 1]]
            d2 = (d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) + d[:, 2] * d[:, 2]
            pairs = pairs[d2 < snap * snap]
        if len(pairs):
            partners: dict[int, list[int]] = {}
            for i, j in pairs.tolist():
                partners.setdefault(j, []).append(i)
            for j in sorted(partners):
                live = [i for i in partners[j] if rep[i] == i]
                if live:
                    rep[j] = min(live)
    keep = rep == np.arange(n)
    return pts[keep], (np.cumsum(keep) - 1)[rep]


def _first_equal(pts: np.ndarray, group: np.ndarray) -> np.ndarray:
    """Per point, the index of the first point of its group with the very same coordinates
    (a 64-bit hash of the bits, sorted once; equality is checked, a collision stays apart)."""
    bits = np.ascontiguousarray(pts, np.float64).view(np.uint64).reshape(-1, 3)
    with np.errstate(over="ignore"):
        h = group.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)
        for k, m in enumerate((0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9, 0x27D4EB2F165667C5)):
            h = (h ^ (h >> np.uint64(31))) * np.uint64(0xBF58476D1CE4E5B9)
            h ^= bits[:, k] * np.uint64(m)
    order = np.argsort(h, kind="stable")
    hs = h[order]
    start = np.r_[True, hs[1:] != hs[:-1]]
    head = order[np.maximum.accumulate(np.where(start, np.arange(len(order)), 0))]
    equal = np.all(pts[order] == pts[head], axis=1) & (group[order] == group[head])
    out = np.arange(len(pts))
    out[order[equal]] = head[equal]
    return out


def _close_pairs(p: np.ndarray, g: np.ndarray, snap: float, cell: float = 0.05
                 ) -> np.ndarray:
    """Index pairs (i, j), i < j, of points of the same group (``g`` sorted) that share a
    grid cell of side ``cell`` once every point within ``snap`` of a cell face is also put in
    the neighbouring cell(s): every pair closer than ``snap`` is among them, and few others."""
    cell = max(cell, 4 * snap)
    change = np.empty(len(p), bool)
    change[0] = True
    np.not_equal(g[1:], g[:-1], out=change[1:])
    gid = np.cumsum(change) - 1
    lo = np.minimum.reduceat(p, np.flatnonzero(change), axis=0)
    q = (p - lo[gid]) / cell
    c = q.astype(np.int64)  # q >= 0: truncation is floor
    f = q - c
    lo_f, hi_f = f < snap / cell, f > 1 - snap / cell
    ids, cells = [np.arange(len(p))], [c]
    near = np.flatnonzero((lo_f | hi_f).any(axis=1))
    if len(near):
        step = hi_f[near].astype(np.int64) - lo_f[near].astype(np.int64)  # -1, 0 or +1
        for mask in range(1, 8):  # every non-empty subset of the axes a point is near
            axes = [k for k in range(3) if mask >> k & 1]
            sel = np.all(step[:, axes] != 0, axis=1)
            if sel.any():
                cc = c[near[sel]].copy()
                cc[:, axes] += step[sel][:, axes]
                ids.append(near[sel])
                cells.append(cc)
    idx = np.concatenate(ids)
    cc = np.concatenate(cells) + 1
    span = cc.max(axis=0) + 1
    gi = gid[idx]
    if float(gid[-1] + 1) * float(np.prod(span.astype(np.float64))) < 2.0 ** 62:
        key = ((gi * span[0] + cc[:, 0]) * span[1] + cc[:, 1]) * span[2] + cc[:, 2]
        order = np.argsort(key, kind="stable")
        ks = key[order]
        same = ks[1:] == ks[:-1]
    else:
        order = np.lexsort((cc[:, 2], cc[:, 1], cc[:, 0], gi))
        rs = np.concatenate([gi[:, None], cc], axis=1)[order]
        same = np.all(rs[1:] == rs[:-1], axis=1)
    if not same.any():
        return np.zeros((0, 2), np.int64)
    # runs of equal (group, cell): every pair within a run
    start = np.flatnonzero(np.r_[True, ~same])
    length = np.diff(np.r_[start, len(order)])
    runs = np.flatnonzero(length > 1)
    out = []
    for k in sorted_unique(length[runs]).tolist():
        s0 = start[runs[length[runs] == k]]
        a, b = np.triu_indices(k, 1)
        out.append(np.stack([idx[order[(s0[:, None] + a).ravel()]],
                             idx[order[(s0[:, None] + b).ravel()]]], axis=1))
    pairs = np.sort(np.concatenate(out), axis=1)
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    if len(pairs) > 1:
        key = pairs[:, 0] * len(p) + pairs[:, 1]
        pairs = pairs[np.unique(key, return_index=True)[1]]
    return pairs
