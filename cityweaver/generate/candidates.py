"""A model candidate's triangles → a closed shell on the building's exact footprint.

Decoded tokens are triangles in metres at the building's place, quantised to the tokenizer's
bins. :func:`shell_from_candidate` puts them on the input footprint (vertices within one
quantisation step of a footprint corner, edge or the ground are moved onto it), rejects a
candidate that cannot close the floor (:func:`encloses_floor`), merges coplanar triangles and
closes T-junctions. :func:`snap_step` is that step: the tokenizer's bin size in the box the
candidate was decoded with, plus a tenth for the rounding at a bin's edge.
"""

from __future__ import annotations

import mapbox_earcut as earcut
import numpy as np

from cityweaver.data.tokenizer import MeshTokenizer, NormBox
from cityweaver.geometry.extrude import floor
from cityweaver.geometry.footprint import clean_footprint
from cityweaver.geometry.mesh import classify_polygons
from cityweaver.geometry.shell import Shell, compact, fix_t_junctions, shell_from_triangles
from cityweaver.geometry.surfaces import SURFACE_GROUND
from cityweaver.geometry.targets import BuildingInput

SNAP_SLACK = 1.1  # snapping tolerance / quantisation step: a bin and a tenth


def snap_step(tokenizer: MeshTokenizer, b: BuildingInput) -> np.ndarray:
    """Snapping tolerance per axis (metres) for the candidates of building ``b``: the bin size
    of the box its prompt was encoded in (footprint bounds, ground to height)."""
    footprint, ground_z, height = b.usable()
    x0, y0, x1, y1 = footprint.bounds
    box = NormBox.from_footprint(np.array([[x0, y0], [x1, y1]]), ground_z, height)
    return SNAP_SLACK * tokenizer.bin_size(box)


def shell_from_candidate(tris: np.ndarray, b: BuildingInput, step: np.ndarray) -> Shell | None:
    """Generated triangles (k, 3, 3) → a shell on the exact footprint, None when they cannot
    close it (:func:`encloses_floor`; checked before the costly merging).

    The floor is the input footprint itself (not the quantised prompt); generated vertices
    within one quantisation step of a footprint corner or of the ground are moved onto it,
    generated downward faces at ground level are dropped (the floor is already there), the
    rest is typed by the geometry module's semantics-free rule (walls = faces touching the
    ground ring, not "vertical faces"), coplanar same-type triangles are merged and
    T-junctions closed.
    """
    footprint, ground_z, _ = b.usable()
    poly = clean_footprint(footprint)
    ring = np.asarray(poly.exterior.coords)[:-1, :2]
    v = snap_to_footprint(tris.reshape(-1, 3), ring, ground_z, xy_tol=float(step[:2].max()),
                          z_tol=float(step[2]))
    floor_shell = floor(poly, ground_z)
    nf = len(floor_shell.vertices)
    verts = np.vstack([floor_shell.vertices, v])
    gen_faces = np.arange(len(v)).reshape(-1, 3) + nf
    ftris = _fan(floor_shell)
    faces = np.vstack([ftris, gen_faces])
    ftype = classify_polygons(verts, faces, np.arange(len(faces)), len(faces))
    keep = ftype[len(ftris):] != SURFACE_GROUND
    if not encloses_floor(verts, gen_faces[keep], poly.area):
        return None
    merged = shell_from_triangles(verts, gen_faces[keep], ftype[len(ftris):][keep])
    # the exact floor polygon, welded onto the merged shell's vertices
    shell = Shell(np.vstack([merged.vertices, floor_shell.vertices]), merged.polygons,
                  merged.types)
    base = len(merged.vertices)
    shell.add([[i + base for i in r] for r in floor_shell.polygons[0]], SURFACE_GROUND)
    return fix_t_junctions(compact(shell))


FLUX_TOL = 1e-6  # relative; closed dataset decodes stay below 5e-11


def encloses_floor(vertices: np.ndarray, faces: np.ndarray, floor_area: float) -> bool:
    """Whether outward triangles can close a solid over a floor of ``floor_area`` m².

    Over a closed surface the signed areas projected on the xy plane cancel (the divergence
    theorem for the field (0, 0, 1)); the floor faces down, so the other faces must add up to
    +floor_area whatever their connectivity or T-junctions. A cheap necessary condition: it
    rejects nearly every candidate of an undertrained model before merging and validation.
    """
    t = vertices[faces]
    d1, d2 = t[:, 1, :2] - t[:, 0, :2], t[:, 2, :2] - t[:, 0, :2]
    area = 0.5 * float((d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]).sum())
    return abs(area - floor_area) <= FLUX_TOL * max(floor_area, 1.0)


def _fan(floor: Shell) -> np.ndarray:
    """Triangles of the floor polygon (earcut with holes), for classification only."""
    rings = floor.polygons[0]
    ids = np.concatenate([np.asarray(r) for r in rings])
    ends = np.cumsum([len(r) for r in rings]).astype(np.uint32)
    tri = earcut.triangulate_float64(floor.vertices[ids, :2], ends).reshape(-1, 3)
    return ids[tri][:, ::-1]  # facing down like the floor polygon


def snap_to_footprint(vertices: np.ndarray, footprint_xy: np.ndarray, ground_z: float,
                      xy_tol: float, z_tol: float) -> np.ndarray:
    """Move vertices onto the exact footprint corners and the ground plane.

    ``footprint_xy`` (k, 2) are the footprint's ring vertices. A vertex within ``xy_tol`` of
    a corner takes that corner's x, y; a vertex within ``z_tol`` of the ground takes ground_z.
    The tolerances are the tokenizer's quantisation step, so only rounding noise is removed.
    """
    v = np.array(vertices, dtype=np.float64, copy=True).reshape(-1, 3)
    if len(v) and len(footprint_xy):
        d = np.linalg.norm(v[:, None, :2] - footprint_xy[None, :, :2], axis=2)
        near = d.argmin(axis=1)
        hit = d[np.arange(len(v)), near] <= xy_tol
        v[hit, :2] = footprint_xy[near[hit], :2]
        rest = np.flatnonzero(~hit)
        if len(rest):
            v[rest, :2] = _onto_edges(v[rest, :2], footprint_xy[:, :2], xy_tol)
    low = np.abs(v[:, 2] - ground_z) <= z_tol
    v[low, 2] = ground_z
    return v


def _onto_edges(xy: np.ndarray, ring: np.ndarray, tol: float) -> np.ndarray:
    """Points within ``tol`` of a ring edge projected onto it (walls stand on the footprint)."""
    a = ring
    d = np.roll(ring, -1, axis=0) - ring
    len2 = np.maximum((d * d).sum(axis=1), 1e-18)
    t = np.clip(((xy[:, None, :] - a[None]) * d[None]).sum(axis=2) / len2, 0.0, 1.0)
    proj = a[None] + t[..., None] * d[None]
    dist = np.linalg.norm(xy[:, None, :] - proj, axis=2)
    k = dist.argmin(axis=1)
    rows = np.arange(len(xy))
    out = xy.copy()
    near = dist[rows, k] <= tol
    out[near] = proj[rows[near], k[near]]
    return out
