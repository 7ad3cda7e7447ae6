"""How close generated buildings are to the ground truth, the way the paper measures it.

The paper's Table 1 reports, per test area, the RMSE (metres) between generated and real
buildings and their BMQI. This module matches generated and ground-truth buildings by id and,
for every pair, computes surface-to-surface distances on triangle arrays:

* ``SAMPLES`` points (default 2048) are drawn uniformly *by area* on each surface with a fixed
  seed (``SEED``; the generated surface uses ``seed``, the ground truth ``seed + 1``), so two runs
  on the same files give the same numbers.
* each sample's distance to the *other* surface is the exact point-to-triangle distance
  (closest point on every triangle, Ericson's region test, vectorised over point x triangle
  pairs in bounded chunks), in both directions.
* ``rmse`` = sqrt(mean(d^2)) over both directions' distances together; ``chamfer`` = the mean
  of the two directions' mean distances (metres, not squared); ``hausdorff`` = the largest
  sampled distance in either direction (a sampled estimate, hence a lower bound of the exact
  Hausdorff distance).

Volumes (:func:`building_volume`: divergence theorem for closed, consistently oriented meshes,
2.5D roof-minus-ground integral otherwise; ``closed`` says whether every edge has exactly two
faces), roof area (faces typed roof), roof relief (height span of the roof
faces), BMQI of both sides (when ``cityweaver.quality.bmqi`` is installed) and validity (when
``cityweaver.quality.validate`` is) complete each row. Buildings present on one side only are
kept as rows with a ``status`` so that the tables count them instead of silently dropping them.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cityweaver.errors import InputError

SAMPLES = 2048
SEED = 0
# Point x triangle pairs examined at once (box test, then exact distance); bounds memory.
PAIR_CHUNK = 100_000
SURFACE_GROUND, SURFACE_ROOF = 0, 2  # cityweaver.geometry's face_type codes

STATUS_OK = "ok"
STATUS_MISSING_GENERATED = "missing_generated"  # in the ground truth, not generated
STATUS_MISSING_GROUND_TRUTH = "missing_ground_truth"  # generated, not in the ground truth
STATUS_NO_MESH_GENERATED = "no_mesh_generated"  # generated feature without usable geometry
STATUS_NO_MESH_GROUND_TRUTH = "no_mesh_ground_truth"  # ground truth without LoD2 geometry

STATUS_ERROR = "error"  # the measurement raised; the message is kept in the row
STATUS_DUPLICATE = "duplicate_generated"  # a second generated building with the same id
GENERATED_ONLY = (STATUS_MISSING_GROUND_TRUTH, STATUS_DUPLICATE)  # rows without ground truth

# Per-building numbers summarised in the tables (mean and median over the area's pairs).
METRICS = ("rmse", "chamfer", "hausdorff", "volume_diff", "volume_rel_diff", "roof_area_diff",
           "bmqi_generated", "bmqi_ground_truth", "valid_generated", "valid_ground_truth",
           "closed_generated")


# --------------------------------------------------------------------------- triangle math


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
    return np.nonzero(np.einsum("ijk,ijk->ij", gap, gap) <= (bound * bound)[:, None])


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
    from scipy.spatial import cKDTree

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


def signed_volume(tris: np.ndarray) -> float:
    """Volume enclosed by an outward-oriented closed surface (divergence theorem).

    Coordinates are shifted to the triangles' mean first: projected city coordinates are large
    (10^5 m), and the triple products would otherwise lose most significant digits.
    """
    t = tris - tris.reshape(-1, 3).mean(axis=0)
    return float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0)


def _directed_edges(faces: np.ndarray) -> np.ndarray:
    return faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)


def is_closed(faces: np.ndarray) -> bool:
    """Whether every undirected edge of the triangles is shared by exactly two of them."""
    if len(faces) == 0:
        return False
    _, counts = np.unique(np.sort(_directed_edges(faces), axis=1), axis=0, return_counts=True)
    return bool(np.all(counts == 2))


def is_oriented_closed(faces: np.ndarray) -> bool:
    """Closed, and every edge is walked once in each direction (consistent orientation)."""
    if not is_closed(faces):
        return False
    _, counts = np.unique(_directed_edges(faces), axis=0, return_counts=True)
    return bool(np.all(counts == 1))


def _projected_areas(tris: np.ndarray) -> np.ndarray:
    d1, d2 = tris[:, 1, :2] - tris[:, 0, :2], tris[:, 2, :2] - tris[:, 0, :2]
    return 0.5 * np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])


def building_volume(vertices: np.ndarray, faces: np.ndarray, face_type: np.ndarray) -> float:
    """Enclosed volume (m^3) of a building mesh.

    Closed, consistently oriented meshes use the divergence theorem (exact, overhangs
    included). Real LoD2 data often is neither (open MultiSurfaces, party walls left out,
    flipped rings), where that formula is meaningless; those use the 2.5D volume instead: the
    roof faces' projected area times their mean height, minus the same for the ground faces
    (or the lowest z under the roof when there are none).
    """
    tris = np.asarray(vertices, dtype=np.float64)[np.asarray(faces, dtype=np.int64)]
    if len(tris) == 0:
        return 0.0
    if is_oriented_closed(np.asarray(faces)):
        return abs(signed_volume(tris))
    ft = np.asarray(face_type)
    z0 = float(tris[:, :, 2].min())
    roof, ground = tris[ft == SURFACE_ROOF], tris[ft == SURFACE_GROUND]
    up = float((_projected_areas(roof) * (roof[:, :, 2].mean(axis=1) - z0)).sum())
    down = float((_projected_areas(ground) * (ground[:, :, 2].mean(axis=1) - z0)).sum())
    return up - down


# --------------------------------------------------------------------------- meshes


def mesh_triangles(mesh: Any) -> np.ndarray:
    """(m, 3, 3) triangle corner coordinates of a BuildingMesh (or anything with vertices/faces)."""
    return np.asarray(mesh.vertices, dtype=np.float64)[np.asarray(mesh.faces, dtype=np.int64)]


def roof_stats(mesh: Any) -> tuple[float, float]:
    """Roof area (m^2) and roof relief (height span of roof faces, m) of a BuildingMesh."""
    tris = mesh_triangles(mesh)
    roof = np.asarray(mesh.face_type) == SURFACE_ROOF
    if not roof.any():
        return 0.0, 0.0
    rt = tris[roof]
    z = rt[:, :, 2]
    return float(triangle_areas(rt).sum()), float(z.max() - z.min())


def compare_meshes(generated: Any, ground_truth: Any, samples: int = SAMPLES,
                   seed: int = SEED) -> dict[str, float | bool]:
    """Every geometric metric of one generated / ground-truth mesh pair (no BMQI)."""
    tg, tt = mesh_triangles(generated), mesh_triangles(ground_truth)
    row: dict[str, float | bool] = dict(distance_metrics(tg, tt, samples, seed))
    vg = building_volume(generated.vertices, generated.faces, generated.face_type)
    vt = building_volume(ground_truth.vertices, ground_truth.faces, ground_truth.face_type)
    rag, _ = roof_stats(generated)
    rat, relief = roof_stats(ground_truth)
    row.update({
        "volume_generated": vg, "volume_ground_truth": vt, "volume_diff": vg - vt,
        "volume_rel_diff": (vg - vt) / vt if vt > 0 else math.nan,
        "roof_area_generated": rag, "roof_area_ground_truth": rat, "roof_area_diff": rag - rat,
        "roof_relief_ground_truth": relief,
        "height_ground_truth": float(np.ptp(tt[:, :, 2])),
        "closed_generated": is_closed(np.asarray(generated.faces)),
        "closed_ground_truth": is_closed(np.asarray(ground_truth.faces)),
    })
    return row


# --------------------------------------------------------------------------- optional parts


def _bmqi_module() -> Any | None:
    """``cityweaver.quality.bmqi`` if it is installed; BMQI columns are left out otherwise."""
    try:
        from cityweaver.quality import bmqi
    except ImportError:
        return None
    return bmqi if hasattr(bmqi, "score") else None


def _validate_module() -> Any | None:
    """``cityweaver.quality.validate`` if it is installed; validity columns are left out otherwise."""
    try:
        from cityweaver.quality import validate
    except ImportError:
        return None
    return validate if hasattr(validate, "validate_feature") else None


def _validation_lod(feature: Any) -> float:
    """2 when the building has LoD2 geometry (validate that), else 1 (a LoD1 baseline)."""
    from cityweaver.geometry import lod_value

    lods = [lod_value(g.get("lod")) for _, g in feature.geometries()]
    return 2 if any(v >= 2 for v in lods) else 1


def _is_valid(validate: Any, feature: Any, min_lod: float = 2) -> bool | None:
    """Whether the LoD2.0 validator reports no error (None: nothing it could validate)."""
    report = validate.validate_feature(feature, min_lod=min_lod)
    if report is None:
        return None
    errors = getattr(report, "errors", None)
    if errors is None and isinstance(report, dict):
        errors = report.get("errors")
    return not errors


# --------------------------------------------------------------------------- inputs and areas

INPUT_SUFFIXES = (".gml", ".xml", ".json", ".jsonl", ".cjseq", ".zip")
_MESHCODE = re.compile(r"^(\d{6,10})_")


def area_name(path: str | Path) -> str:
    """The area a file stands for: its JIS mesh code for PLATEAU names, else its name.

    ``53392546_bldg_6697_2_op.gml`` -> ``53392546``; ``3-20-DELFSHAVEN.city.json`` ->
    ``3-20-DELFSHAVEN``; ``-`` (stdin) -> ``stdin``.
    """
    name = Path(str(path)).name
    if str(path) == "-":
        return "stdin"
    m = _MESHCODE.match(name)
    if m:
        return m.group(1)
    for suffix in (".city.jsonl", ".city.json", ".jsonl", ".json", ".gml", ".xml", ".zip",
                   ".cjseq"):
        if name.lower().endswith(suffix):
            return name[: -len(suffix)]
    return name


def expand_inputs(inputs: Sequence[str | Path]) -> list[str]:
    """Inputs with folders replaced by the building files inside them (sorted, recursive)."""
    out: list[str] = []
    for item in map(str, inputs):
        p = Path(item)
        if item != "-" and p.is_dir():
            found = sorted(str(f) for f in p.rglob("*")
                           if f.is_file() and f.name.lower().endswith(INPUT_SUFFIXES))
            if not found:
                raise InputError("folder holds no CityGML / CityJSON file", item)
            out.extend(found)
        else:
            out.append(item)
    return out


def read_with_areas(inputs: Sequence[str | Path], **options: Any
                    ) -> Iterator[tuple[str, Any, int | None]]:
    """(area, Feature, epsg) for every building of every input, one file (= area) at a time."""
    from cityweaver.io.inputs import open_buildings

    for path in expand_inputs(inputs):
        stream = open_buildings([path], **options)
        area = area_name(path)
        for feature in stream:
            yield area, feature, stream.epsg


# --------------------------------------------------------------------------- per building


@dataclass
class Reference:
    """A ground-truth building with its mesh, footprint and BMQI computed once.

    The experiment evaluates several methods against the same ground truth; caching here keeps
    the triangulation and the ground truth's BMQI from being recomputed per method.
    """

    area: str
    feature: Any
    _mesh: Any = None
    _footprint: Any = None
    _bmqi: float | None = None
    _valid: bool | None = None
    _valid_done: bool = False
    _done: bool = False

    def mesh(self) -> Any:
        if not self._done:
            from cityweaver.geometry import footprint, mesh_from_feature

            self._done = True
            self._mesh = mesh_from_feature(self.feature, min_lod=2)
            if self._mesh is not None and len(self._mesh.faces):
                self._footprint = footprint(self._mesh)
            else:
                self._mesh = None
        return self._mesh

    def footprint(self) -> Any:
        self.mesh()
        return self._footprint

    def bmqi(self, bmqi: Any) -> float:
        if self._bmqi is None:
            self._bmqi = float(bmqi.score(self.mesh(), self.footprint()).bmqi)
        return self._bmqi

    def valid(self, validate: Any) -> bool | None:
        if not self._valid_done:
            self._valid, self._valid_done = _is_valid(validate, self.feature), True
        return self._valid


GENERATED_LOD = "2.0"  # the lod string of solids written by `cityweaver generate`


def prefer_generated(feature: Any) -> Any:
    """The feature with each object's generated ``lod "2.0"`` solid preferred over its input LoDs.

    ``cityweaver generate`` keeps the input's geometries (a LoD2 ground truth run through it
    still carries its LoD2 "2"), and "2" and "2.0" are the same LoD numerically; without this a
    generated file could be scored with the ground truth's own geometry.
    """
    objects = {}
    for oid, obj in feature.city_objects.items():
        geoms = obj.get("geometry") or []
        gen = [g for g in geoms if str(g.get("lod")) == GENERATED_LOD]
        objects[oid] = {**obj, "geometry": gen} if gen else obj
    return type(feature)(feature.id, objects, feature.vertices)


def generated_mesh(feature: Any) -> Any | None:
    """The generated building's mesh: lod "2.0" where present, else its highest LoD >= 1."""
    from cityweaver.geometry import mesh_from_feature

    mesh = mesh_from_feature(prefer_generated(feature), min_lod=1)
    return mesh if mesh is not None and len(mesh.faces) else None


def evaluate_pair(feature: Any, ref: Reference, samples: int = SAMPLES,
                  seed: int = SEED) -> dict[str, Any]:
    """Every metric of one generated feature against its ground-truth reference."""
    row: dict[str, Any] = {"id": ref.feature.id, "area": ref.area}
    gt = ref.mesh()
    if gt is None:
        return {**row, "status": STATUS_NO_MESH_GROUND_TRUTH}
    gen = generated_mesh(feature)
    if gen is None:
        return {**row, "status": STATUS_NO_MESH_GENERATED}
    row.update(compare_meshes(gen, gt, samples, seed))
    row["status"] = STATUS_OK
    bmqi = _bmqi_module()
    if bmqi is not None:
        row["bmqi_generated"] = float(bmqi.score(gen, ref.footprint()).bmqi)
        row["bmqi_ground_truth"] = ref.bmqi(bmqi)
    validate = _validate_module()
    if validate is not None:
        preferred = prefer_generated(feature)
        row["valid_generated"] = _is_valid(validate, preferred, _validation_lod(preferred))
        row["valid_ground_truth"] = ref.valid(validate)
    return row


# --------------------------------------------------------------------------- whole runs


@dataclass
class Evaluation:
    """Per-building rows of one method against the ground truth, plus how they were measured."""

    method: str
    rows: list[dict[str, Any]]
    samples: int = SAMPLES
    seed: int = SEED
    generated: list[str] = field(default_factory=list)
    ground_truth: list[str] = field(default_factory=list)
    # kept for the figures (footprint maps, renders); not part of the reports
    refs: dict[str, Reference] = field(default_factory=dict, repr=False)
    features: dict[str, Any] = field(default_factory=dict, repr=False)

    @property
    def areas(self) -> list[str]:
        return sorted({r["area"] for r in self.rows})

    def pairs(self) -> list[dict[str, Any]]:
        return [r for r in self.rows if r["status"] == STATUS_OK]

    def summary(self) -> dict[str, dict[str, Any]]:
        """Per area and ``overall``: counts and mean / median of every metric."""
        out = {area: summarise([r for r in self.rows if r["area"] == area])
               for area in self.areas}
        out["overall"] = summarise(self.rows)
        return out


def load_references(ground_truth: Sequence[str | Path], **options: Any
                    ) -> tuple[dict[str, Reference], int | None]:
    """Ground-truth buildings by id (with their area) and the ground truth's EPSG code."""
    refs: dict[str, Reference] = {}
    epsg: int | None = None
    for area, feature, e in read_with_areas(ground_truth, **options):
        epsg = epsg if epsg is not None else e
        if feature.id in refs:
            raise InputError(f"building id {feature.id!r} appears twice in the ground truth",
                             area)
        refs[feature.id] = Reference(area, feature)
    return refs, epsg


def evaluate_features(generated: Iterable[tuple[str, Any]], refs: dict[str, Reference],
                      method: str = "generated", samples: int = SAMPLES,
                      seed: int = SEED) -> Evaluation:
    """Match (area, Feature) pairs to references by id and measure every pair.

    Ground-truth buildings without a generated counterpart and generated buildings without a
    ground-truth one become rows with a ``status`` so that tables count them. A building whose
    evaluation raises is recorded as ``error`` with the message, not allowed to stop the run.
    """
    generated = list(generated)
    rows: list[dict[str, Any]] = []
    seen: set[str] = set()
    for area, feature in generated:
        ref = refs.get(feature.id)
        if ref is None:
            rows.append({"id": feature.id, "area": area, "status": STATUS_MISSING_GROUND_TRUTH})
            continue
        if feature.id in seen:
            rows.append({"id": feature.id, "area": ref.area, "status": STATUS_DUPLICATE})
            continue
        seen.add(feature.id)
        try:
            rows.append(evaluate_pair(feature, ref, samples, seed))
        except (ValueError, IndexError, ArithmeticError) as e:
            rows.append({"id": feature.id, "area": ref.area, "status": STATUS_ERROR,
                         "error": f"{type(e).__name__}: {e}"})
    rows.extend({"id": i, "area": ref.area, "status": STATUS_MISSING_GENERATED
                 if ref.mesh() is not None else STATUS_NO_MESH_GROUND_TRUTH}
                for i, ref in refs.items() if i not in seen)
    features = {f.id: f for _, f in generated}
    return Evaluation(method, rows, samples, seed, refs=refs, features=features)


def method_of(features: Sequence[Any]) -> str | None:
    """The ``cw_method`` most generated buildings carry, if any."""
    names = [f.root.get("attributes", {}).get("cw_method") for f in features]
    names = [n for n in names if isinstance(n, str)]
    return max(set(names), key=names.count) if names else None


def evaluate(generated: Sequence[str | Path], ground_truth: Sequence[str | Path], *,
             method: str | None = None, samples: int = SAMPLES, seed: int = SEED,
             refs: dict[str, Reference] | None = None, **options: Any) -> Evaluation:
    """Evaluate generated building files against ground-truth files (areas = files).

    ``method`` labels the run (default: the generated buildings' ``cw_method`` attribute, else
    the generated file's name). ``refs`` reuses references loaded by :func:`load_references`
    (their EPSG is then not re-checked). ``options`` go to the CityGML reader.
    """
    if samples < 1:
        raise InputError(f"--samples must be positive, got {samples}")
    epsg_gt = None
    if refs is None:
        refs, epsg_gt = load_references(ground_truth, **options)
    gen = [(area, f) for area, f, e in _checked(read_with_areas(generated, **options), epsg_gt)]
    label = method or method_of([f for _, f in gen]) or area_name(expand_inputs(generated)[0])
    ev = evaluate_features(gen, refs, label, samples, seed)
    ev.generated = [str(p) for p in generated]
    ev.ground_truth = [str(p) for p in ground_truth]
    return ev


def _checked(items: Iterable[tuple[str, Any, int | None]], epsg: int | None
             ) -> Iterator[tuple[str, Any, int | None]]:
    """Pass items through, refusing a generated file in another CRS than the ground truth."""
    for area, feature, e in items:
        if epsg is not None and e is not None and e != epsg:
            raise InputError(f"generated buildings are in EPSG:{e}, the ground truth in "
                             f"EPSG:{epsg}; compare files in the same CRS", area)
        yield area, feature, e


# --------------------------------------------------------------------------- summaries


def _stat(values: list[float]) -> dict[str, float | None]:
    arr = np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=np.float64)
    if len(arr) == 0:
        return {"mean": None, "median": None}
    return {"mean": float(arr.mean()), "median": float(np.median(arr))}


def summarise(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Counts by status and mean / median of each metric over the evaluated pairs.

    Booleans (validity, closedness) are summarised as shares; metrics absent from every row
    (e.g. BMQI without the quality module) are left out rather than reported as zero.
    """
    counts: dict[str, int] = {}
    for r in rows:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    pairs = [r for r in rows if r["status"] == STATUS_OK]
    out: dict[str, Any] = {
        "ground_truth": sum(v for k, v in counts.items() if k not in GENERATED_ONLY),
        "ground_truth_lod2": sum(v for k, v in counts.items()
                                 if k not in GENERATED_ONLY + (STATUS_NO_MESH_GROUND_TRUTH,)),
        "pairs": len(pairs),
        "status": dict(sorted(counts.items())),
    }
    for m in METRICS:
        vals = [float(r[m]) for r in pairs if m in r and r[m] is not None]
        if vals:
            out[m] = _stat(vals)
    return out


# --------------------------------------------------------------------------- reports

DEFINITION = {
    "matching": "buildings are matched by CityObject id; ids on one side only are counted",
    "samples_per_surface": "points drawn uniformly by area on each surface (both directions)",
    "seed": "numpy default_rng seed of the generated surface's samples; ground truth uses seed+1",
    "distance": "exact point-to-triangle distance to the other surface",
    "rmse": "sqrt(mean(d^2)) over both directions' distances, metres",
    "chamfer": "mean of the two directions' mean distances, metres",
    "hausdorff": "largest sampled distance in either direction, metres (lower bound)",
    "volume_diff": "generated minus ground-truth volume, m^3 (divergence theorem when closed and "
                   "consistently oriented, else roof-minus-ground 2.5D integral)",
    "roof_area_diff": "generated minus ground-truth area of roof-typed faces, m^2",
    "bmqi": "cityweaver.quality.bmqi.score(mesh, ground-truth footprint).bmqi",
    "generated_geometry": "each object's lod \"2.0\" solid (what generate writes), else its "
                          "highest LoD (at least 1)",
    "ground_truth_geometry": "highest LoD of the ground-truth building (at least 2)",
}

# Columns of the Markdown table: (metric, header, format).
TABLE_COLUMNS = (("rmse", "RMSE (m)", "{:.3f}"), ("chamfer", "Chamfer (m)", "{:.3f}"),
                 ("hausdorff", "Hausdorff (m)", "{:.2f}"),
                 ("volume_rel_diff", "volume diff (rel.)", "{:+.3f}"),
                 ("roof_area_diff", "roof area diff (m²)", "{:+.1f}"),
                 ("bmqi_generated", "BMQI", "{:.3f}"),
                 ("bmqi_ground_truth", "BMQI ground truth", "{:.3f}"),
                 ("valid_generated", "valid", "{:.0%}"),
                 ("valid_ground_truth", "valid GT", "{:.0%}"),
                 ("closed_generated", "closed", "{:.0%}"))


def _cell(stat: dict[str, Any] | None, fmt: str) -> str:
    if not stat or stat.get("mean") is None:
        return "–"
    return f"{fmt.format(stat['mean'])} / {fmt.format(stat['median'])}"


def _missing(s: dict[str, Any]) -> str:
    st = s["status"]
    return f"{st.get(STATUS_MISSING_GENERATED, 0)} / {st.get(STATUS_MISSING_GROUND_TRUTH, 0)}"


def _failed(s: dict[str, Any]) -> int:
    st = s["status"]
    return sum(st.get(k, 0) for k in (STATUS_NO_MESH_GENERATED, STATUS_ERROR, STATUS_DUPLICATE))


def markdown_table(ev: Evaluation) -> str:
    """Per-area and overall table, each cell ``mean / median`` like the paper's Table 1."""
    summary = ev.summary()
    cols = [c for c in TABLE_COLUMNS if any(c[0] in s for s in summary.values())]
    head = ["area", "GT (with LoD2)", "pairs", "missing gen / GT", "unusable gen"]
    head += [c[1] for c in cols]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for area, s in summary.items():
        name = f"**{area}**" if area == "overall" else area
        cells = [name, f"{s['ground_truth']} ({s['ground_truth_lod2']})", str(s["pairs"]),
                 _missing(s), str(_failed(s))]
        cells += [_cell(s.get(m), fmt) for m, _, fmt in cols]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def markdown_report(ev: Evaluation, plots: Sequence[str] = ()) -> str:
    """A self-explaining Markdown report: what was compared, how, and the table."""
    worst = sorted(ev.pairs(), key=lambda r: -r["rmse"])[:10]
    parts = [
        f"# cityweaver evaluation: {ev.method}",
        "",
        f"- generated: {', '.join(ev.generated) or '(in memory)'}",
        f"- ground truth: {', '.join(ev.ground_truth) or '(in memory)'}",
        (f"- {ev.samples} points per surface, seed {ev.seed}; cells are mean / median over the "
         "matched pairs; distances in metres."),
        ("- missing gen / GT: ground-truth buildings with LoD2 that were not generated / "
         "generated ids absent from the ground truth; unusable gen: generated without geometry, "
         "failed measurement or duplicate id."),
        "",
        markdown_table(ev),
        "",
        ("RMSE: sqrt(mean(d²)) of exact point-to-surface distances of area-uniform samples, both "
         "directions. Chamfer: mean of the two directions' mean distances. Hausdorff: largest "
         "sampled distance. BMQI uses the ground-truth footprint."),
    ]
    if worst:
        parts += ["", "## Largest RMSE", "", "| id | area | RMSE (m) | Hausdorff (m) |",
                  "|---|---|---|---|"]
        parts += [f"| {r['id']} | {r['area']} | {r['rmse']:.3f} | {r['hausdorff']:.2f} |"
                  for r in worst]
    if plots:
        parts += ["", "## Figures", ""] + [f"![{Path(p).stem}]({p})" for p in plots]
    return "\n".join(parts) + "\n"


def _jsonable(value: Any) -> Any:
    """NaN/inf become null and numpy scalars plain numbers, so the JSON is standard."""
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def json_report(ev: Evaluation) -> dict[str, Any]:
    """The machine-readable report: definition, summary per area, every building's row."""
    bmqi = _bmqi_module()
    definition = dict(DEFINITION)
    if bmqi is not None and hasattr(bmqi, "definition"):
        definition["bmqi_definition"] = bmqi.definition()
    return _jsonable({
        "cityweaver_evaluation": 1,
        "method": ev.method,
        "generated": ev.generated,
        "ground_truth": ev.ground_truth,
        "samples": ev.samples,
        "seed": ev.seed,
        "definition": definition,
        "summary": ev.summary(),
        "buildings": ev.rows,
    })


def write_text(path: str | Path, text: str) -> None:
    """Write a report atomically (temporary file beside the target, then rename)."""
    from cityweaver.io.atomic import atomic_output

    with atomic_output(path) as fh:
        fh.write(text)


def write_json(path: str | Path, ev: Evaluation) -> None:
    write_text(path, json.dumps(json_report(ev), indent=1, ensure_ascii=False) + "\n")


def methods_table(results: dict[str, Evaluation | str]) -> str:
    """One Markdown table of several methods: RMSE and BMQI (mean / median) per area.

    A value that is a string instead of an Evaluation is a method that could not run; it gets a
    row saying so (with the reason) instead of numbers.
    """
    areas: list[str] = sorted({a for ev in results.values() if isinstance(ev, Evaluation)
                               for a in ev.areas})
    head = ["method", "area", "pairs / GT with LoD2", "RMSE (m)", "Chamfer (m)", "BMQI", "valid"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for method, ev in results.items():
        if not isinstance(ev, Evaluation):
            lines.append(f"| {method} | all | – | not available | – | – | {ev} |")
            continue
        summary = ev.summary()
        for area in areas + ["overall"]:
            s = summary.get(area)
            if s is None:
                continue
            name = f"**{area}**" if area == "overall" else area
            lines.append("| " + " | ".join([
                method, name, f"{s['pairs']} / {s['ground_truth_lod2']}",
                _cell(s.get("rmse"), "{:.3f}"), _cell(s.get("chamfer"), "{:.3f}"),
                _cell(s.get("bmqi_generated"), "{:.3f}"),
                _cell(s.get("valid_generated"), "{:.0%}")]) + " |")
    return "\n".join(lines)


# --------------------------------------------------------------------------- LoD1 reference


def _ring_coords(ring: Any) -> np.ndarray:
    xy = np.asarray(ring.coords, dtype=np.float64)[:, :2]
    return xy[:-1] if len(xy) > 1 and np.allclose(xy[0], xy[-1]) else xy


def _prism_solid(polygon: Any, z0: float, z1: float, base: int
                 ) -> tuple[list[np.ndarray], list[list[list[int]]], list[int]]:
    """Vertices, surfaces and semantic indices (0 ground, 1 roof, 2 wall) of one prism."""
    from shapely.geometry.polygon import orient

    poly = orient(polygon, 1.0)  # exterior counter-clockwise, holes clockwise: walls face out
    rings = [_ring_coords(poly.exterior)] + [_ring_coords(r) for r in poly.interiors]
    verts: list[np.ndarray] = []
    ground: list[list[int]] = []
    roof: list[list[int]] = []
    walls: list[list[list[int]]] = []
    n = base
    for xy in rings:
        k = len(xy)
        verts += [np.c_[xy, np.full(k, z0)], np.c_[xy, np.full(k, z1)]]
        bottom, top = list(range(n, n + k)), list(range(n + k, n + 2 * k))
        ground.append(bottom[::-1])
        roof.append(top)
        walls += [[[bottom[i], bottom[(i + 1) % k], top[(i + 1) % k], top[i]]]
                  for i in range(k)]
        n += 2 * k
    surfaces = [ground, roof] + walls
    return verts, surfaces, [0, 1] + [2] * len(walls)


def _polygons(geom: Any) -> list[Any]:
    """The polygons of a shapely geometry (footprints can come out as collections)."""
    if geom is None or geom.is_empty:
        return []
    if geom.geom_type == "Polygon":
        return [geom]
    return [p for g in getattr(geom, "geoms", []) for p in _polygons(g)]


def lod1_extrusion(feature_id: str, footprint: Any, z0: float, z1: float) -> Any:
    """A LoD1 Feature: the footprint extruded from ``z0`` to ``z1``, with semantics.

    This is the LoD1 baseline of the experiment and the tests (footprint plus maximum height,
    nothing else); a multi-part footprint becomes a CompositeSolid of one prism per part.
    """
    from cityweaver.io.features import Feature

    parts = [p for p in _polygons(footprint) if p.area > 0]
    if not parts:
        raise ValueError(f"{feature_id}: empty footprint")
    verts: list[np.ndarray] = []
    solids, values = [], []
    for p in parts:
        v, surfaces, sem = _prism_solid(p, z0, z1, sum(len(x) for x in verts))
        verts += v
        solids.append([surfaces])
        values.append([sem])
    sem_surfaces = [{"type": "GroundSurface"}, {"type": "RoofSurface"}, {"type": "WallSurface"}]
    if len(solids) == 1:
        geom = {"type": "Solid", "lod": "1", "boundaries": solids[0],
                "semantics": {"surfaces": sem_surfaces, "values": values[0]}}
    else:
        geom = {"type": "CompositeSolid", "lod": "1", "boundaries": solids,
                "semantics": {"surfaces": sem_surfaces, "values": values}}
    obj = {"type": "Building", "attributes": {"cw_method": "lod1"}, "geometry": [geom]}
    return Feature(feature_id, {feature_id: obj}, np.concatenate(verts))


def lod1_reference(ref: Reference) -> Any | None:
    """The LoD1 baseline of a ground-truth building: its footprint from lowest to highest z."""
    mesh = ref.mesh()
    if mesh is None or ref.footprint() is None or ref.footprint().is_empty:
        return None
    z = np.asarray(mesh.vertices)[:, 2]
    return lod1_extrusion(ref.feature.id, ref.footprint(), float(z.min()), float(z.max()))
