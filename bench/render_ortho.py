"""Benchmark: render-ortho over 1 km² at 0.25 m (synthetic dense gabled houses) and, when the
corpus is present, over the Osaka PLATEAU file. Prints seconds and megapixels.

    python bench/render_ortho.py [--gsd 0.25] [--houses 50]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from cityweaver.imagery.render import Scene, plan_tiles, render_tile, shade, write_tile

ROOT = Path(__file__).resolve().parent.parent
OSAKA = ROOT.parent / "shared/corpus/plateau/27100_osaka-shi/52350302_bldg_6697_op.gml"


def gabled_house(x0: float, y0: float, w: float = 12.0, d: float = 9.0, h: float = 6.0,
                 ridge: float = 3.0) -> np.ndarray:
    """The two roof triangles pairs of a gabled house (walls are invisible from above)."""
    v = np.array([[0, 0, h], [w, 0, h], [w, d, h], [0, d, h], [0, d / 2, h + ridge],
                  [w, d / 2, h + ridge]]) + [x0, y0, 0]
    return v[np.array([[0, 1, 5], [0, 5, 4], [3, 4, 5], [3, 5, 2]])]


def synthetic_scene(n: int) -> Scene:
    """n × n houses on a 1 km square (CRS unknown: one grid tile)."""
    step = 1000.0 / n
    scene = Scene(None)
    for i in range(n):
        for j in range(n):
            t = gabled_house(i * step + 2, j * step + 2, w=step * 0.6, d=step * 0.5)
            vis, rgb = shade(t, f"h{i}-{j}")
            scene.tris.append(t[vis])
            scene.rgb.append(rgb[vis])
    return scene


def time_scene(scene: Scene, gsd: float, out: Path) -> tuple[float, float, int]:
    tris, rgb = scene.arrays()
    t0 = time.perf_counter()
    mpx = 0.0
    for tile, sel, xy in plan_tiles(tris, scene.epsg, gsd):
        img = render_tile(tile, tile.uv(xy[..., 0], xy[..., 1]), tris[sel, :, 2], rgb[sel])
        write_tile(tile, img, out)
        mpx += tile.width * tile.height / 1e6
    return time.perf_counter() - t0, mpx, len(tris)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--gsd", type=float, default=0.25)
    ap.add_argument("--houses", type=int, default=50, help="houses per side of the 1 km square")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        s, mpx, k = time_scene(synthetic_scene(a.houses), a.gsd, Path(tmp))
        print(f"synthetic 1 km², {a.houses ** 2} houses, {k} roof triangles, gsd {a.gsd} m: "
              f"{mpx:.1f} Mpx in {s:.1f} s (rasterise + shade + noise + JPEG write)")
        if OSAKA.is_file():
            from cityweaver.imagery.render import render_ortho

            r = render_ortho([OSAKA], Path(tmp) / "osaka", gsd=a.gsd)
            print(f"Osaka 52350302 ({r.buildings} buildings, {r.triangles} roof triangles): "
                  f"{len(r.tiles)} tiles, {r.pixels / 1e6:.1f} Mpx in {r.seconds:.1f} s "
                  f"(including CityGML import)")


if __name__ == "__main__":
    main()
