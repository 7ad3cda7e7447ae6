"""Building footprints with their attributes, to GeoPackage or GeoJSON through pyogrio (GDAL).

One row per building (the top-level CityObject; its BuildingParts' footprints are unioned in):

- ``id``, ``type``, ``lod`` (the highest LoD of its geometries), ``height`` (metres: the
  ``measuredHeight`` attribute, else the top of its LoD1/LoD2 solid above the ground),
  ``ground_z``, ``height_source``, ``roof_type`` (``cw_roof_type`` where cityweaver generated
  the roof, else the CityGML ``roofType`` code, else null);
- every attribute of the building under its own name (``cw_bmqi``, ``cw_method``,
  ``measuredHeight``, ``uro:…``): numbers, text and booleans as such, lists and objects as
  JSON text; a column whose values mix kinds is text.

The geometry is the 2D footprint as a MultiPolygon (:func:`cityweaver.geometry.targets.
building_input`: LoD0, else the base of the LoD1/LoD2 solid), in the horizontal part of the
input's CRS (``metadata.referenceSystem``; EPSG:10167 JGD2011 VI + height is written as
EPSG:6674), or reprojected to ``crs`` (e.g. EPSG:4326 for RFC 7946 GeoJSON).
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from shapely.geometry import MultiPolygon, Polygon

from cityweaver import log
from cityweaver.errors import InputError
from cityweaver.export.common import lod_order
from cityweaver.geo.crs import horizontal_epsg
from cityweaver.geometry.targets import building_input, generation_targets
from cityweaver.io.atomic import atomic_path
from cityweaver.io.features import Feature

DRIVERS = {"gpkg": ("GPKG", ".gpkg"), "geojson": ("GeoJSON", ".geojson")}
FIXED = ("id", "type", "lod", "height", "ground_z", "height_source", "roof_type")
LAYER = "buildings"


@dataclass
class FootprintTable:
    """Footprints (shapely MultiPolygons) and their columns, one entry per building."""

    geometries: list[MultiPolygon] = field(default_factory=list)
    rows: list[dict[str, Any]] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)  # "id: why" of buildings without one


def _highest_lod(feature: Feature) -> str | None:
    lods = [str(g.get("lod")) for _, g in feature.geometries() if g.get("lod") is not None]
    return max(lods, key=lod_order) if lods else None


def _multi(geom: Any) -> MultiPolygon | None:
    if geom is None or geom.is_empty:
        return None
    if isinstance(geom, Polygon):
        return MultiPolygon([geom])
    if isinstance(geom, MultiPolygon):
        return geom
    polys = [g for g in getattr(geom, "geoms", []) if isinstance(g, Polygon) and not g.is_empty]
    return MultiPolygon(polys) if polys else None


def footprint_row(feature: Feature) -> tuple[MultiPolygon | None, dict[str, Any], str]:
    """(footprint or None, the building's columns, why there is no footprint)."""
    inputs = [building_input(feature, oid) for oid in generation_targets(feature)] \
        or [building_input(feature, feature.id)]
    polys = [b.footprint for b in inputs if b.footprint is not None]
    fp = _multi(shapely.union_all(polys)) if polys else None
    root = feature.root
    attrs = dict(root.get("attributes") or {})
    heights = [b.height for b in inputs if b.height is not None]
    grounds = [b.ground_z for b in inputs if b.ground_z is not None]
    main = next((b for b in inputs if b.height is not None), inputs[0])
    roof = attrs.get("cw_roof_type", attrs.get("roofType"))
    row: dict[str, Any] = {name: value for name, value in attrs.items() if name not in FIXED}
    row.update({"id": feature.id, "type": root.get("type"), "lod": _highest_lod(feature),
                "height": max(heights) if heights else None,
                "ground_z": min(grounds) if grounds else None,
                "height_source": main.height_source or None,
                "roof_type": None if roof is None else str(roof)})
    why = "" if fp is not None else (inputs[0].problem or "no footprint")
    return fp, row, why


def footprint_table(features: Iterable[Feature]) -> FootprintTable:
    table = FootprintTable()
    for f in features:
        fp, row, why = footprint_row(f)
        if fp is None:
            table.skipped.append(f"{f.id}: {why}")
            continue
        table.geometries.append(fp)
        table.rows.append(row)
    return table


def _column(values: list[Any]) -> tuple[np.ndarray, np.ndarray | None]:
    """A typed field array and its null mask (None: no nulls) for one column's values."""
    present = [v for v in values if v is not None]
    null = np.array([v is None for v in values])
    mask = null if null.any() else None
    if present and all(isinstance(v, bool) for v in present):
        return np.array([bool(v) for v in values]), mask
    if present and all(isinstance(v, int) and not isinstance(v, bool) for v in present) \
            and all(-2**63 <= v < 2**63 for v in present):
        return np.array([0 if v is None else v for v in values], np.int64), mask
    if present and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                       for v in present):
        return np.array([np.nan if v is None else float(v) for v in values], np.float64), mask
    text = [None if v is None else v if isinstance(v, str) else
            json.dumps(v, ensure_ascii=False, sort_keys=True) for v in values]
    return np.array(text, dtype=object), mask


def _columns(rows: list[dict[str, Any]]) -> list[str]:
    seen: dict[str, None] = dict.fromkeys(FIXED)
    for row in rows:
        seen.update(dict.fromkeys(row))
    return list(seen)


def reproject(geoms: list[MultiPolygon], src_epsg: int | None, dst_epsg: int | None
              ) -> list[MultiPolygon]:
    """The footprints in ``dst_epsg`` (as they are when either code is None or they agree)."""
    if src_epsg is None or dst_epsg is None or src_epsg == dst_epsg:
        return geoms
    import pyproj

    tr = pyproj.Transformer.from_crs(src_epsg, dst_epsg, always_xy=True)
    return [shapely.transform(g, lambda xy: np.column_stack(tr.transform(xy[:, 0], xy[:, 1])))
            for g in geoms]


def write_footprints(features: Iterable[Feature], epsg: Any, target: str | Path | None,
                     fmt: str, crs: int | None = None) -> FootprintTable:
    """Write the footprints of ``features`` (a stream whose ``epsg`` is read once the first
    feature is in: pass a callable) to ``target`` as ``fmt`` (gpkg / geojson), atomically;
    ``crs``: reproject to this EPSG code. Returns the table written."""
    from pyogrio.raw import write as ogr_write

    if fmt not in DRIVERS:
        raise ValueError(f"footprint formats are {', '.join(DRIVERS)}, not {fmt!r}")
    table = footprint_table(features)
    src = epsg() if callable(epsg) else epsg
    src = horizontal_epsg(int(src)) if src is not None else None
    if src is None:
        log.warn("the input has no CRS (metadata.referenceSystem): footprints are written "
                 "without one")
    if crs is not None and src is None:
        raise InputError(f"cannot reproject to EPSG:{crs}: the input has no CRS")
    dst = crs if crs is not None else src
    geoms = reproject(table.geometries, src, dst)
    names = _columns(table.rows)
    data, masks = [], []
    for name in names:
        arr, mask = _column([row.get(name) for row in table.rows])
        data.append(arr)
        masks.append(np.zeros(len(arr), bool) if mask is None else mask)
    driver, suffix = DRIVERS[fmt]
    wkb = np.array([shapely.to_wkb(g) for g in geoms], dtype=object)
    options: dict[str, Any] = {}
    if fmt == "geojson":
        options["layer_options"] = {"RFC7946": "YES"} if dst == 4326 else {}
    with atomic_path(target, suffix) as tmp, warnings.catch_warnings():
        warnings.filterwarnings("ignore", "'crs' was not provided")  # warned above
        ogr_write(str(tmp), wkb, data, names, field_mask=masks, layer=LAYER, driver=driver,
                  geometry_type="MultiPolygon", crs=f"EPSG:{dst}" if dst else None,
                  **options)
    return table


__all__ = ["DRIVERS", "FIXED", "FootprintTable", "footprint_row", "footprint_table",
           "reproject", "write_footprints"]
