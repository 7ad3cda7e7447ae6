"""Generated buildings matched to ground-truth buildings by id, and every pair measured.

Buildings present on one side only are kept as rows with a ``status`` (see
:mod:`cityweaver.evaluate.metrics`) so that the tables count them instead of dropping them.
The generated side is each object's ``lod "2.0"`` solid where present (what ``generate``
writes), else its highest LoD >= 1; the ground truth its highest LoD >= 2. Areas are the
ground-truth files (:func:`cityweaver.geo.areas.area_name`).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cityweaver.errors import InputError
from cityweaver.evaluate.metrics import (
    SAMPLES,
    SEED,
    STATUS_DUPLICATE,
    STATUS_ERROR,
    STATUS_MISSING_GENERATED,
    STATUS_MISSING_GROUND_TRUTH,
    STATUS_NO_MESH_GENERATED,
    STATUS_NO_MESH_GROUND_TRUTH,
    STATUS_OK,
    compare_meshes,
    summarise,
)
from cityweaver.evaluate.roofs import roof_fields, roof_summary
from cityweaver.geo.areas import area_name
from cityweaver.geometry import footprint, lod_value, mesh_from_feature
from cityweaver.io.features import Feature
from cityweaver.io.files import expand_inputs
from cityweaver.io.inputs import open_buildings
from cityweaver.quality import bmqi
from cityweaver.quality.validate import validate_feature


def _validation_lod(feature: Any) -> float:
    """2 when the building has LoD2 geometry (validate that), else 1 (a LoD1 baseline)."""
    lods = [lod_value(g.get("lod")) for _, g in feature.geometries()]
    return 2 if any(v >= 2 for v in lods) else 1


def _is_valid(feature: Feature, min_lod: float = 2) -> bool | None:
    """Whether the LoD2.0 validator reports no error (None: nothing it could validate)."""
    report = validate_feature(feature, min_lod=min_lod)
    return None if report is None else not report.errors


def read_with_areas(inputs: Sequence[str | Path], **options: Any
                    ) -> Iterator[tuple[str, Any, int | None]]:
    """(area, Feature, epsg) for every building of every input, one file (= area) at a time."""
    for path in expand_inputs(inputs, empty="folder holds no CityGML / CityJSON file"):
        stream = open_buildings([path], **options)
        area = area_name(path)
        for feature in stream:
            yield area, feature, stream.epsg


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

    def bmqi(self) -> float:
        if self._bmqi is None:
            self._bmqi = float(bmqi.score(self.mesh(), self.footprint()).bmqi)
        return self._bmqi

    def valid(self) -> bool | None:
        if not self._valid_done:
            self._valid, self._valid_done = _is_valid(self.feature), True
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
    row.update(roof_fields(feature, gen, ref.feature, gt))
    row["status"] = STATUS_OK
    row["bmqi_generated"] = float(bmqi.score(gen, ref.footprint()).bmqi)
    row["bmqi_ground_truth"] = ref.bmqi()
    preferred = prefer_generated(feature)
    row["valid_generated"] = _is_valid(preferred, _validation_lod(preferred))
    row["valid_ground_truth"] = ref.valid()
    return row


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
        groups = {area: [r for r in self.rows if r["area"] == area] for area in self.areas}
        groups["overall"] = self.rows
        out = {}
        for area, rows in groups.items():
            out[area] = summarise(rows)
            roofs = roof_summary(rows)
            if roofs:
                out[area]["roofs"] = roofs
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
