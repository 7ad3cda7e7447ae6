"""One chunk of features through a method: the unit of work, in process or in a worker.

:func:`process_chunk` reads each Building / BuildingPart's footprint and height
(:mod:`cityweaver.geometry.targets`), runs the method on the usable ones, attaches each
solid as a ``lod "2.0"`` Solid with its ``cw_*`` attributes, and writes the rest without
their input LoD2 and with ``cw_method: "failed"`` and the reason (:func:`mark_failed`), with a
warning. The result keeps the outcomes' scores but not their shells, so a
chunk done in a worker process travels back small.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cityweaver import log
from cityweaver.generate.methods import Method
from cityweaver.generate.options import GenerateOptions
from cityweaver.generate.scoring import Outcome
from cityweaver.geometry.shell import solid_geometry
from cityweaver.geometry.targets import (
    BuildingInput,
    building_input,
    disjoint_parts,
    generation_targets,
)
from cityweaver.io.features import Feature


def attach(feature: Feature, oid: str, outcome: Outcome, options: GenerateOptions) -> Feature:
    """Add the outcome's lod "2.0" Solid and cw_* attributes to object ``oid`` (in place)."""
    shell = outcome.shell
    if shell is None:
        raise ValueError(f"{oid}: no solid to attach ({outcome.message})")
    obj = dict(feature.city_objects[oid])
    geoms = [g for g in obj.get("geometry") or [] if str(g.get("lod")) != "2.0"]
    if options.replace_lods:
        geoms = []
    base = len(feature.vertices)
    geoms.append(solid_geometry(shell, offset=base))
    obj["geometry"] = geoms
    obj["attributes"] = {**(obj.get("attributes") or {}), **cw_attributes(outcome)}
    feature.city_objects[oid] = obj
    feature.vertices = np.vstack([feature.vertices.reshape(-1, 3), shell.vertices])
    return feature


def cw_attributes(o: Outcome) -> dict[str, Any]:
    """The per-building cw_* attributes (README: generate); null where BMQI was not computed."""
    r = o.bmqi

    def val(name: str) -> float | None:
        x = getattr(r, name) if r is not None else None
        return round(float(x), 4) if x is not None and math.isfinite(float(x)) else None

    out = {"cw_method": o.method, "cw_rounds": int(o.rounds), "cw_bmqi": val("bmqi"),
           "cw_r_aa": val("r_aa"), "cw_r_fv": val("r_fv"), "cw_r_oe": val("r_oe"),
           "cw_errors": [int(e) for e in o.errors]}
    if o.fallback:
        out["cw_fallback"] = True
    if o.roof_type is not None:
        out["cw_roof_type"] = o.roof_type
    out.update(o.extra)
    return out


FAILED = "failed"


def mark_failed(feature: Feature, oid: str, reason: str, options: GenerateOptions) -> None:
    """An object no solid could be made for: its input LoD2+ geometries are dropped (they
    would pass for the generated result: evaluate would score the input against itself), all
    of them with ``replace_lods``; ``cw_method`` says "failed" and ``cw_failure`` why."""
    obj = dict(feature.city_objects[oid])
    geoms = [g for g in obj.get("geometry") or []
             if not options.replace_lods and str(g.get("lod", ""))[:1] in ("0", "1")]
    obj["geometry"] = geoms
    obj["attributes"] = {**(obj.get("attributes") or {}), "cw_method": FAILED,
                         "cw_failure": reason}
    feature.city_objects[oid] = obj


def drop_lods(feature: Feature, prefixes: tuple[str, ...]) -> None:
    """Remove input geometries whose lod starts with one of ``prefixes`` (strip LoD2 inputs).

    Called before the generated solids are attached, so ``("2",)`` never drops those."""
    if not prefixes:
        return
    for oid, obj in feature.city_objects.items():
        geoms = obj.get("geometry")
        if geoms:
            keep = [g for g in geoms if not str(g.get("lod", "")).startswith(prefixes)]
            feature.city_objects[oid] = {**obj, "geometry": keep}


@dataclass
class ChunkResult:
    """One processed chunk: its features (solids attached) and what the summary needs.

    Outcomes keep their scores but not their shells (already attached), so a chunk done in
    a worker process travels back small."""

    features: list[Feature]
    outcomes: list[Outcome]
    features_seen: int
    failed: int
    counters: dict[str, float] = field(default_factory=dict)  # the method's, this chunk's


def process_chunk(method: Method, chunk: list[Feature], index: int,
                  epsg: int | None) -> ChunkResult:
    """Generate every usable building of one chunk of features, in place.

    ``index`` is the chunk's place in the run: the model's seeds follow it (see
    :meth:`cityweaver.generate.loop.MeshMethod.round_seed`), so a run gives the same
    buildings whether its chunks run in one process or in several.
    """
    before = method.counters()
    jobs: list[tuple[Feature, BuildingInput]] = []
    failed = 0
    for feature in chunk:
        parts = disjoint_parts([building_input(feature, oid)
                                for oid in generation_targets(feature)])
        for b in parts:
            oid = b.object_id
            for w in b.warnings:
                log.warn(f"{oid}: {w}")
            if b.problem:
                failed += 1
                log.warn(f"{oid}: {b.problem}; written without a solid (cw_method: failed)")
                mark_failed(feature, oid, b.problem, method.options)
                continue
            jobs.append((feature, b))
    for feature in chunk:  # inputs are read: now the stripped LoDs may go
        drop_lods(feature, method.options.drop_lods)
    outcomes = method.run([b for _, b in jobs], epsg, index)
    kept: list[Outcome] = []
    for (feature, b), o in zip(jobs, outcomes, strict=True):
        if o.shell is None:
            failed += 1
            reason = o.message or "no solid"
            log.warn(f"{b.object_id}: {reason}; written without a solid (cw_method: failed)")
            mark_failed(feature, b.object_id, reason, method.options)
            continue
        attach(feature, b.object_id, o, method.options)
        o.shell = None
        kept.append(o)
    after = method.counters()
    return ChunkResult(chunk, kept, len(chunk), failed,
                       {k: after[k] - before.get(k, 0) for k in after})
