"""Fitting roof structures to a height map: the one place that turns heights into primitives.

Both the learned generator and the oracle ceiling use it, on different height maps: the model's
predicted map of a building, or the ground truth's own (rasterised from its LoD2 solid). The
structures tried, over the footprint's minimum rotated rectangle (its long side is u):

- one primitive over the whole outline: flat; shed falling either way along either axis; gable
  and hip (three end depths) and half-hip (two) with the ridge along either axis; pyramid;
- two levels: a main body (any of the above, over the rectangle around the largest connected
  part of the heights above an Otsu split) over a base (flat, shed or gable over the whole
  outline, fitted to the rest): a house and its porch, annex or lower wing;
- two wings (:meth:`RoofFitter.wings`, only where the outline has a concave corner): the
  footprint cut in two by a line through such a corner, square to a side of the outline
  rectangle, and a primitive over each piece: the cross-gabled and hipped roofs of L-, T- and
  U-shaped plans, which no single rectangle's roof follows.

For a given shape, heights are z = e + (r - e)·phi(x, y) with phi in [0, 1], so the eave e and
ridge r are a linear least-squares fit; every fit reports its RMSE over the footprint's pixels.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace

import numpy as np
import shapely
from scipy.ndimage import label
from shapely.geometry import MultiPolygon, Polygon
from shapely.geometry.polygon import orient

from cityweaver.geometry.roof_primitives import Primitive, Rect

MIN_RISE = 0.5        # metres: a pitched fit with less rise than this is not kept
HIP_DEPTHS = (0.6, 1.0, 1.6)  # end-plane runs of hip roofs, in half widths
HALFHIP_ETAS = (0.3, 0.6)     # where a half-hip's end plane starts, as a share of the rise
HALFHIP_DEPTH = 0.5
MIN_LEVEL_SHARE = 0.08        # each level holds at least this share of the pixels
BASE_GAIN = 0.03              # metres: a pitched base must beat a flat one by this much
TWO_LEVEL_PENALTY = 0.05      # metres of RMSE a two-primitive structure must gain to be preferred
WING_MIN = 2.0                # metres: each wing is at least this wide across the cut
CORNER_EDGE = 1.0             # metres: both edges at a concave corner at least this long
MAX_CUTS = 4                  # wing cuts tried per footprint (two per concave corner)


@dataclass(frozen=True)
class RoofFit:
    """One fitted structure: its primitives (with e and r), name and height-map RMSE."""

    rmse: float
    name: str
    prims: tuple[Primitive, ...]

    @property
    def two_level(self) -> bool:
        return self.name.startswith("2lvl-")

    @property
    def wings(self) -> bool:
        """Two primitives side by side over the two pieces of a cut footprint."""
        return self.name.startswith("wings-")

    @property
    def stepped(self) -> bool:
        """Two levels: a main on a base, or two flat wings (a stepped flat roof; two pitched
        wings are one roof whose ridges cross)."""
        return self.two_level or (self.wings and self.kind == "flat")

    @property
    def main(self) -> Primitive:
        return self.prims[-1]

    @property
    def kind(self) -> str:
        """The main primitive's kind: what the building's roof is called."""
        return self.main.kind

    @property
    def across(self) -> bool:
        """Whether the main ridge runs along the rectangle's short side."""
        core = self.name.partition("-")[2] if self.two_level or self.wings else self.name
        parts = core.split("-")
        return len(parts) > 1 and parts[1] == "short"

    def score(self) -> float:
        """RMSE with the penalty of a structure of two primitives (two levels or two wings):
        what the oracle ranks by. Rounded to a micrometre, so that two shapes describing one
        roof (an equal-pitch hip along the long side is also a steeper one across it) tie, and
        the first listed wins."""
        return round(self.rmse + (TWO_LEVEL_PENALTY if len(self.prims) > 1 else 0.0), 6)


def largest_polygon(footprint: Polygon | MultiPolygon) -> Polygon:
    if isinstance(footprint, MultiPolygon):
        return max(footprint.geoms, key=lambda g: g.area)
    return footprint


def outline_rect(footprint: Polygon) -> Rect:
    """The footprint's minimum rotated rectangle, u along its longer side."""
    xy = np.asarray(shapely.minimum_rotated_rectangle(footprint).exterior.coords)[:4]
    e1, e2 = xy[1] - xy[0], xy[2] - xy[1]
    l1, l2 = float(np.linalg.norm(e1)), float(np.linalg.norm(e2))
    if max(l1, l2) < 1e-9:
        raise ValueError("degenerate footprint")
    u = e1 / l1 if l1 >= l2 else e2 / l2
    if u[0] < 0 or (abs(u[0]) < 1e-12 and u[1] < 0):
        u = -u
    c = xy.mean(axis=0)
    return Rect(float(c[0]), float(c[1]), float(u[0]), float(u[1]), max(l1, l2) / 2,
                min(l1, l2) / 2)


def shapes(rect: Rect) -> list[tuple[str, Primitive]]:
    """Every single-primitive shape over ``rect`` at e = 0, r = 1 (so heights are phi)."""
    out = [("flat", Primitive("flat", rect, 0.0, 1.0))]
    for R, axis in ((rect, "long"), (rect.turned(), "short")):
        out.append((f"gable-{axis}", Primitive("gable", R, 0.0, 1.0)))
        out += [(f"hip-{axis}-{d}", Primitive("hip", R, 0.0, 1.0, depth=d * R.b))
                for d in HIP_DEPTHS]
        out += [(f"halfhip-{axis}-{eta}",
                 Primitive("halfhip", R, 0.0, 1.0, eta=eta, depth=HALFHIP_DEPTH * R.b))
                for eta in HALFHIP_ETAS]
        out.append((f"shed-{axis}+", Primitive("shed", R, 0.0, 1.0)))
        out.append((f"shed-{axis}-", Primitive("shed", R.flipped(), 0.0, 1.0)))
    out.append(("pyramid", Primitive("pyramid", rect, 0.0, 1.0)))
    return out


def fit_rise(phi: np.ndarray, z: np.ndarray, top: float | None = None
             ) -> tuple[float, float, float]:
    """Least squares of z = e·(1 - phi) + r·phi: (e, r, rmse); rmse inf when r < e.

    ``top``: the roof's highest point is known (the roof model predicts it): r is fixed there
    and only e is fitted (a flat roof lies at the top).
    """
    e, r, err = fit_rises(phi[None, :], z, top)
    return float(e[0]), float(r[0]), float(err[0])


def fit_rises(phi: np.ndarray, z: np.ndarray, top: float | None = None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`fit_rise` for every row of ``phi`` (S, n) at once: (e, r, rmse), each (S,).

    The two-parameter least squares is solved in closed form (its 2 x 2 normal equations), all
    shapes in one pass: per building the fits were the generator's largest cost when each
    shape went through its own ``lstsq``. A shape whose phi is constant over the pixels (a
    flat roof) is fitted at the mean height (or the top); one whose normal equations are
    singular (no pixel in its rectangle) gets an infinite error.
    """
    phi = np.asarray(phi, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    w = 1.0 - phi
    const = np.ptp(phi, axis=1) < 1e-9
    a11, a12 = np.einsum("sn,sn->s", w, w), np.einsum("sn,sn->s", w, phi)
    with np.errstate(divide="ignore", invalid="ignore"):
        if top is None:
            a22 = np.einsum("sn,sn->s", phi, phi)
            b1, b2 = w @ z, phi @ z
            det = a11 * a22 - a12 * a12
            singular = det <= 1e-12 * np.maximum(a11 * a22, 1e-300)
            e = (a22 * b1 - a12 * b2) / det
            r = (a11 * b2 - a12 * b1) / det
        else:
            singular = a11 <= 1e-12
            e = (w @ z - top * a12) / np.maximum(a11, 1e-12)
            r = np.full(len(phi), float(top))
    level = float(np.mean(z)) if top is None else float(top)
    e, r = np.where(const, level, e), np.where(const, level, r)
    res = z[None, :] - e[:, None] * w - r[:, None] * phi
    res[const] = z[None, :] - level
    err = np.sqrt(np.mean(res * res, axis=1))
    bad = ~const & (singular | (r < e) | ~np.isfinite(e) | ~np.isfinite(r))
    return e, r, np.where(bad, np.inf, err)


def _phis(rect: Rect, pts: np.ndarray, keep: Callable[[str], bool] | None = None
          ) -> tuple[list[tuple[str, Primitive]], np.ndarray]:
    """The :func:`shapes` over ``rect`` that ``keep`` admits and their phi at ``pts`` (S, k),
    -inf outside the rectangle.

    What :meth:`Primitive.height` gives shape by shape, in one pass: every shape lies over the
    same rectangle (turned or flipped), so the inside test is made once, and all planes are
    evaluated together (the per-shape calls were a large share of the generator's fits)."""
    named = [(n, p) for n, p in shapes(rect) if keep is None or keep(n)]
    if not named:
        return [], np.zeros((0, len(pts)))
    planes = [p.planes() for _, p in named]
    coef = np.zeros((len(named), max(map(len, planes)), 3))
    coef[..., 2] = np.inf  # padding planes never win the minimum
    for k, ps in enumerate(planes):
        coef[k, :len(ps)] = ps
    z = (coef[:, :, 0, None] * pts[None, None, :, 0] + coef[:, :, 1, None] * pts[None, None, :, 1]
         + coef[:, :, 2, None]).min(axis=1)
    return named, np.where(rect.contains(pts)[None], z, -np.inf)


def _fit_named(named: list[tuple[str, Primitive]], phi: np.ndarray, z: np.ndarray,
               min_rise: float, top: float | None = None
               ) -> list[tuple[float, str, Primitive, int]]:
    """(rmse, name, fitted primitive, row of phi) of each shape that fits: pitched ones need
    ``min_rise``. Outside its rectangle a shape's phi counts as 0 (its eave)."""
    if not named:
        return []
    es, rs, errs = fit_rises(np.nan_to_num(phi, neginf=0.0), z, top)
    out = []
    for k, ((name, prim), e, r, err) in enumerate(zip(named, es.tolist(), rs.tolist(),
                                                      errs.tolist(), strict=True)):
        if prim.kind != "flat" and (r - e < min_rise or not np.isfinite(err)):
            continue
        out.append((err, name, replace(prim, e=e, r=r), k))
    return out


def _lift(prim: Primitive, phi: np.ndarray) -> np.ndarray:
    """A fitted primitive's z from its phi at e = 0, r = 1 (heights are linear in e and r)."""
    with np.errstate(invalid="ignore"):
        return np.where(np.isfinite(phi), prim.e + (prim.r - prim.e) * phi, -np.inf)


class RoofFitter:
    """The fits of one height map: one-level and two-level structures, sharing the shapes'
    height functions over the footprint's pixels (computed once, not once per structure)."""

    def __init__(self, footprint: Polygon | MultiPolygon, xy: np.ndarray, mask: np.ndarray,
                 z: np.ndarray, min_rise: float = MIN_RISE, top: float | None = None) -> None:
        self.sel = mask & np.isfinite(z)
        self.xy, self.z = xy, z
        self.pts, self.zz = xy[self.sel], z[self.sel]
        self.min_rise, self.top = min_rise, top
        self.usable = int(self.sel.sum()) >= 4
        self.footprint = footprint
        self.rect0 = outline_rect(largest_polygon(footprint)) if self.usable else None
        self._outline: tuple[list[tuple[str, Primitive]], np.ndarray] | None = None

    def outline_shapes(self) -> tuple[list[tuple[str, Primitive]], np.ndarray]:
        """Every shape over the outline rectangle and its phi at the footprint's pixels."""
        if self._outline is None:
            assert self.rect0 is not None
            self._outline = _phis(self.rect0, self.pts)
        return self._outline

    def one_level(self) -> list[RoofFit]:
        """The single-primitive structures, in :func:`shapes` order."""
        if not self.usable:
            return []
        named, phi = self.outline_shapes()
        return [RoofFit(err, name, (p,))
                for err, name, p, _ in _fit_named(named, phi, self.zz, self.min_rise, self.top)]

    def at_rise(self, rise: Mapping[str, float]) -> list[RoofFit]:
        """One-level pitched structures of the kinds in ``rise`` whose ridge is at the top
        (``top``, else the highest height) and whose eaves are ``rise[kind]`` metres lower,
        whatever the heights say: the candidates of a roof the input's attributes declare
        pitched where the heights have no rise to fit (see
        :mod:`cityweaver.generate.attribute_prior`). RMSE to the heights, as the fits."""
        if not self.usable:
            return []
        named, phi = self.outline_shapes()
        r = float(self.top) if self.top is not None else float(np.max(self.zz))
        out = []
        for (name, prim), row in zip(named, phi, strict=True):
            lift = rise.get(prim.kind)
            if lift is None or lift <= 0:
                continue
            e = r - lift
            z = e + (r - e) * np.nan_to_num(row, neginf=0.0)
            out.append(RoofFit(float(np.sqrt(np.mean((z - self.zz) ** 2))), name,
                               (replace(prim, e=e, r=r),)))
        return out

    def two_levels(self, keep: Callable[[str], bool] | None = None) -> list[RoofFit]:
        """The two-level structures: a main body over the high part, a base under the rest
        (see the module docstring).

        ``keep(name)``: whether to fit the main shape ``name`` (a :func:`shapes` name) at all;
        the generator passes the shapes its ranking could still put among its candidates, so
        that a building the model calls one-level costs few two-level fits.
        """
        if not self.usable:
            return []
        thr = otsu(self.zz)
        if thr is None:
            return []
        high = np.zeros_like(self.sel)
        high[self.sel] = self.zz > thr
        high = largest_component(high)
        if high.sum() < 6 or (self.sel & ~high).sum() < 6:
            return []
        hi = high[self.sel]  # the high pixels among the footprint's
        assert self.rect0 is not None
        r1 = aligned_rect(self.xy[high], np.array([self.rect0.ux, self.rect0.uy]))
        named, phi = _phis(r1, self.pts, keep)
        mains = _fit_named(named, phi[:, hi], self.zz[hi], self.min_rise, self.top)
        if not mains:
            return []
        base, base_z = self._best_base(~hi)
        out = []
        for _err, name, main, k in mains:
            zt = np.maximum(base_z, _lift(main, phi[k]))
            out.append(RoofFit(float(np.sqrt(np.mean((zt - self.zz) ** 2))), "2lvl-" + name,
                               (base, main)))
        return out

    def wings(self, keep: Callable[[str], bool] | None = None) -> list[RoofFit]:
        """The two-wing structures (see the module docstring), for each cut of
        :func:`wing_cuts` and each main shape ``keep`` admits.

        The piece whose heights reach higher is the main wing: its shapes are fitted with the
        ridge at ``top`` like a one-level roof's; the other piece gets its best-fitting shape,
        free in height: flat beside a flat main wing, any shape beside a pitched one. Each
        primitive covers its piece's rectangle (from the piece's outline, so that together
        they cover the footprint; the narrower piece's from its whole arm, see
        :func:`_with_arm`), and the roof is their maximum.
        """
        if not self.usable or self.rect0 is None or not isinstance(self.footprint, Polygon):
            return []
        if keep is not None and not any(keep(name) for name, _ in shapes(self.rect0)):
            return []  # no main shape could rank among the candidates: skip the cuts' work
        u = np.array([self.rect0.ux, self.rect0.uy])
        out = []
        for axis, at in wing_cuts(self.footprint, u):
            side = self.pts @ axis < at
            if min(side.sum(), (~side).sum()) < max(6, MIN_LEVEL_SHARE * len(side)):
                continue
            outlines = [_outline_xy(_band(self.footprint, axis, -np.inf, at)),
                        _outline_xy(_band(self.footprint, axis, at, np.inf))]
            if min(len(o) for o in outlines) < 3:
                continue
            outlines, arm = _with_arm(self.footprint, axis, outlines)
            rects = [aligned_rect(o, u) for o in outlines]
            sels = [side, ~side]
            clear = sels[1 - arm] & ~rects[arm].contains(self.pts)  # the body beside the arm
            if clear.sum() >= 6:
                sels[1 - arm] = clear
            hi = int(np.percentile(self.zz[~side], 90) > np.percentile(self.zz[side], 90))
            named_o, phi_o = _phis(rects[1 - hi], self.pts)
            other = _fit_named(named_o, phi_o[:, sels[1 - hi]], self.zz[sels[1 - hi]],
                               self.min_rise)
            if not other:
                continue
            # beside a flat main wing only a flat one: a roof the head calls flat stays flat
            flats = [t for t in other if t[2].kind == "flat"]
            best_o = {False: min(other, key=lambda t: t[0])}
            if flats:
                best_o[True] = min(flats, key=lambda t: t[0])
            z_o = {flat: (t[2], _lift(t[2], phi_o[t[3]])) for flat, t in best_o.items()}
            named, phi = _phis(rects[hi], self.pts, keep)
            for _err, name, main, k in _fit_named(named, phi[:, sels[hi]], self.zz[sels[hi]],
                                                  self.min_rise, self.top):
                flat = main.kind == "flat"
                if flat not in z_o:
                    continue
                prim_o, zo = z_o[flat]
                zt = np.maximum(zo, _lift(main, phi[k]))
                if not np.isfinite(zt).all():
                    continue
                out.append(RoofFit(float(np.sqrt(np.mean((zt - self.zz) ** 2))),
                                   "wings-" + name, (prim_o, main)))
        return out

    def _best_base(self, low: np.ndarray) -> tuple[Primitive, np.ndarray]:
        """The base under the ``low`` pixels and its z at every footprint pixel: flat at the
        median, unless a shed or gable over the outline fits BASE_GAIN better."""
        assert self.rect0 is not None
        z = self.zz[low]
        h = float(np.median(z))
        best_err, best = float(np.sqrt(np.mean((z - h) ** 2))), Primitive("flat", self.rect0, h, h)
        best_z = np.where(self.rect0.contains(self.pts), h, -np.inf)
        named, phi = self.outline_shapes()
        rows = [k for k, (_, p) in enumerate(named) if p.kind in ("shed", "gable")]
        for err, _name, prim, k in _fit_named([named[k] for k in rows], phi[rows][:, low], z,
                                              self.min_rise):
            if err < best_err - BASE_GAIN:
                best_err, best, best_z = err, prim, _lift(prim, phi[rows[k]])
        return best, best_z


def fit_roofs(footprint: Polygon | MultiPolygon, xy: np.ndarray, mask: np.ndarray,
              z: np.ndarray, min_rise: float = MIN_RISE, top: float | None = None
              ) -> list[RoofFit]:
    """Every structure fitted to heights ``z`` (n, n) at points ``xy`` (n, n, 2), over the
    pixels of ``mask`` where z is finite; best (by :meth:`RoofFit.score`) first.

    ``top``: the roof's known highest point: the (main) roof's ridge is fixed there.
    """
    fitter = RoofFitter(footprint, xy, mask, z, min_rise, top)
    return sorted(fitter.one_level() + fitter.two_levels(), key=RoofFit.score)


def wing_cuts(footprint: Polygon, u: np.ndarray) -> list[tuple[np.ndarray, float]]:
    """(axis, offset) of the lines p·axis = offset through the footprint's concave corners,
    square to u and to its normal, that leave at least WING_MIN of the footprint on each side;
    at most MAX_CUTS, the deepest corners first. A rectangle has none."""
    ring = np.asarray(orient(footprint).exterior.coords)[:-1]
    if len(ring) < 6:
        return []
    prev, nxt = ring - np.roll(ring, 1, axis=0), np.roll(ring, -1, axis=0) - ring
    cross = prev[:, 0] * nxt[:, 1] - prev[:, 1] * nxt[:, 0]
    short = np.minimum(np.hypot(*prev.T), np.hypot(*nxt.T)) < CORNER_EDGE
    turn = cross / np.maximum(np.hypot(*prev.T) * np.hypot(*nxt.T), 1e-12)
    concave = [k for k in np.argsort(turn) if turn[k] < -0.3 and not short[k]]
    v = np.array([-u[1], u[0]])
    out: list[tuple[np.ndarray, float]] = []
    for k in concave:
        for axis in (u, v):
            s = ring @ axis
            at = float(ring[k] @ axis)
            if min(at - s.min(), s.max() - at) >= WING_MIN and \
                    not any(np.array_equal(axis, a) and abs(at - b) < 0.1 for a, b in out):
                out.append((axis, at))
    return out[:MAX_CUTS]


def _band(footprint: Polygon, axis: np.ndarray, lo: float, hi: float) -> shapely.Geometry:
    """The part of the footprint where lo < p·axis < hi (either bound may be +-inf)."""
    c = np.asarray(footprint.centroid.coords[0])
    big = 2.0 * (footprint.length + 1.0)
    mid = float(c @ axis)
    lo, hi = max(lo, mid - big), min(hi, mid + big)
    normal = np.array([-axis[1], axis[0]])
    on = c - axis * mid  # p·axis = 0 here
    corners = [on + axis * lo - normal * big, on + axis * hi - normal * big,
               on + axis * hi + normal * big, on + axis * lo + normal * big]
    # a footprint edge on the cut line comes back as a zero-width spike (or a line), which
    # would stretch the piece's rectangle: shrinking and growing by a micrometre drops it
    piece = footprint.intersection(Polygon(corners))
    return piece.buffer(-1e-6, join_style="mitre").buffer(1e-6, join_style="mitre")


def _with_arm(footprint: Polygon, axis: np.ndarray, outlines: list[np.ndarray]
              ) -> tuple[list[np.ndarray], int]:
    """The two pieces' outlines, the narrower piece (across the cut) grown into its whole arm
    (the footprint within its band across the cut), and which piece that is. An L's wing then
    reaches over the corner to the far side of the main body, where the two roofs meet in
    valleys, as built; the body is fitted to its pixels beside the arm."""
    normal = np.array([-axis[1], axis[0]])
    extent = [float(np.ptp(o @ normal)) for o in outlines]
    k = int(extent[1] < extent[0])
    t = outlines[k] @ normal
    arm = _outline_xy(_band(footprint, normal, float(t.min()), float(t.max())))
    if len(arm) >= 3:
        outlines = list(outlines)
        outlines[k] = arm
    return outlines, k


def _outline_xy(piece: shapely.Geometry) -> np.ndarray:
    """Every exterior vertex of the polygons of a cut's piece, (k, 2) (none: (0, 2))."""
    rings = [np.asarray(p.exterior.coords)[:, :2] for p in shapely.get_parts(piece)
             if isinstance(p, Polygon) and not p.is_empty]
    return np.concatenate(rings) if rings else np.zeros((0, 2))


def otsu(z: np.ndarray, bins: int = 32) -> float | None:
    """The height that best splits ``z`` into two levels (None when it is one level)."""
    if np.ptp(z) < 0.5:
        return None
    hist, edges = np.histogram(z, bins=bins)
    w = hist.astype(np.float64) / hist.sum()
    mids = (edges[:-1] + edges[1:]) / 2
    best, thr = -1.0, None
    for k in range(1, bins):
        w0, w1 = w[:k].sum(), w[k:].sum()
        if w0 < MIN_LEVEL_SHARE or w1 < MIN_LEVEL_SHARE:
            continue
        m0, m1 = (w[:k] * mids[:k]).sum() / w0, (w[k:] * mids[k:]).sum() / w1
        var = w0 * w1 * (m0 - m1) ** 2
        if var > best:
            best, thr = var, float(edges[k])
    return thr


def largest_component(mask: np.ndarray) -> np.ndarray:
    """The largest 4-connected part of a boolean image."""
    lab, n = label(mask)
    if n <= 1:
        return mask
    return np.asarray(lab == 1 + int(np.argmax(np.bincount(lab.ravel())[1:])))


def aligned_rect(pts: np.ndarray, u: np.ndarray) -> Rect:
    """The rectangle aligned with u (or its normal, whichever is longer) bounding the points."""
    v = np.array([-u[1], u[0]])
    s, t = pts @ u, pts @ v
    c = u * (s.min() + s.max()) / 2 + v * (t.min() + t.max()) / 2
    a, b = float(np.ptp(s)) / 2, float(np.ptp(t)) / 2
    if a >= b:
        return Rect(float(c[0]), float(c[1]), float(u[0]), float(u[1]), a, b)
    return Rect(float(c[0]), float(c[1]), float(v[0]), float(v[1]), b, a)


__all__ = ["RoofFit", "RoofFitter", "fit_rise", "fit_rises", "fit_roofs", "outline_rect",
           "shapes", "wing_cuts"]
