"""Benchmark: XYZ tiles against world-file / GeoTIFF tiles, and export.

Cuts the sample ortho (and, when the corpus is present, the real Kaga GeoTIFFs) into XYZ
pyramids, times the cut, then times building crops from each kind of source; with the corpus,
also times `export` of a Matsumoto PLATEAU mesh (2,445 buildings) to GeoPackage and glTF.

    python bench/imagery_sources.py
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import shapely

from cityweaver.geometry.targets import building_input, generation_targets
from cityweaver.imagery.crop import building_crop
from cityweaver.imagery.sources import open_tiles
from cityweaver.imagery.tiles import TileIndex, parse_crs
from cityweaver.imagery.xyz import write_pyramid
from cityweaver.io.inputs import open_buildings

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "data/samples/osaka_51357382.city.json"
TILES = ROOT / "data/samples/tiles"
KAGA = ROOT.parent / "shared/corpus/imagery/kaga"
MATSUMOTO = ROOT.parent / "shared/corpus/plateau/20202_matsumoto-shi/54372776_bldg_6697_op.zip"


def crops_per_second(source: Any, footprints: list[Any], crs: Any, repeat: int) -> float:
    building_crop(source, footprints[0], crs)  # tiles into the cache
    t0 = time.perf_counter()
    for _ in range(repeat):
        for fp in footprints:
            building_crop(source, fp, crs)
    return repeat * len(footprints) / (time.perf_counter() - t0)


def pyramid(source: TileIndex, out: Path, zoom: int | None = None) -> tuple[Any, float]:
    t0 = time.perf_counter()
    s = write_pyramid(source, out, zoom=zoom)
    return s, time.perf_counter() - t0


def main() -> None:
    tmp = Path(tempfile.mkdtemp(prefix="cw-bench-imagery-"))
    try:
        run(tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def run(tmp: Path) -> None:
    stream = open_buildings([SAMPLE])
    feats = list(stream)
    crs = parse_crs(stream.epsg)
    fps = [building_input(f, generation_targets(f)[0]).footprint for f in feats]
    wf = TileIndex(TILES)
    print(f"crops, Osaka sample ({len(fps)} buildings, EPSG:{stream.epsg}):")
    print(f"  world-file tile      {crops_per_second(wf, fps, crs, 25):7.0f} crops/s")
    for zoom in (18, 19):
        s, dt = pyramid(wf, tmp / f"osaka{zoom}", zoom)
        rate = crops_per_second(open_tiles(s.out_dir), fps, crs, 25)
        print(f"  XYZ z{zoom} ({s.tiles[zoom]:3d} tiles, cut in {dt:5.1f} s) {rate:7.0f} crops/s")
    if KAGA.is_dir():
        from pyogrio.raw import read as ogr_read

        kfps = [shapely.from_wkb(g) for gj in sorted(KAGA.glob("*.geojson"))
                for g in ogr_read(str(gj))[2]]
        merc = parse_crs(3857)
        tifs = TileIndex(KAGA)
        s, dt = pyramid(tifs, tmp / "kaga")
        print(f"crops, Kaga real orthophotos ({len(kfps)} predicted footprints, EPSG:3857):")
        print(f"  GeoTIFF (rasterio)   {crops_per_second(tifs, kfps, merc, 2):7.0f} crops/s")
        rate = crops_per_second(open_tiles(s.out_dir), kfps, merc, 2)
        print(f"  XYZ z{s.zoom} ({s.tiles[s.zoom]:3d} tiles, cut in {dt:5.1f} s) {rate:7.0f} "
              "crops/s")
    if MATSUMOTO.is_file():
        print(f"export, {MATSUMOTO.name}:")
        for suffix in ("gpkg", "glb"):
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "cityweaver", "export", str(MATSUMOTO),
                            "-o", str(tmp / f"m.{suffix}"), "-q"], check=True)
            size = (tmp / f"m.{suffix}").stat().st_size / 1e6
            print(f"  {suffix:5s} {time.perf_counter() - t0:6.1f} s (import included), "
                  f"{size:.1f} MB")


if __name__ == "__main__":
    main()
