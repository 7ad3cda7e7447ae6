"""LoD2.0 validation of buildings: val3dity checks, LoD2.0 findings and BMQI, per feature.

For every Building / BuildingPart geometry of LoD ≥ ``min_lod`` (surfaces and solids):

- the val3dity checks of :mod:`cityweaver.quality.checks` (codes 1xx-4xx, 902) and 601
  between the building's solids (:mod:`cityweaver.quality.overlap`),
- LoD2.0 findings, each with the object, geometry index, surface index and measured value:
  1001 LOD2_FACADE_TILTED (a facade — WallSurface, or a facade by the semantics-free
  classification — more than ``tilt_tol`` degrees from vertical), 1002 LOD2_OUTSIDE_FOOTPRINT
  (a surface whose horizontal projection reaches more than ``protrusion_tol`` metres beyond the
  footprint: the building's ground surfaces, else the outline of its projection),
- warning 1003 LOD2_NO_ROOF: a building whose LoD2 geometry has no roof surface (a box),
  (LoD2.0 findings and BMQI only for LoD ≥ 2 geometry, also when ``min_lod`` is lower),
- BMQI of the building (its highest-LoD geometry of every part combined, see bmqi.py).

A building is valid when it has no error (warnings do not count).
"""

from __future__ import annotations

import statistics
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from itertools import islice
from typing import Any

import numpy as np

from cityweaver.geometry import (
    SURFACE_GROUND,
    SURFACE_ROOF,
    SURFACE_WALL,
    lod_value,
    mesh_from_feature,
    mesh_from_geometry,
)
from cityweaver.geometry.footprint import footprints
from cityweaver.geometry.mesh import (
    BUILDING_TYPES,
    SNAP_TOLERANCE,
    BuildingMesh,
    feature_geometries,
    mesh_from_triangles,
    snap_groups,
)
from cityweaver.geometry.surfaces import MESH_TYPES, SurfaceSet
from cityweaver.quality import bmqi
from cityweaver.quality.checks import check_geometries
from cityweaver.quality.overlap import part_overlaps
from cityweaver.quality.records import (
    BUILDING_CODES,
    DESCRIPTIONS,
    IMPLEMENTED,
    NOT_IMPLEMENTED,
    PLANARITY_D2P_TOL,
    PLANARITY_N_TOL,
    GeometryCheck,
    surface_path,
)

LOD2_DESCRIPTIONS = {1001: "LOD2_FACADE_TILTED", 1002: "LOD2_OUTSIDE_FOOTPRINT",
                     1003: "LOD2_NO_ROOF"}
WARNING_CODES = {1003}
DESCRIPTIONS_ALL = {**DESCRIPTIONS, **LOD2_DESCRIPTIONS}


@dataclass
class FeatureReport:
    """Validation result of one building (val3dity's feature shape plus BMQI)."""

    id: str
    type: str = "Building"
    errors: list[dict[str, Any]] = field(default_factory=list)
    warnings: list[dict[str, Any]] = field(default_factory=list)
    primitives: list[dict[str, Any]] = field(default_factory=list)
    bmqi: bmqi.BMQIResult | None = None
    # (object id, geometry index) -> {"tilt_deg": (P,), "outside_m": (P,)} per polygon
    measures: dict[tuple[str, int], dict[str, np.ndarray]] = field(default_factory=dict)

    @property
    def validity(self) -> bool:
        return not self.errors

    @property
    def codes(self) -> list[int]:
        return sorted({e["code"] for e in self.errors})

    def object_codes(self, oid: str) -> list[int]:
        return sorted({e["code"] for e in self.errors if e.get("object") == oid
                       or (e.get("other") or {}).get("object") == oid})

    def as_dict(self) -> dict[str, Any]:
        out = {"id": self.id, "type": self.type, "validity": self.validity,
               "errors": self.errors, "warnings": self.warnings, "primitives": self.primitives}
        if self.bmqi is not None:
            out["bmqi"] = {k: round(v, 6) for k, v in self.bmqi.as_dict().items()}
        return out


def validated_geometries(feature: Any, min_lod: float = 2) -> list[tuple[str, int, dict]]:
    """(object id, geometry index, geometry) of every Building/BuildingPart geometry ≥ min_lod."""
    out = []
    for oid, obj in feature.city_objects.items():
        if obj.get("type") not in BUILDING_TYPES:
            continue
        for gi, g in enumerate(obj.get("geometry") or []):
            if g.get("type") in MESH_TYPES and lod_value(g.get("lod")) >= min_lod:
                out.append((oid, gi, g))
    return out


def _poly_types(feature: Any, oid: str, gi: int, geom: dict, chk: GeometryCheck,
                mesh: Any, cache: dict[int, np.ndarray] | None = None) -> np.ndarray:
    """Surface type per polygon: semantics, else the mesh classification of that geometry.

    ``cache`` (triangles' id → classification) gives a geometry with the very same rings as
    one classified before (Vienna's MultiSurface and Solid of one LoD) that classification."""
    ptype = chk.surfaces.poly_type.copy()
    if (ptype >= 0).all():
        return ptype
    mp = chk.mesh_parts
    key = id(mp["faces"]) if mp is not None else None
    if cache is not None and key in cache:
        guess = cache[key]
    elif mesh is not None and (oid, gi) in zip(mesh.objects, mesh.geometries, strict=True):
        k = list(zip(mesh.objects, mesh.geometries, strict=True)).index((oid, gi))
        guess = mesh.poly_type[mesh.poly_object == k]
    elif mp is not None:
        guess = mesh_from_triangles(mp["vertices"], mp["faces"], mp["face_poly"],
                                    mp["rings"]).poly_type
    else:
        guess = mesh_from_geometry(geom, feature.vertices).poly_type
    if cache is not None and key is not None:
        cache[key] = guess
    if len(guess) == len(ptype):
        ptype[ptype < 0] = guess[ptype < 0]
    return ptype


def _finding(chk: GeometryCheck, code: int, p: int, gtype: str, info: str, value: float
             ) -> None:
    where, path = surface_path(chk.surfaces, p, gtype)
    chk.errors.append({"code": code, "description": LOD2_DESCRIPTIONS[code], "id": where,
                       "info": info, "surface": path, "value": round(float(value), 4)})


def _lod2_findings(entries: list[tuple[GeometryCheck, str, np.ndarray, int]],
                   outside_v: np.ndarray, tilt_tol: float, protrusion_tol: float
                   ) -> list[dict[str, np.ndarray]]:
    """1001/1002 of every (check, geometry type, polygon types, offset of its feature's
    vertices in ``outside_v``) entry of a batch, appended to each check's errors, and the
    per-polygon measures; computed for all the batch's polygons at once."""
    if not entries:
        return []
    sss = [chk.surfaces for chk, *_ in entries]
    n_p = np.array([ss.n_polys for ss in sss])
    p_off = np.concatenate([[0], np.cumsum(n_p)])
    normals = np.concatenate([chk.normals for chk, *_ in entries])
    tilt = np.degrees(np.arcsin(np.clip(np.abs(normals[:, 2]), 0.0, 1.0)))
    rv = np.concatenate([ss.ring_verts + off for ss, (*_, off) in zip(sss, entries, strict=True)])
    rp = np.concatenate([ss.ring_poly + o for ss, o in zip(sss, p_off, strict=False)])
    n_pts = np.bincount(rp, np.concatenate([ss.ring_len for ss in sss]), p_off[-1])
    outside = np.zeros(p_off[-1])
    has = np.flatnonzero(n_pts > 0)
    if len(has):  # ring points are contiguous per polygon: a segmented max
        starts = np.concatenate([[0], np.cumsum(n_pts[has])[:-1]]).astype(np.int64)
        outside[has] = np.maximum.reduceat(outside_v[rv], starts)
    ptype = np.concatenate([e[2] for e in entries])
    facade = ptype == SURFACE_WALL
    tilted = facade & (tilt > tilt_tol)
    beyond = (ptype != SURFACE_GROUND) & (outside > protrusion_tol)
    flagged = np.bincount(np.repeat(np.arange(len(entries)), n_p)[tilted | beyond],
                          minlength=len(entries)) > 0
    tilt_m = np.where(facade, tilt, np.nan)
    out = []
    for i, (chk, gtype, _, _) in enumerate(entries):
        p0, p1 = int(p_off[i]), int(p_off[i + 1])
        if flagged[i]:
            t, o = tilt[p0:p1], outside[p0:p1]
            for p in np.flatnonzero(tilted[p0:p1]).tolist():
                _finding(chk, 1001, p, gtype, f"facade tilted {t[p]:.3f}° from vertical > "
                         f"{tilt_tol}°", t[p])
            for p in np.flatnonzero(beyond[p0:p1]).tolist():
                _finding(chk, 1002, p, gtype, f"reaches {o[p]:.3f} m beyond the footprint > "
                         f"{protrusion_tol} m", o[p])
        out.append({"tilt_deg": tilt_m[p0:p1], "outside_m": outside[p0:p1]})
    return out


def _building_meshes(features: list[Any], min_lod: float,
                     checks: list[dict[tuple[str, int], GeometryCheck]]) -> list[Any]:
    """The BMQI mesh of each building's picked geometries, built from the validator's snapped
    vertices and triangles (no second triangulation); parts are re-snapped together so that
    touching BuildingParts share vertices, as in :func:`mesh_from_feature` (the re-snapping of
    every multi-part building of the batch in one :func:`snap_groups` call)."""
    out: list[Any] = [None] * len(features)
    multi: list[tuple[int, list[dict[str, Any]]]] = []
    single: list[tuple[int, dict[str, Any], list[tuple[str, int]]]] = []
    for k, (feature, chk) in enumerate(zip(features, checks, strict=True)):
        picked = feature_geometries(feature, min_lod)
        found = [chk[g].mesh_parts if g in chk else None for g in picked]
        parts = [p for p in found if p is not None]
        if not picked or len(parts) < len(found):
            out[k] = mesh_from_feature(feature, min_lod)
            continue
        if len(parts) > 1:
            multi.append((k, parts))
            continue
        single.append((k, parts[0], picked))
    _single_meshes(single, out)
    if not multi:
        return out
    n_v = [sum(len(p["vertices"]) for p in parts) for _, parts in multi]
    group = np.repeat(np.arange(len(multi)), n_v)
    merged, remap = snap_groups(np.concatenate([p["vertices"] for _, parts in multi
                                                for p in parts]), group, SNAP_TOLERANCE)
    merged_group = np.empty(len(merged), np.int64)
    merged_group[remap] = group
    m_off = np.searchsorted(merged_group, np.arange(len(multi) + 1))
    v_off = np.cumsum([0] + n_v)
    for j, (k, parts) in enumerate(multi):
        out[k] = _combined_mesh(parts, merged[m_off[j]:m_off[j + 1]],
                                remap[v_off[j]:v_off[j + 1]] - m_off[j])
        picked = feature_geometries(features[k], min_lod)
        out[k].objects, out[k].geometries = [g[0] for g in picked], [g[1] for g in picked]
    return out


def _single_meshes(single: list[tuple[int, dict[str, Any], list[tuple[str, int]]]],
                   out: list[Any]) -> None:
    """:func:`mesh_from_triangles` of every one-geometry building, its degenerate-triangle
    test done once for all of them; buildings whose surfaces lack semantics are classified
    one by one (that needs the mesh)."""
    if not single:
        return
    faces = np.concatenate([mp["faces"] for _, mp, _ in single]).reshape(-1, 3)
    keep = ~((faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2])
             | (faces[:, 0] == faces[:, 2]))
    bounds = np.cumsum([0] + [len(mp["faces"]) for _, mp, _ in single]).tolist()
    typed = [bool((mp["rings"].poly_type >= 0).all()) for _, mp, _ in single]
    for j, (k, mp, picked) in enumerate(single):
        rings = mp["rings"]
        if typed[j] and rings.n_polys:
            sel = keep[bounds[j]:bounds[j + 1]]
            f, fp = mp["faces"][sel], mp["face_poly"][sel]
            ptype = rings.poly_type.astype(np.int8)
            out[k] = BuildingMesh(vertices=mp["vertices"], faces=f, face_type=ptype[fp],
                                  face_poly=fp, semantic=True, surfaces=rings, poly_type=ptype,
                                  poly_object=np.zeros(rings.n_polys, np.int64))
        else:
            out[k] = mesh_from_triangles(mp["vertices"], mp["faces"], mp["face_poly"], rings)
        out[k].objects, out[k].geometries = [g[0] for g in picked], [g[1] for g in picked]


def _combined_mesh(parts: list[dict[str, Any]], merged: np.ndarray, remap: np.ndarray) -> Any:
    """One mesh of several parts' triangles, their vertices ``remap``-ped onto ``merged``."""
    v_off = np.cumsum([0] + [len(p["vertices"]) for p in parts])
    p_off = np.cumsum([0] + [p["rings"].n_polys for p in parts])
    faces = remap[np.concatenate([p["faces"] + o for p, o in zip(parts, v_off, strict=False)])]
    fpoly = np.concatenate([p["face_poly"] + o for p, o in zip(parts, p_off, strict=False)])
    rs = [p["rings"] for p in parts]
    def cat(name):
        return np.concatenate([getattr(r, name) for r in rs])
    rings = SurfaceSet(remap[np.concatenate([r.ring_verts + o
                                             for r, o in zip(rs, v_off, strict=False)])],
                       cat("ring_len"),
                       np.concatenate([r.ring_poly + o for r, o in zip(rs, p_off, strict=False)]),
                       cat("poly_solid"), cat("poly_shell"), cat("poly_face"), cat("poly_sem"),
                       cat("poly_type"),
                       np.repeat(np.arange(len(parts)), [r.n_polys for r in rs]))
    mesh = mesh_from_triangles(merged, faces, fpoly, rings, group=rings.poly_geom)
    mesh.poly_object = rings.poly_geom.copy()
    return mesh


def validate_feature(feature: Any, tilt_tol: float = 1.0, protrusion_tol: float = 0.1,
                     min_lod: float = 2) -> FeatureReport | None:
    """Validate one building; None when it has no Building/BuildingPart geometry ≥ min_lod."""
    return validate_features([feature], tilt_tol, protrusion_tol, min_lod)[0]


def validate_features(features: list[Any], tilt_tol: float = 1.0, protrusion_tol: float = 0.1,
                      min_lod: float = 2) -> list[FeatureReport | None]:
    """:func:`validate_feature` of many buildings at once, with the same results: the checks of
    all their geometries (:func:`check_geometries`), their footprints, BMQI and the distances
    of their points to the footprints are each computed in one batch, which is what makes
    validation fast (per building, each would cost a few hundred small numpy calls)."""
    geoms = [validated_geometries(f, min_lod) for f in features]
    items = [(g, f.vertices) for f, gs in zip(features, geoms, strict=True) for _, _, g in gs]
    done = iter(check_geometries(items))
    checks = [{(oid, gi): next(done) for oid, gi, _ in gs} for gs in geoms]
    todo = [k for k, gs in enumerate(geoms) if gs]
    meshes = _building_meshes([features[k] for k in todo], max(min_lod, 2),
                              [checks[k] for k in todo])
    has = [m is not None and len(m.faces) > 0 for m in meshes]
    fps: list[Any] = [None] * len(todo)
    for k, fp in zip([k for k, h in enumerate(has) if h],
                     footprints([m for m, h in zip(meshes, has, strict=True) if h]), strict=True):
        fps[k] = fp
    scores = bmqi.score_many(meshes, fps)
    xy = [features[k].vertices[:, :2] for k in todo]
    outside = bmqi.outside_distances(np.concatenate(xy) if xy else np.zeros((0, 2)),
                                     np.repeat(np.arange(len(todo)), [len(x) for x in xy]), fps)
    bounds = np.cumsum([0] + [len(x) for x in xy])
    lod2 = [(i, oid, gi, g) for i, k in enumerate(todo) for oid, gi, g in geoms[k]
            if checks[k][(oid, gi)].normals is not None and lod_value(g.get("lod")) >= 2]
    # the geometries in a building's mesh first, so that same-ring twins reuse their types
    picked = [set(zip(m.objects, m.geometries, strict=True)) if m is not None else set()
              for m in meshes]
    order = sorted(range(len(lod2)), key=lambda j: (lod2[j][0], (lod2[j][1], lod2[j][2])
                                                    not in picked[lod2[j][0]]))
    cache: dict[int, np.ndarray] = {}
    types: dict[int, np.ndarray] = {}
    for j in order:
        i, oid, gi, g = lod2[j]
        types[j] = _poly_types(features[todo[i]], oid, gi, g, checks[todo[i]][(oid, gi)],
                               meshes[i], cache)
    measures = _lod2_findings(
        [(checks[todo[i]][(oid, gi)], g.get("type", ""), types[j], int(bounds[i]))
         for j, (i, oid, gi, g) in enumerate(lod2)], outside, tilt_tol, protrusion_tol)
    out: list[FeatureReport | None] = [None] * len(features)
    overlaps = part_overlaps([geoms[k] for k in todo], [checks[k] for k in todo])
    reports = [_feature_report(features[k], geoms[k], checks[k], meshes[i],
                               scores[i] if meshes[i] is not None else None, overlaps[i])
               for i, k in enumerate(todo)]
    for (i, oid, gi, _), meas in zip(lod2, measures, strict=True):
        reports[i].measures[(oid, gi)] = meas
    for i, k in enumerate(todo):
        out[k] = reports[i]
    return out


def _feature_report(feature: Any, geoms: list[tuple[str, int, dict]],
                    checks: dict[tuple[str, int], GeometryCheck], mesh: Any,
                    score: bmqi.BMQIResult | None,
                    overlaps: list[dict] | None = None) -> FeatureReport:
    """One building's report from its checked geometries (LoD2 findings included), mesh,
    BMQI and 601 errors."""
    rep = FeatureReport(feature.id, feature.root.get("type", "Building"))
    rep.bmqi = score
    overlapping = {(o["object"], o["geometry"]) for o in overlaps or []} | {
        (o["other"]["object"], o["other"]["geometry"]) for o in overlaps or []}
    for oid, gi, g in geoms:
        chk = checks[(oid, gi)]
        for e in chk.errors:
            e["object"], e["geometry"] = oid, gi
        rep.errors += chk.errors
        rep.primitives.append({"object": oid, "geometry": gi, "type": g.get("type", ""),
                               "lod": str(g.get("lod")),
                               "validity": not chk.errors and (oid, gi) not in overlapping})
    rep.errors += overlaps or []
    if mesh is not None and len(mesh.faces) and not (mesh.face_type == SURFACE_ROOF).any():
        rep.warnings.append({"code": 1003, "description": LOD2_DESCRIPTIONS[1003], "id": "",
                             "info": "LoD2 geometry without any roof surface (a box?)"})
    return rep


BATCH = 1024  # buildings validated together by validate_stream (check_geometries batch)


def validate_stream(stream: Iterable[Any], tilt_tol: float = 1.0, protrusion_tol: float = 0.1,
                    min_lod: float = 2) -> Iterator[tuple[Any, FeatureReport | None]]:
    """(feature, report or None) for every feature of a stream, in order, ``BATCH`` at a time."""
    it = iter(stream)
    while chunk := list(islice(it, BATCH)):
        reports = validate_features(chunk, tilt_tol, protrusion_tol, min_lod)
        yield from zip(chunk, reports, strict=True)


def parameters(tilt_tol: float, protrusion_tol: float, min_lod: float) -> dict[str, Any]:
    return {"snap_tol": SNAP_TOLERANCE, "planarity_d2p_tol": PLANARITY_D2P_TOL,
            "planarity_n_tol": PLANARITY_N_TOL, "overlap_tol": -1, "tilt_tol_deg": tilt_tol,
            "protrusion_tol_m": protrusion_tol, "min_lod": min_lod}


def build_report(reports: list[FeatureReport], params: dict[str, Any], skipped: int = 0,
                 input_name: str = "") -> dict[str, Any]:
    """The whole report in val3dity's shape (``validity``, ``parameters``, ``all_errors``,
    ``features``), plus the BMQI definition and the codes that are not checked."""
    all_codes = sorted({c for r in reports for c in r.codes})
    n_valid = sum(r.validity for r in reports)
    scores = [r.bmqi.bmqi for r in reports if r.bmqi is not None]
    return {
        "type": "val3dity_report", "producer": "cityweaver validate", "input_file": input_name,
        "validity": n_valid == len(reports),
        "parameters": params,
        "all_errors": all_codes,
        "features_overview": [{"type": "Building", "total": len(reports), "valid": n_valid,
                               "skipped_no_lod2": skipped}],
        "errors_overview": [{"code": c, "description": DESCRIPTIONS_ALL[c], "count": n}
                            for c, n in sorted(Counter(e["code"] for r in reports
                                                       for e in r.errors).items())],
        "checked_codes": IMPLEMENTED + BUILDING_CODES + sorted(LOD2_DESCRIPTIONS),
        "not_checked": [{"code": c, "description": DESCRIPTIONS[c],
                         "note": ("rings are read closed (CityJSON implicitly; the CityGML "
                                  "importer drops the closing point)" if c == 103 else
                                  "not implemented: a geometry without reported errors may "
                                  "still have this one")} for c in NOT_IMPLEMENTED],
        # statistics, not numpy: np.median imports numpy.ma (start-up of a small run)
        "bmqi_overview": ({"median": float(statistics.median(scores)), "min": float(min(scores)),
                           "mean": float(statistics.fmean(scores))} if scores else {}),
        "bmqi_definition": bmqi.definition(),
        "features": [r.as_dict() for r in reports],
    }


__all__ = [
    "FeatureReport",
    "build_report",
    "parameters",
    "validate_feature",
    "validate_features",
    "validate_stream",
    "validated_geometries",
]
