"""val3dity's shell checks (301-307, 405) of a batch of geometries, one graph for all shells.

A shell is tested only when all its polygons passed the ring and polygon checks, as in
val3dity, and gets its first error in val3dity 2.6.0's order: 301 too few polygons; 303
non-manifold (an edge with more than two faces, or a vertex where a closed fan meets another
fan) and/or 307 an edge used twice in one direction; else 305 several components; else 302
open; else 306 two of its faces intersect (:mod:`cityweaver.quality.self_intersection`); else
405 a shell oriented the wrong way (signed volume).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cityweaver.geometry.mesh import vertex_components
from cityweaver.geometry.surfaces import MULTISOLID_TYPES, SOLID_TYPES
from cityweaver.geometry.triangulate import cross
from cityweaver.quality.records import GeometryCheck
from cityweaver.quality.self_intersection import self_intersections

_SHELL_KEY = 1 << 40  # batch entry * _SHELL_KEY + solid * 100000 + shell: one key per shell


def check_shells(entries: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]],
                  outs: list[GeometryCheck], gtypes: list[str], pts: np.ndarray) -> None:
    """301, 305, 302, 303, 307, 405 per shell whose polygons are all valid, for every shell of
    every (item, faces in batch point indices, face → local polygon, bad mask) entry at once."""
    sss = [outs[i].surfaces for i, *_ in entries]
    npo = np.array([s.n_polys for s in sss])
    p_off = np.concatenate([[0], np.cumsum(npo)])
    def cat(name):
        return np.concatenate([getattr(s, name) for s in sss])
    psolid, pshell = cat("poly_solid"), cat("poly_shell")
    key = np.repeat(np.arange(len(sss)), npo) * _SHELL_KEY + psolid * 100000 + pshell
    keys, p0, shell_of_poly = np.unique(key, return_index=True, return_inverse=True)
    shell_of_poly = shell_of_poly.reshape(-1)
    n_sh = len(keys)
    entry = keys // _SHELL_KEY
    gt = [gtypes[entries[k][0]] for k in entry.tolist()]
    is_solid = np.array([g in SOLID_TYPES + MULTISOLID_TYPES for g in gt], bool)
    bad = np.concatenate([e[3] for e in entries])
    shell_bad = np.bincount(shell_of_poly[bad], minlength=n_sh) > 0
    n_poly_sh = np.bincount(shell_of_poly, minlength=n_sh)
    few = ~shell_bad & is_solid & (n_poly_sh < 4)
    active = ~shell_bad & ~few
    f = np.concatenate([e[1] for e in entries])
    fp = np.concatenate([e[2] + o for e, o in zip(entries, p_off, strict=False)])
    fs = shell_of_poly[fp]
    keep = active[fs]
    t = _topology(pts, f[keep], fs[keep], n_sh)
    # exterior shells (index 0) must enclose a positive volume, interior ones a negative one
    t["wrong"] = np.where(pshell[p0] == 0, t["vol"] < 0, t["vol"] > 0)
    n_faces = np.bincount(fs[keep], minlength=n_sh)
    topo_bad = ((n_faces == 0) | (t["n_comp"] > 1) | (is_solid & (t["open"] > 0))
                | (t["many"] > 0) | t["pinch"] | (t["n307"] > 0))
    # 306 is tested, as in val3dity, on the shells that are 2-manifold, connected and closed
    t["n306"], t["at306"] = _self_intersections(pts, f, fs, fp, active & ~topo_bad)
    report = few | (active & (topo_bad | (t["n306"] > 0) | t["wrong"]))
    for s in np.flatnonzero(report).tolist():
        out, q = outs[entries[int(entry[s])][0]], int(p0[s])
        label = (f"solid={int(psolid[q])}|shell={int(pshell[q])}" if gt[s] in MULTISOLID_TYPES
                 else f"shell={int(pshell[q])}")
        if few[s]:
            out.add(301, label, f"{int(n_poly_sh[s])} polygons")
        elif n_faces[s] == 0:
            out.add(902, label, "shell without usable polygons")
        else:
            _shell_errors(out, label, {k: v[s] for k, v in t.items()}, bool(is_solid[s]),
                          int(pshell[q]))


def _shell_errors(out: GeometryCheck, label: str, t: dict[str, Any], is_solid: bool,
                  shell_index: int) -> None:
    """The first shell error of one shell, from its :func:`_topology` row, in val3dity's
    order: 303 and/or 307 (the faces do not make a 2-manifold; val3dity's construction of the
    shell reports each face it cannot add, then stops), else 305, else 302 (solids), else 306,
    else 405 (solids)."""
    # a vertex where separate fans meet: in a solid's shell when one of them is closed
    # (val3dity's shell construction cannot add a face at a vertex whose disk is complete);
    # two open fans — where two holes touch — it accepts and reports the holes (302). In a
    # CompositeSurface always, as val3dity's border test does.
    nm = t["many"] > 0 or (t["pinch_closed"] if is_solid else t["pinch"])
    if nm:
        out.add(303, label, f"{int(t['many'])} edges with > 2 faces or a vertex "
                "where separate fans meet")
    if t["n307"] > 0:
        out.add(307, label, f"{int(t['n307'])} edges used twice in the same direction")
    if nm or t["n307"] > 0:
        return
    if t["n_comp"] > 1:
        out.add(305, label, f"{int(t['n_comp'])} connected components")
    elif is_solid and t["open"] > 0:
        out.add(302, label, f"{int(t['open'])} edges with one face")
    elif t["n306"] > 0:
        x, y, z = (float(c) for c in t["at306"])
        out.add(306, label, f"{int(t['n306'])} pairs of triangles intersect, one of them "
                f"near ({x:.3f}, {y:.3f}, {z:.3f})")
    elif is_solid and t["wrong"]:
        vol = float(t["vol"])
        out.add(405, label, f"signed volume {vol:.3f}: normals point "
                f"{'inwards' if shell_index == 0 else 'outwards'}")


def _self_intersections(pts: np.ndarray, f: np.ndarray, fs: np.ndarray, fp: np.ndarray,
                        tested: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per shell, the pairs of intersecting triangles (306) among the ``tested`` shells, and
    the centroid of one triangle of such a pair (as val3dity, an approximate location)."""
    keep = tested[fs]
    faces = f[keep]
    count, first = self_intersections(pts, faces, fs[keep], fp[keep], len(tested))
    at = np.zeros((len(tested), 3))
    has = first >= 0
    at[has] = pts[faces[first[has]]].mean(axis=1)
    return count, at


def _topology(pts: np.ndarray, f: np.ndarray, fs: np.ndarray, n_sh: int) -> dict[str, Any]:
    """Per shell: connected components, open / over-used edges, non-manifold vertices, edges
    used twice in one direction, signed volume (405 when its sign is wrong).

    Each shell gets its own vertex nodes (a point shared by two shells is two nodes), so all
    shells are one graph whose components and edge counts never mix shells.
    """
    if len(f) == 0:
        z = np.zeros(n_sh, np.int64)
        return {"n_comp": z, "open": z, "many": z, "pinch": z > 0, "pinch_closed": z > 0,
                "n307": z, "vol": z * 0.0}
    n = len(pts) + 1
    nodes, node_of = np.unique(fs[:, None] * n + f, return_inverse=True)
    node_shell = nodes // n
    fn = node_of.reshape(-1, 3)
    nn = len(nodes) + 1
    e = np.stack([fn[:, [0, 1]], fn[:, [1, 2]], fn[:, [2, 0]]], axis=1).reshape(-1, 2)
    lo, hi = np.minimum(e[:, 0], e[:, 1]), np.maximum(e[:, 0], e[:, 1])
    uniq, inv, cnt = np.unique(lo * nn + hi, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    edges = np.stack([uniq // nn, uniq % nn], axis=1)
    edge_shell = node_shell[edges[:, 0]]
    comp = vertex_components(len(nodes), edges)
    n_comp = np.bincount(node_shell[comp == np.arange(len(nodes))], minlength=n_sh)
    n_open = np.bincount(edge_shell, cnt == 1, n_sh).astype(np.int64)
    many = np.bincount(edge_shell, cnt > 2, n_sh).astype(np.int64)
    pinch, pinch_closed = _non_manifold_shells(fn, edges, inv, cnt, node_shell, n_sh)
    fwd = np.bincount(inv, weights=(e[:, 0] == lo).astype(np.int64), minlength=len(uniq))
    n307 = np.bincount(edge_shell, (cnt == 2) & (fwd != 1), n_sh).astype(np.int64)
    vol = _signed_volumes(pts, f, fs, n_sh)
    return {"n_comp": n_comp, "open": n_open, "many": many, "pinch": pinch,
            "pinch_closed": pinch_closed, "n307": n307, "vol": vol}


def _signed_volumes(pts: np.ndarray, f: np.ndarray, fs: np.ndarray, n_sh: int) -> np.ndarray:
    """Signed volume of every shell (divergence theorem about the mean of its first corners)."""
    a, b, c = pts[f[:, 0]], pts[f[:, 1]], pts[f[:, 2]]
    cnt = np.maximum(np.bincount(fs, minlength=n_sh), 1)
    m = np.stack([np.bincount(fs, a[:, k], n_sh) for k in range(3)], axis=1) / cnt[:, None]
    mf = m[fs]
    return np.bincount(fs, np.einsum("ij,ij->i", a - mf, cross(b - mf, c - mf)), n_sh) / 6


def _non_manifold_shells(f: np.ndarray, edges: np.ndarray, inv: np.ndarray, cnt: np.ndarray,
                         node_shell: np.ndarray, n_sh: int) -> tuple[np.ndarray, np.ndarray]:
    """Per shell, whether some vertex has incident faces forming more than one fan, and
    whether one of those fans is closed (``cnt``: faces per edge).

    The link of vertex v in face (v, a, b) is the edge (v,a)-(v,b); fans are the components of
    that link graph. A node (v, a) is the undirected mesh edge v-a seen from v, so it is
    numbered 2 * edge + (v is the edge's larger end) without another np.unique; every link
    component has exactly one root (label == own index), so fans per vertex = roots per owner.
    """
    inv3 = inv.reshape(-1, 3)
    nxt, prv = f[:, [1, 2, 0]], f[:, [2, 0, 1]]
    node_a = (2 * inv3 + (f > nxt)).reshape(-1)
    node_b = (2 * inv3[:, [2, 0, 1]] + (f > prv)).reshape(-1)
    lab = vertex_components(2 * len(edges), np.stack([node_a, node_b], axis=1))
    used = np.zeros(2 * len(edges), bool)
    used[node_a] = used[node_b] = True
    roots = np.flatnonzero(used & (lab == np.arange(len(lab))))
    owner = edges.reshape(-1)[roots]
    n_fans = np.bincount(owner, minlength=len(node_shell))
    multi = np.flatnonzero(n_fans > 1)
    # a fan is closed (a whole disk round its vertex) when each of its edges has two faces
    open_node = used & (np.repeat(cnt, 2) < 2)
    fan_open = np.zeros(len(lab), bool)
    fan_open[lab[open_node]] = True
    closed_fan_at = np.zeros(len(node_shell), bool)
    closed_fan_at[owner[~fan_open[roots]]] = True
    any_multi = np.bincount(node_shell[multi], minlength=n_sh) > 0
    with_closed = np.bincount(node_shell[multi[closed_fan_at[multi]]], minlength=n_sh) > 0
    return any_multi, with_closed
