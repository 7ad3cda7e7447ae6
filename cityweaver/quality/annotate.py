"""The validation written back into the buildings: ``cw_*`` attributes and surface measures.

``cityweaver validate -o`` writes the input back with ``cw_bmqi``, ``cw_r_aa``, ``cw_r_fv``,
``cw_r_oe``, ``cw_errors`` on each building (``cw_errors`` on each BuildingPart too) and
``cw_tilt_deg`` / ``cw_outside_footprint_m`` on the semantic surfaces.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cityweaver.geometry.surfaces import MULTISOLID_TYPES, SOLID_TYPES, flatten_geometry
from cityweaver.io.features import Feature
from cityweaver.quality.validate import FeatureReport


def _values_shape(geom: dict[str, Any], flat: list[int | None]) -> Any:
    """Re-nest per-polygon semantic values like the geometry's boundaries."""
    it = iter(flat)
    b = geom.get("boundaries") or []
    gtype = geom.get("type")
    if gtype in SOLID_TYPES:
        return [[next(it) for _ in shell] for shell in b]
    if gtype in MULTISOLID_TYPES:
        return [[[next(it) for _ in shell] for shell in solid] for solid in b]
    return [next(it) for _ in b]


def _round(x: float) -> float | None:
    return None if not np.isfinite(x) else round(float(x), 3)


def _annotate_geometry(geom: dict[str, Any], chk_sem: np.ndarray, meas: dict[str, np.ndarray]
                       ) -> dict[str, Any]:
    """A copy of the geometry whose semantic surfaces carry cw_tilt_deg / cw_outside_footprint_m.

    Surfaces are split so that every polygon has its own semantic object (CityJSON shares them
    between polygons), unless some surface has parent/children links, which splitting would
    break; then each shared surface gets the maximum over its polygons.
    """
    sem = geom.get("semantics")
    if not sem or not sem.get("surfaces"):
        return geom
    surfaces = sem["surfaces"]
    g = dict(geom)
    tilt, outside = meas["tilt_deg"], meas["outside_m"]
    linked = any(("parent" in s or "children" in s) for s in surfaces)
    if linked:
        new = [dict(s) for s in surfaces]
        for si in range(len(new)):
            sel = chk_sem == si
            if sel.any():
                t = np.nanmax(tilt[sel]) if np.isfinite(tilt[sel]).any() else np.nan
                if np.isfinite(t):
                    new[si]["cw_tilt_deg"] = _round(t)
                new[si]["cw_outside_footprint_m"] = _round(outside[sel].max())
        g["semantics"] = {**sem, "surfaces": new}
        return g
    split: list[dict[str, Any]] = []
    flat: list[int | None] = []
    for p, si in enumerate(chk_sem.tolist()):
        if si < 0 or si >= len(surfaces):
            flat.append(None)
            continue
        s = dict(surfaces[si])
        if np.isfinite(tilt[p]):
            s["cw_tilt_deg"] = _round(tilt[p])
        s["cw_outside_footprint_m"] = _round(outside[p])
        flat.append(len(split))
        split.append(s)
    g["semantics"] = {"surfaces": split, "values": _values_shape(geom, flat)}
    return g


def annotate_feature(feature: Feature, rep: FeatureReport | None) -> Feature:
    """A copy of the feature with cw_* attributes on its buildings and semantic surfaces."""
    if rep is None:
        return feature
    objects = {oid: dict(obj) for oid, obj in feature.city_objects.items()}
    root = objects[feature.id]
    attrs = dict(root.get("attributes") or {})
    if rep.bmqi is not None:
        attrs.update(cw_bmqi=round(rep.bmqi.bmqi, 4), cw_r_aa=round(rep.bmqi.r_aa, 4),
                     cw_r_fv=round(rep.bmqi.r_fv, 4), cw_r_oe=round(rep.bmqi.r_oe, 4))
    attrs["cw_errors"] = rep.codes
    root["attributes"] = attrs
    for (oid, gi), meas in rep.measures.items():
        obj = objects[oid]
        if oid != feature.id:
            a = dict(obj.get("attributes") or {})
            a["cw_errors"] = rep.object_codes(oid)
            obj["attributes"] = a
        geoms = list(obj["geometry"])
        ss = flatten_geometry(geoms[gi])
        geoms[gi] = _annotate_geometry(geoms[gi], ss.poly_sem, meas)
        obj["geometry"] = geoms
    return type(feature)(feature.id, objects, feature.vertices)


__all__ = ["annotate_feature"]
