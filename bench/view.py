"""``cityweaver view`` on a large city: HTML size, write time, and load time, memory and orbit
frame time in headless Chromium (SwiftShader: WebGL on the CPU, no GPU), for N buildings made
by tiling the validated Osaka sample (80 real PLATEAU buildings) on a grid, beside the sample
itself as the reference in the same run.

    python bench/view.py [--buildings 10000] [--json out.json]

Target (issue 20): 10,000 buildings open and orbit smoothly.
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from pathlib import Path

import numpy as np

from cityweaver.io.cityjson import write_stream
from cityweaver.io.features import Feature, ListStream
from cityweaver.io.inputs import open_buildings
from cityweaver.quality.annotate import annotate_feature
from cityweaver.quality.validate import validate_features
from cityweaver.view.browser import Browser
from cityweaver.view.page import ViewOptions, build_page, write_page

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "samples" / "52350301_bldg_6697_op.gml"


def city(n: int, out: Path) -> tuple[Path, Path]:
    """The validated sample, and n buildings tiled from it on a grid (ids made unique)."""
    stream = open_buildings([SAMPLE], lod="all")
    feats = list(stream)
    reports = validate_features(feats)
    feats = [annotate_feature(f, r) for f, r in zip(feats, reports, strict=True)]
    ref = out / "reference.city.json"
    write_stream(ListStream(feats, stream.epsg, stream.metadata), str(ref))
    lo = np.min([f.vertices.min(axis=0) for f in feats], axis=0)
    hi = np.max([f.vertices.max(axis=0) for f in feats], axis=0)
    step = (hi - lo)[:2] + 20.0
    copies = math.ceil(n / len(feats))
    side = math.ceil(math.sqrt(copies))
    tiled: list[Feature] = []
    for c in range(copies):
        shift = np.array([(c % side) * step[0], (c // side) * step[1], 0.0])
        for f in feats:
            if len(tiled) == n:
                break
            new = {f"{k}_c{c}": dict(v, **({"parents": [f"{p}_c{c}" for p in v["parents"]]}
                                          if "parents" in v else {}),
                                     **({"children": [f"{p}_c{c}" for p in v["children"]]}
                                        if "children" in v else {}))
                   for k, v in f.city_objects.items()}
            tiled.append(Feature(f"{f.id}_c{c}", new, f.vertices + shift))
    big = out / f"city{n}.city.json"
    write_stream(ListStream(tiled, stream.epsg, stream.metadata), str(big))
    return ref, big


def measure(browser: Browser, src: Path, out: Path) -> dict[str, float]:
    t = time.perf_counter()
    html, summary = build_page([str(src)], ViewOptions())
    size = write_page(html, out)
    write_s = time.perf_counter() - t
    load_s = browser.open(out)
    assert browser.evaluate("window.cwView.error") is None, browser.evaluate("window.cwView.error")
    stats = browser.evaluate("window.cwView.stats")
    frame_ms = browser.evaluate("window.cwView.orbitFrames(30)")
    mem = browser.memory()
    return {"buildings": summary.buildings["buildings"],
            "triangles": summary.triangles["buildings"], "meshes": summary.chunks,
            "html_mb": size / 1e6, "write_s": write_s, "load_s": load_s,
            "page_ready_ms": stats["loadMs"], "inflate_ms": stats["inflateMs"],
            "build_ms": stats["buildMs"], "first_frame_ms": stats["firstFrameMs"],
            "orbit_frame_ms": frame_ms,
            "js_heap_mb": mem["js_heap_used"] / 1e6, "browser_pss_mb": mem["browser_pss"] / 1e6,
            "errors": len(browser.errors)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--buildings", type=int, default=10000)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        out = Path(d)
        ref, big = city(args.buildings, out)
        rows = {}
        for name, src in (("reference (sample)", ref), (f"{args.buildings} buildings", big)):
            with Browser(1280, 800, timeout=300) as browser:  # a fresh browser: own memory
                rows[name] = measure(browser, src, out / f"{src.stem}.html")
            print(f"{name:20s} " + "  ".join(
                f"{k} {v:.1f}" if isinstance(v, float) else f"{k} {v}"
                for k, v in rows[name].items()), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
