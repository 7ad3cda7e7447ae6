"""Fitting roof structures to a height map: the one place that turns heights into primitives.

Both the learned generator and the oracle ceiling use it, on different height maps: the model's
predicted map of a building, or the ground truth's own (rasterised from its LoD2 solid). The
structures tried, over the footprint's minimum rotated rectangle (its long side is u):

- one primitive over the whole outline: flat; shed falling either way along either axis; gable
  and hip (three end depths) and half-hip (two) with the ridge along either axis; pyramid;
- two levels: a main body (any of the above, over the rectangle around the largest connected
  part of the heights above an Otsu split) over a base (flat, shed or gable over the whole
  outline, fitted to the rest): a house and its porch, annex or lower wing.

For a given shape, heights are z = e + (r - e)·phi(x, y) with phi in [0, 1], so the eave e and
ridge r are a linear least-squares fit; every fit reports its RMSE over the footprint's pixels.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import shapely
from scipy.ndimage import label
from shapely.geometry import MultiPolygon, Polygon

from cityweaver.geometry.roof_primitives import Primitive, Rect, roof_function

MIN_RISE = 0.5        # metres: a pitched fit with less rise than this is not kept
HIP_DEPTHS = (0.6, 1.0, 1.6)  # end-plane runs of hip roofs, in half widths
HALFHIP_ETAS = (0.3, 0.6)     # where a half-hip's end plane starts, as a share of the rise
HALFHIP_DEPTH = 0.5
MIN_LEVEL_SHARE = 0.08        # each level holds at least this share of the pixels
BASE_GAIN = 0.03              # metres: a pitched base must beat a flat one by this much
TWO_LEVEL_PENALTY = 0.05      # metres of RMSE a two-level structure must gain to be preferred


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
    def main(self) -> Primitive:
        return self.prims[-1]

    @property
    def kind(self) -> str:
        """The main primitive's kind: what the building's roof is called."""
        return self.main.kind

    @property
    def across(self) -> bool:
        """Whether the main ridge runs along the rectangle's short side."""
        core = self.name[5:] if self.two_level else self.name
        parts = core.split("-")
        return len(parts) > 1 and parts[1] == "short"

    def score(self) -> float:
        """RMSE with the two-level penalty: what the oracle ranks by. Rounded to a micrometre,
        so that two shapes describing one roof (an equal-pitch hip along the long side is also
        a steeper one across it) tie, and the first listed wins."""
        return round(self.rmse + (TWO_LEVEL_PENALTY if self.two_level else 0.0), 6)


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
    if np.ptp(phi) < 1e-9:
        r = float(np.mean(z)) if top is None else float(top)
        return r, r, float(np.sqrt(np.mean((z - r) ** 2)))
    if top is not None:
        w = 1.0 - phi
        e = float(np.sum(w * (z - top * phi)) / max(float(np.sum(w * w)), 1e-12))
        if top < e:
            return e, float(top), float("inf")
        return e, float(top), float(np.sqrt(np.mean((z - e * w - top * phi) ** 2)))
    A = np.stack([1 - phi, phi], axis=1)
    sol = np.linalg.lstsq(A, z, rcond=None)[0]
    e, r = float(sol[0]), float(sol[1])
    if r < e:
        return e, r, float("inf")
    return e, r, float(np.sqrt(np.mean((z - A @ sol) ** 2)))


def _fits_on(rect: Rect, pts: np.ndarray, z: np.ndarray, min_rise: float,
             top: float | None = None) -> list[tuple[float, str, Primitive]]:
    out = []
    for name, prim in shapes(rect):
        phi = np.nan_to_num(prim.height(pts), neginf=0.0)
        e, r, err = fit_rise(phi, z, top)
        if prim.kind != "flat" and (r - e < min_rise or not np.isfinite(err)):
            continue
        out.append((err, name, replace(prim, e=e, r=r)))
    return out


def fit_roofs(footprint: Polygon | MultiPolygon, xy: np.ndarray, mask: np.ndarray,
              z: np.ndarray, min_rise: float = MIN_RISE, top: float | None = None
              ) -> list[RoofFit]:
    """Every structure fitted to heights ``z`` (n, n) at points ``xy`` (n, n, 2), over the
    pixels of ``mask`` where z is finite; best (by :meth:`RoofFit.score`) first.

    ``top``: the roof's known highest point: the (main) roof's ridge is fixed there.
    """
    poly = largest_polygon(footprint)
    rect0 = outline_rect(poly)
    sel = mask & np.isfinite(z)
    if sel.sum() < 4:
        return []
    pts, zz = xy[sel], z[sel]
    out = [RoofFit(err, name, (p,))
           for err, name, p in _fits_on(rect0, pts, zz, min_rise, top)]
    out += _two_level(rect0, xy, sel, z, min_rise, top)
    return sorted(out, key=RoofFit.score)


def _two_level(rect0: Rect, xy: np.ndarray, sel: np.ndarray, z: np.ndarray,
               min_rise: float, top: float | None = None) -> list[RoofFit]:
    """Main body over the high part, base under the rest (see the module docstring)."""
    pts, zz = xy[sel], z[sel]
    thr = otsu(zz)
    if thr is None:
        return []
    high = np.zeros_like(sel)
    high[sel] = zz > thr
    high = largest_component(high)
    low = sel & ~high
    if high.sum() < 6 or low.sum() < 6:
        return []
    base = _best_base(rect0, xy[low], z[low], min_rise)
    r1 = aligned_rect(xy[high], np.array([rect0.ux, rect0.uy]))
    out = []
    for _err, name, main in _fits_on(r1, xy[high], z[high], min_rise, top):
        prims = (base, main)
        zt, _ = roof_function(list(prims), pts)
        out.append(RoofFit(float(np.sqrt(np.mean((zt - zz) ** 2))), "2lvl-" + name, prims))
    return out


def _best_base(rect0: Rect, pts: np.ndarray, z: np.ndarray, min_rise: float) -> Primitive:
    """Flat at the median, unless a shed or gable over the outline fits BASE_GAIN better."""
    h = float(np.median(z))
    best_err, best = float(np.sqrt(np.mean((z - h) ** 2))), Primitive("flat", rect0, h, h)
    for err, _name, prim in _fits_on(rect0, pts, z, min_rise):
        if prim.kind in ("shed", "gable") and err < best_err - BASE_GAIN:
            best_err, best = err, prim
    return best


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


__all__ = ["RoofFit", "fit_rise", "fit_roofs", "outline_rect", "shapes"]
