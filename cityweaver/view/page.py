"""The page: layers, colour classes, findings and the ground image packed into one HTML file.

``template.html`` (layout, style) gets three things inlined: the vendored three.js bundle
(``vendor/three-view.min.js``, see ``vendor/README.md``), the viewer's own ``app.js`` and the
base64 payload (:mod:`cityweaver.view.payload`). Nothing is loaded from anywhere else, so the
file opens from disk without a server or a network.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from cityweaver import log
from cityweaver.errors import InputError
from cityweaver.geo.crs import is_geographic
from cityweaver.io.atomic import atomic_output
from cityweaver.io.features import Feature
from cityweaver.io.inputs import open_buildings
from cityweaver.io.jsonable import jsonable
from cityweaver.view import payload
from cityweaver.view.ground import GroundImage, ground_image
from cityweaver.view.legend import SCHEMES, classify
from cityweaver.view.reports import Reports, findings_from_attributes, merge, read_report
from cityweaver.view.scene import (
    CHUNK_VERTICES,
    Layer,
    build_layer,
    in_metres,
    make_chunks,
    scene_origin,
)

VENDORED = "vendor/three-view.min.js"
PLACEHOLDER = re.compile(r"@@TITLE@@|/\*@@THREE@@\*/|/\*@@APP@@\*/|@@DATA@@")
PAGE_FORMAT = 1  # the payload header's "format": bump when app.js reads it differently
LAYER_NAMES = ("generated", "ground truth")  # with --compare; alone, the input is "buildings"
SINGLE_NAME = "buildings"


@dataclass
class ViewOptions:
    """What ``cityweaver view`` was asked for."""

    color_by: str = "cw_bmqi"
    reports: Sequence[str] = ()
    compare: Sequence[str] = ()
    images: str | None = None
    title: str | None = None
    min_lod: float = 1.0
    chunk_vertices: int = CHUNK_VERTICES  # vertices per mesh (smaller: tests of many meshes)


@dataclass
class PageSummary:
    """What went into the page, for the command's summary line."""

    buildings: dict[str, int] = field(default_factory=dict)   # per layer
    triangles: dict[str, int] = field(default_factory=dict)
    skipped: dict[str, int] = field(default_factory=dict)     # without surfaces to show
    chunks: int = 0
    ground: GroundImage | None = None
    epsg: int | None = None


def _text(name: str) -> str:
    return resources.files("cityweaver.view").joinpath(name).read_text(encoding="utf-8")


def _script(source: str) -> str:
    """JavaScript safe inside an inline <script> element."""
    return source.replace("</script", "<\\/script").replace("<!--", "<\\!--")


def _building_json(feature: Feature, reports: Reports, anchor: np.ndarray,
                   origin: np.ndarray, own_findings: bool) -> dict[str, Any]:
    """What the panel shows; ``own_findings``: the report's findings are about this layer
    (the input, not the ground truth it is compared with)."""
    root = feature.root
    attrs = jsonable(root.get("attributes") or {})
    findings = findings_from_attributes(attrs)
    if own_findings:
        findings = reports.findings.get(feature.id, findings)
    return {"id": feature.id, "type": root.get("type"), "attributes": attrs,
            "findings": findings, "evaluation": reports.rows.get(feature.id),
            "parts": [k for k in feature.city_objects if k != feature.id],
            "anchor": [round(float(v), 3) for v in anchor - origin]}


def layer_json(layer: Layer, features: list[Feature], reports: Reports, origin: np.ndarray,
               block: payload.ArrayBlock, own_findings: bool = True,
               chunk_vertices: int = CHUNK_VERTICES) -> dict[str, Any]:
    """One layer's header entry; its chunks' arrays go into ``block``. Evaluation rows
    (RMSE) belong to a pair, so both layers show them; a validate report's findings only the
    layer it was made for (``own_findings``)."""
    layer.chunks = make_chunks(layer.buildings, origin, chunk_vertices)
    attributes = [f.root.get("attributes") or {} for f in features]
    rmse = [reports.rmse(f.id) for f in features]
    buildings = [_building_json(f, reports, b.anchor, origin, own_findings)
                 for f, b in zip(features, layer.buildings, strict=True)]
    codes = [None if b["findings"] is None else
             [e.get("code") for e in b["findings"] if not e.get("warning")] for b in buildings]
    lo = np.min([b.vertices.min(axis=0) for b in layer.buildings], axis=0) - origin
    hi = np.max([b.vertices.max(axis=0) for b in layer.buildings], axis=0) - origin
    return {
        "name": layer.name,
        "bbox": [*lo.round(3).tolist(), *hi.round(3).tolist()],
        "buildings": buildings,
        "schemes": {s: classify(s, attributes, rmse, codes).to_json() for s in SCHEMES},
        "chunks": [{"b0": c.b0, "b1": c.b1, "positions": block.add(c.positions),
                    "indices": block.add(c.indices), "firstVertex": block.add(c.first_vertex),
                    "firstIndex": block.add(c.first_index)} for c in layer.chunks],
    }


def _read_layer(name: str, inputs: Sequence[str], min_lod: float
                ) -> tuple[Layer, list[Feature], int, int | None]:
    stream = open_buildings(list(inputs), lod="all")
    layer, features, skipped = build_layer(name, in_metres(stream), min_lod)
    if not layer.buildings:
        raise InputError(f"no building with LoD ≥ {min_lod:g} surfaces to show",
                         ", ".join(map(str, inputs)))
    return layer, features, skipped, stream.epsg


def build_page(inputs: Sequence[str], options: ViewOptions) -> tuple[str, PageSummary]:
    """The HTML text of the page and what went into it."""
    if options.color_by not in SCHEMES:
        raise InputError(f"unknown --color-by {options.color_by!r}; one of {', '.join(SCHEMES)}")
    reports = merge(*(read_report(p) for p in options.reports))
    read = [_read_layer(LAYER_NAMES[0] if options.compare else SINGLE_NAME, inputs,
                         options.min_lod)]
    if options.compare:
        read.append(_read_layer(LAYER_NAMES[1], options.compare, options.min_lod))
    epsg = read[0][3]
    if len(read) > 1 and read[1][3] != epsg:
        raise InputError(f"the ground truth is in EPSG:{read[1][3]}, the input in EPSG:{epsg}"
                         "; import both into one CRS", ", ".join(options.compare))
    layers = [r[0] for r in read]
    known = {f.id for r in read for f in r[1]}
    unknown = (set(reports.findings) | set(reports.rows)) - known
    if unknown:
        log.warn(f"{len(unknown)} building id(s) of --report are not among the buildings shown,"
                 f" e.g. {sorted(unknown)[0]}")
    origin = scene_origin(layers)
    block = payload.ArrayBlock()
    summary = PageSummary(epsg=epsg)
    layer_entries = []
    for i, (layer, features, skipped, _) in enumerate(read):
        layer_entries.append(layer_json(layer, features, reports, origin, block, i == 0,
                                        options.chunk_vertices))
        summary.buildings[layer.name] = len(layer.buildings)
        summary.triangles[layer.name] = layer.n_triangles
        summary.skipped[layer.name] = skipped
        summary.chunks += len(layer.chunks)
    ground = None
    if options.images and is_geographic(epsg):
        log.warn("--images is ignored for buildings in a geographic CRS (degrees); import "
                 "them into a projected one (cityweaver import --crs auto)")
    elif options.images:
        lo = np.min([e["bbox"][:2] for e in layer_entries], axis=0) + origin[:2]
        hi = np.max([e["bbox"][3:5] for e in layer_entries], axis=0) + origin[:2]
        summary.ground = ground_image(options.images, (*lo, *hi), epsg)
        if summary.ground is not None:
            w = summary.ground.window
            ground = {"image": block.add_bytes(summary.ground.jpeg), "mime": "image/jpeg",
                      "center": [w.cx - origin[0], w.cy - origin[1]], "side": w.side}
    first = str(inputs[0])
    title = options.title or ("stdin" if first == "-" else Path(first).name)
    header = {"format": PAGE_FORMAT, "title": title, "epsg": epsg,
              "origin": origin.tolist(), "colorBy": options.color_by, "schemes": list(SCHEMES),
              "layers": layer_entries, "ground": ground}
    data = payload.encode(payload.pack(header, block))
    parts = {"@@TITLE@@": _escape(title), "/*@@THREE@@*/": _script(_text(VENDORED)),
             "/*@@APP@@*/": _script(_text("app.js")), "@@DATA@@": data}
    # one pass over the template: nothing inserted is searched for placeholders again
    html = PLACEHOLDER.sub(lambda m: parts[m.group(0)], _text("template.html"))
    return html, summary


def _escape(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


def write_page(html: str, target: str | Path | None) -> int:
    """Write the page atomically (``None`` / ``-``: stdout); its size in bytes."""
    data = html.encode("utf-8")
    with atomic_output(target, "wb") as fh:
        fh.write(data)
    return len(data)


__all__ = ["LAYER_NAMES", "PageSummary", "ViewOptions", "build_page", "layer_json",
           "write_page"]
