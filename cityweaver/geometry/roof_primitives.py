"""Roof primitives over oriented rectangles, and the cells their union makes over a footprint.

A primitive is a concave roof (the minimum of a few planes) over an oriented rectangle: flat,
shed, gable, hip, half-hip and pyramid roofs are all of this form. A building's roof is the
maximum of its primitives, each counted only inside its own rectangle: a main body over a lower
base makes the stepped roofs of a house with its porch or annex, a lower flat primitive beside
a higher one a stepped flat roof. :func:`roof_cells` turns that function into (polygon, plane)
cells over the footprint, the input of :func:`cityweaver.geometry.roof_solid.solid_from_cells`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import Polygon

from cityweaver.geometry.roof_solid import Cell, Plane

KINDS = ("flat", "shed", "gable", "hip", "pyramid", "halfhip")
PAD = 0.01        # metres: a primitive reaches this far beyond its rectangle (see _rect_xy)
NODE_GRID = 1e-6  # metres: the precision the arrangement is noded at
PLANE_EPS = 1e-9


@dataclass(frozen=True)
class Rect:
    """An oriented rectangle: centre, unit axis ``u`` (the ridge direction), half sizes."""

    cx: float
    cy: float
    ux: float
    uy: float
    a: float  # half length along u
    b: float  # half width along v = (-uy, ux)

    def corners(self, pad: float = 0.0) -> np.ndarray:
        """(4, 2) counter-clockwise, grown by ``pad`` on every side."""
        u, v = np.array([self.ux, self.uy]), np.array([-self.uy, self.ux])
        c, a, b = np.array([self.cx, self.cy]), self.a + pad, self.b + pad
        return np.array([c + su * a * u + sv * b * v
                         for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1))])

    def local(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(s, t): coordinates along u and v relative to the centre."""
        dx, dy = xy[..., 0] - self.cx, xy[..., 1] - self.cy
        return dx * self.ux + dy * self.uy, -dx * self.uy + dy * self.ux

    def contains(self, xy: np.ndarray, pad: float = PAD) -> np.ndarray:
        s, t = self.local(xy)
        return np.asarray((np.abs(s) <= self.a + pad) & (np.abs(t) <= self.b + pad))

    def turned(self) -> Rect:
        """The same rectangle with its axes swapped (the ridge across)."""
        return Rect(self.cx, self.cy, -self.uy, self.ux, self.b, self.a)

    def flipped(self) -> Rect:
        """The same rectangle with u reversed (a shed falling the other way)."""
        return Rect(self.cx, self.cy, -self.ux, -self.uy, self.a, self.b)


@dataclass(frozen=True)
class Primitive:
    """A concave roof over ``rect`` with eave height ``e`` and ridge height ``r`` (absolute z).

    ``kind`` picks the planes: flat (z = r), shed (rising across the rectangle from its -v side
    at e to its +v side at r), gable (ridge along u), hip / halfhip / pyramid (the gable's
    planes plus two end planes rising from the u ends, starting at e + eta·(r - e) and reaching
    r after ``depth``; a pyramid's depth is the half length).
    """

    kind: str
    rect: Rect
    e: float
    r: float
    eta: float = 0.0
    depth: float | None = None  # end-plane run; None = the half width b (equal pitch)

    def planes(self) -> list[Plane]:
        """(a, b, c) of each plane z = a·x + b·y + c; the roof is their minimum."""
        R = self.rect
        u, v = np.array([R.ux, R.uy]), np.array([-R.uy, R.ux])
        c0 = np.array([R.cx, R.cy])
        rise = self.r - self.e

        def plane(z0: float, grad: np.ndarray) -> Plane:  # z = z0 + grad·(p - c0)
            return float(grad[0]), float(grad[1]), float(z0 - grad @ c0)

        if self.kind == "flat" or rise <= 0:
            return [plane(self.r, np.zeros(2))]
        if self.kind == "shed":
            return [plane((self.e + self.r) / 2, v * rise / (2 * R.b))]
        out = [plane(self.r, -v * rise / R.b), plane(self.r, v * rise / R.b)]
        if self.kind == "gable":
            return out
        d = R.a if self.kind == "pyramid" else (R.b if self.depth is None else self.depth)
        d = max(d, 1e-3)
        eta = self.eta if self.kind == "halfhip" else 0.0
        z_centre = self.e + rise * (eta + R.a / d)  # z = e + rise·(eta + (a - |s|)/d)
        return [*out, plane(z_centre, -u * rise / d), plane(z_centre, u * rise / d)]

    def height(self, xy: np.ndarray) -> np.ndarray:
        """The roof's z at points (..., 2); -inf outside the rectangle."""
        P = np.asarray(self.planes())
        z = (xy[..., 0, None] * P[:, 0] + xy[..., 1, None] * P[:, 1] + P[:, 2]).min(axis=-1)
        return np.where(self.rect.contains(xy), z, -np.inf)


def roof_function(prims: list[Primitive], xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(z, index of the winning plane in the primitives' concatenated planes) at points (k, 2).

    Outside every rectangle z is -inf. Ties go to the earlier primitive.
    """
    zs, ids = [], []
    n = 0
    for prim in prims:
        planes = prim.planes()
        pz = np.stack([a * xy[:, 0] + b * xy[:, 1] + c for a, b, c in planes])
        j = np.argmin(pz, axis=0)
        zs.append(np.where(prim.rect.contains(xy), pz[j, np.arange(len(xy))], -np.inf))
        ids.append(n + j)
        n += len(planes)
    zs_a, ids_a = np.stack(zs), np.stack(ids)
    win = np.argmax(zs_a, axis=0)
    k = np.arange(len(xy))
    return zs_a[win, k], ids_a[win, k]


def roof_cells(footprint: Polygon, prims: list[Primitive]) -> list[Cell]:
    """The cells of max over primitives of (min over each primitive's planes), on the footprint.

    The cells are the faces of the arrangement of the footprint's boundary, each plane's region
    (where it is its primitive's lowest), and the lines where planes of different primitives
    meet on top; each face takes the plane that wins at an interior point. Faces outside every
    rectangle are left out, so the primitives should cover the footprint.
    """
    planes: list[Plane] = []
    regions: list[np.ndarray] = []
    owner: list[int] = []
    lines: list[shapely.Geometry] = [footprint.boundary]
    for i, prim in enumerate(prims):
        ps = prim.planes()
        for j, plane in enumerate(ps):
            reg = _region(prim.rect, ps, j)
            planes.append(plane)
            regions.append(reg)
            owner.append(i)
            if len(reg) >= 3:
                lines.append(shapely.LinearRing(reg))
    for p in range(len(planes)):
        for q in range(p + 1, len(planes)):
            if owner[p] != owner[q]:
                seg = _line_segment(planes[p], planes[q], _clip_convex(regions[p], regions[q]))
                if seg is not None:
                    lines += _on_top(seg, planes[p], prims)
    # a micrometre grid makes the shared boundaries of regions clipped one by one coincide
    noded = shapely.union_all(lines, grid_size=NODE_GRID)
    faces = [f for f in shapely.get_parts(shapely.polygonize([noded]))
             if f.area > 1e-6 and footprint.contains(f.representative_point())]
    if not faces:
        return []
    probe = np.array([f.representative_point().coords[0] for f in faces])
    z, win = roof_function(prims, probe)
    return [Cell(f, planes[w]) for f, w, zz in zip(faces, win, z, strict=True) if np.isfinite(zz)]


def _clip(poly: np.ndarray, a: float, b: float, c: float) -> np.ndarray:
    """Convex polygon (k, 2) clipped to the half-plane a·x + b·y + c <= 0."""
    if not len(poly):
        return poly
    # plain floats: the polygons have a handful of corners, where numpy's per-call cost rules
    pts = poly.tolist()
    s = [x * a + y * b + c for x, y in pts]
    out = []
    for k, (p, sp) in enumerate(zip(pts, s, strict=True)):
        q, sq = pts[k + 1 - len(pts)], s[k + 1 - len(pts)]
        if sp <= 0:
            out.append(p)
        if (sp < 0 < sq) or (sq < 0 < sp):
            t = sp / (sp - sq)
            out.append([p[0] + (q[0] - p[0]) * t, p[1] + (q[1] - p[1]) * t])
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)


def _clip_convex(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Intersection of two convex counter-clockwise polygons (k, 2)."""
    out = a
    for k in range(len(b)):
        p, q = b[k], b[(k + 1) % len(b)]
        d = q - p  # inside = left of p→q
        out = _clip(out, d[1], -d[0], -(d[1] * p[0] - d[0] * p[1]))
        if len(out) < 3:
            return np.zeros((0, 2))
    return out


def _region(rect: Rect, planes: list[Plane], j: int) -> np.ndarray:
    """Where plane j is the lowest of ``planes`` in the rectangle grown by PAD (convex).

    The padding keeps a footprint edge on the rectangle's side from running within rounding
    error of a cell boundary, which noding would cut into slivers.
    """
    poly = rect.corners(PAD)
    aj, bj, cj = planes[j]
    for k, (ak, bk, ck) in enumerate(planes):
        if k != j:
            poly = _clip(poly, aj - ak, bj - bk, cj - ck)  # P_j - P_k <= 0
    return poly


def _line_segment(p: Plane, q: Plane, region: np.ndarray) -> shapely.LineString | None:
    """The part of the line where planes p and q are equal that lies in a convex region."""
    da, db, dc = p[0] - q[0], p[1] - q[1], p[2] - q[2]
    norm = math.hypot(da, db)
    if norm < PLANE_EPS or len(region) < 3:
        return None
    on = _clip(_clip(region, da, db, dc), -da, -db, -dc)
    if len(on) < 2:
        return None
    t = on @ (np.array([-db, da]) / norm)
    a, b = on[int(np.argmin(t))], on[int(np.argmax(t))]
    if np.hypot(*(b - a)) < 1e-6:
        return None
    return shapely.LineString([a, b])


def _on_top(seg: shapely.LineString, plane: Plane, prims: list[Primitive],
            samples: int = 33) -> list[shapely.LineString]:
    """The parts of an equality segment where its planes are the roof (not below another
    primitive): only those are roof edges; the rest would dangle inside faces."""
    a, b = np.asarray(seg.coords[0]), np.asarray(seg.coords[-1])
    t = np.linspace(0.0, 1.0, samples)
    pts = a[None] + t[:, None] * (b - a)[None]
    z, _ = roof_function(prims, pts)
    pz = plane[0] * pts[:, 0] + plane[1] * pts[:, 1] + plane[2]
    on = np.abs(z - pz) < 1e-6 * max(1.0, float(np.abs(pz).max()))
    out, start = [], None
    for k in range(samples + 1):
        if k < samples and on[k]:
            start = k if start is None else start
        elif start is not None:  # the true ends lie between samples: keep the neighbours
            lo = t[start - 1] if start > 0 else 0.0
            hi = t[k] if k < samples else 1.0
            out.append(shapely.LineString([a + lo * (b - a), a + hi * (b - a)]))
            start = None
    return out


__all__ = ["KINDS", "Primitive", "Rect", "roof_cells", "roof_function"]
