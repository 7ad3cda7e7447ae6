"""What generation starts from: each building's footprint, ground height and height.

Per Building / BuildingPart, in this order (the first usable one wins):

1. footprint: the LoD0 footprint surface(s); else the GroundSurfaces of the LoD1, then LoD2
   geometry; else the base (downward faces at the lowest level) of those solids;
2. ground: the lowest z of the solid's base (or of the LoD0 surface when nothing else exists);
3. height: ``measuredHeight`` when it is a positive number, else the LoD1 top above ground,
   else (last resort, for inputs that only carry LoD2) the LoD2 top above ground.

A Building with BuildingPart children that carry geometry is generated per part, not as a
whole, so a part is never built twice. Anything unusable is reported with a reason instead
of guessed.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import shapely
from shapely.geometry import MultiPolygon, Polygon

from cityweaver.io.features import Feature

BUILDING_TYPES = ("Building", "BuildingPart")


@dataclass
class BuildingInput:
    """One object to generate: its footprint (metres, 2D), ground height and height."""

    object_id: str
    footprint: Polygon | MultiPolygon | None
    ground_z: float | None
    height: float | None
    footprint_source: str = ""
    height_source: str = ""
    problem: str | None = None  # why it cannot be generated (None = usable)
    warnings: tuple[str, ...] = ()  # what was repaired or guessed on the way
    attributes: dict[str, Any] = field(default_factory=dict)  # the object's, as read
    lod1_height: float | None = None  # its LoD1 solid's top above the ground, where it has one

    def usable(self) -> tuple[Polygon | MultiPolygon, float, float]:
        """(footprint, ground height, height) of a building without a ``problem``; a method
        only ever gets such buildings (:func:`cityweaver.generate.chunks.process_chunk`)."""
        if self.footprint is None or self.ground_z is None or self.height is None:
            raise ValueError(f"{self.object_id}: {self.problem or 'not usable'}")
        return self.footprint, self.ground_z, self.height


def polygons(geometry: dict[str, Any]) -> Iterator[tuple[list[list[int]], str | None]]:
    """Every polygon (rings of vertex ids) of a geometry with its semantic surface type."""
    gtype = geometry.get("type")
    bounds = geometry.get("boundaries") or []
    sem = geometry.get("semantics") or {}
    surfaces = sem.get("surfaces") or []
    values = sem.get("values")
    depth = {"MultiSurface": 0, "CompositeSurface": 0, "Solid": 1,
             "MultiSolid": 2, "CompositeSolid": 2}.get(str(gtype))
    if depth is None:
        return
    yield from _walk(bounds, values, surfaces, depth)


def _walk(bounds: Any, values: Any, surfaces: list, depth: int):
    if depth == 0:
        for k, poly in enumerate(bounds):
            v = values[k] if isinstance(values, list) and k < len(values) else None
            stype = surfaces[v].get("type") if isinstance(v, int) and v < len(surfaces) else None
            yield poly, stype
        return
    for k, sub in enumerate(bounds):
        sub_vals = values[k] if isinstance(values, list) and k < len(values) else None
        yield from _walk(sub, sub_vals, surfaces, depth - 1)


def _lod_rank(geometry: dict[str, Any]) -> str:
    return str(geometry.get("lod", ""))[:1]


def _poly2d(rings: list[list[int]], verts: np.ndarray) -> Polygon | None:
    if not rings or len(rings[0]) < 3:
        return None
    shell = verts[rings[0], :2]
    holes = [verts[r, :2] for r in rings[1:] if len(r) >= 3]
    p = Polygon(shell, holes)
    return p if p.area > 1e-6 or not p.is_valid else None  # keep a bow-tie to report it


def _union(polys: list[Polygon]) -> Polygon | MultiPolygon | None:
    """Union of the 2D polygons, with millimetre precision so shared edges dissolve."""
    polys = [p for p in polys if p is not None]
    if not polys:
        return None
    if len(polys) == 1:
        return polys[0]
    valid = [p if p.is_valid else shapely.make_valid(p) for p in polys]
    u = shapely.union_all(shapely.set_precision(valid, 0.001))
    u = shapely.set_precision(u, 0.001)
    if isinstance(u, shapely.GeometryCollection):
        parts = [g for g in u.geoms if isinstance(g, (Polygon, MultiPolygon))]
        u = shapely.union_all(parts) if parts else None
    return u if u is not None and not u.is_empty else None


def _normals_z(rings_list: list[list[list[int]]], verts: np.ndarray) -> np.ndarray:
    """z of the Newell normal of each polygon's exterior ring (unit length)."""
    out = np.zeros(len(rings_list))
    for k, rings in enumerate(rings_list):
        p = verts[rings[0]]
        q = np.roll(p, -1, axis=0)
        n = np.array([np.sum((p[:, 1] - q[:, 1]) * (p[:, 2] + q[:, 2])),
                      np.sum((p[:, 2] - q[:, 2]) * (p[:, 0] + q[:, 0])),
                      np.sum((p[:, 0] - q[:, 0]) * (p[:, 1] + q[:, 1]))])
        length = np.linalg.norm(n)
        out[k] = n[2] / length if length > 0 else 0.0
    return out


def _from_solid(geoms: list[dict], verts: np.ndarray) -> tuple[Any, float | None, str]:
    """Footprint, ground and source name from the ground surfaces or base of ``geoms``."""
    for g in geoms:
        polys = list(polygons(g))
        ground = [r for r, t in polys if t == "GroundSurface"]
        if ground:
            z = float(min(verts[r[0], 2].min() for r in ground))
            return _union([_poly2d(r, verts) for r in ground]), z, f"lod{_lod_rank(g)} ground"
    for g in geoms:
        rings = [r for r, _ in polygons(g) if r and len(r[0]) >= 3]
        if not rings:
            continue
        zmin = float(min(verts[r[0], 2].min() for r in rings))
        nz = _normals_z(rings, verts)
        base = [r for r, z in zip(rings, nz, strict=True) if z < -0.7
                and verts[r[0], 2].max() - zmin < 0.5]
        if base:
            return _union([_poly2d(r, verts) for r in base]), zmin, f"lod{_lod_rank(g)} base"
    for g in geoms:  # no floor at all (parts resting on another part): the roofs' projection
        roofs = [r for r, t in polygons(g) if t == "RoofSurface" and r and len(r[0]) >= 3]
        if roofs:
            zmin = float(min(verts[r[0], 2].min() for r, _ in polygons(g) if r and len(r[0])))
            return (_union([_poly2d(r, verts) for r in roofs]), zmin,
                    f"lod{_lod_rank(g)} roof projection")
    return None, None, ""


def _repair(footprint: Any) -> Polygon | None:
    """Largest polygon of make_valid(footprint): a self-intersecting ring split at its crossings."""
    fixed = shapely.make_valid(footprint)
    parts = [g for g in getattr(fixed, "geoms", [fixed]) if isinstance(g, Polygon)]
    parts += [p for g in getattr(fixed, "geoms", []) if isinstance(g, MultiPolygon)
              for p in g.geoms]
    best = max(parts, key=lambda g: g.area, default=None)
    return best if best is not None and best.area > 0.5 else None


MAX_HEIGHT = 1000.0  # metres: above this a height is a data error, not a building


def _height_attribute(attrs: dict[str, Any]) -> float | None:
    try:
        h = float(attrs["measuredHeight"])
    except (KeyError, TypeError, ValueError):
        return None
    return h if math.isfinite(h) and h > 0 else None


def _top(geoms: list[dict], verts: np.ndarray) -> float | None:
    idx = [i for g in geoms for r, _ in polygons(g) for ring in r for i in ring]
    return float(verts[idx, 2].max()) if idx else None


def building_input(feature: Feature, oid: str) -> BuildingInput:
    """Footprint, ground and height of one object of ``feature`` (see the module docstring)."""
    obj = feature.city_objects[oid]
    verts = feature.vertices
    geoms = [g for g in obj.get("geometry") or [] if g.get("type") != "GeometryInstance"]
    by_lod = {r: [g for g in geoms if _lod_rank(g) == r] for r in "012"}
    fp, ground, src = None, None, ""
    problems: list[str] = []
    invalid, src_invalid = None, ""
    for g in by_lod["0"]:
        cand = _union([_poly2d(r, verts) for r, _ in polygons(g)])
        if cand is not None and cand.is_valid:
            fp, src = cand, "lod0"
            break
        if cand is not None:
            problems.append("LoD0 footprint self-intersects")
            invalid, src_invalid = (cand, "lod0") if invalid is None else (invalid, src_invalid)
    for r in "12":
        cand, z, s = _from_solid(by_lod[r], verts)
        if z is not None and ground is None:
            ground = z
        if fp is None and cand is not None:
            if cand.is_valid:
                fp, src = cand, s
            else:
                problems.append(f"{s} footprint self-intersects")
                invalid, src_invalid = (cand, s) if invalid is None else (invalid, src_invalid)
    if fp is None and invalid is not None:
        fp, src = _repair(invalid), src_invalid + " (repaired)"
    if fp is not None and ground is None:
        ground = float(min(verts[i, 2] for g in by_lod["0"] for r, _ in polygons(g)
                           for ring in r for i in ring)) if by_lod["0"] else None
    height, hsrc = _height_attribute(obj.get("attributes") or {}), "measuredHeight"
    for r in "12":
        if height is not None or ground is None:
            break
        top = _top(by_lod[r], verts)
        if top is not None and top - ground > 0:
            height, hsrc = top - ground, f"lod{r} top"
    problem = None
    if fp is None:
        problem = "; ".join(problems) or "no footprint (no LoD0, ground surface or solid base)"
    elif ground is None:
        problem = "no ground height"
    elif height is None or height <= 0.1:
        raw = (obj.get("attributes") or {}).get("measuredHeight")
        problem = f"zero or missing height (measuredHeight {raw!r}, no LoD1/LoD2 top)"
    elif height > MAX_HEIGHT:
        problem = (f"implausible height {height:.4g} m ({hsrc}; the tallest building stands "
                   "828 m): not generated")
    if src.endswith("(repaired)"):
        problems.append("repaired with make_valid, largest part kept")
    warnings = ("; ".join(problems),) if fp is not None and problems else ()
    top1 = _top(by_lod["1"], verts)
    lod1 = top1 - ground if top1 is not None and ground is not None and top1 > ground else None
    return BuildingInput(oid, fp, ground, height, src, hsrc if height else "", problem, warnings,
                         dict(obj.get("attributes") or {}), lod1)


OVERLAP_AREA = 1e-10  # m²: a cut leaving no more than this of a part drops the part
PART_GAP = 5e-3  # metres kept between parts that touch or overlap
OUTPUT_GRID = 1e-3  # metres: the writer's grid, which the cut parts' corners are put on


def disjoint_parts(inputs: list[BuildingInput]) -> list[BuildingInput]:
    """The parts of one building with footprints at least PART_GAP apart: each loses what
    lies within PART_GAP of the parts before it.

    Neighbouring parts often touch along a shared wall or overlap by millimetres (footprints
    taken from LoD2 ground surfaces, digitising). Each generated solid stays on its footprint
    only to within the output's millimetre rounding and the roof kernel's node merging (up to
    1 mm outwards, :func:`cityweaver.geometry.roof_solid._inside`), so two parts that touch
    would come out sharing volume (601 BUILDINGPARTS_OVERLAP, flagged from 1e-8 m³) although
    each is valid. 5 mm covers both sides' rounding and merging with room to spare, and is far
    below what LoD2 is accurate to."""
    out: list[BuildingInput] = []
    taken: list[Any] = []
    for b in inputs:
        fp = b.footprint
        if b.problem or fp is None:
            out.append(b)
            continue
        near = [t for t in taken if t.distance(fp) < PART_GAP]
        if near:
            cut = fp.difference(shapely.union_all(near).buffer(PART_GAP, join_style="mitre"))
            # on the output's grid: corners the cut made closer than 1 mm would otherwise
            # round onto one point (102)
            cut = shapely.set_precision(cut, OUTPUT_GRID)
            if cut.is_empty or cut.area <= OVERLAP_AREA:
                b = replace(b, problem="its footprint lies inside the building's other parts")
            else:
                b = replace(b, footprint=cut)
        out.append(b)
        if b.footprint is not None and not b.problem:
            taken.append(b.footprint)
    return out


def generation_targets(feature: Feature) -> list[str]:
    """Ids of the objects to generate: the parts of a Building that has parts, else itself."""
    out = []
    for oid, obj in feature.city_objects.items():
        if obj.get("type") not in BUILDING_TYPES:
            continue
        kids = [c for c in obj.get("children") or []
                if feature.city_objects.get(c, {}).get("type") == "BuildingPart"
                and feature.city_objects[c].get("geometry")]
        if obj.get("type") == "Building" and kids:
            continue
        out.append(oid)
    return out
