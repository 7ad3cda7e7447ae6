"""Generation speed of the roof model beside the method it replaces, in one run.

    python bench/roof_speed.py                       # held-out NRW tile + Matsumoto buildings
    python bench/roof_speed.py --buildings 300 --methods model,mesh,procedural,lod1
    python bench/roof_speed.py --inputs citygml-de/nrw/A.gml citygml-de/nrw/B.gml ... \
        --buildings 100000 --tiles EXPERIMENT_OUT/tiles-train   # one big process per CRS

The inputs are the ground truth stripped of LoD2 (as held-out measurements give it to the
generator), tiles rendered from it in a ``train`` style. Each method runs in a fresh process
(``cityweaver generate``, one thread, one job: the per-core rate), alternating methods over
``--runs`` rounds; printed per method: buildings, wall and CPU seconds of the process (start-up
and model load included) and of the generation alone (the stream's own clock), buildings per
CPU-second, peak RSS, and the ratio to ``--reference`` (default ``mesh``: the triangle-token
model, the default method before the roof model). One process runs per CRS of the inputs, so
many inputs of one CRS (``--inputs``) measure a city-sized process, whose start-up (torch,
the model, the tile index) is paid once; ``--tiles`` takes tiles already rendered from the
same ground truth (``bench/experiment.py``'s ``tiles-train``) instead of rendering them.
Figures, not a timed test.
"""

from __future__ import annotations

import argparse
import json
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
CORPUS = ROOT.parent / "shared" / "corpus"
INPUTS = ["citygml-de/nrw/LoD2_32_328_5722_1_NW.gml",
          "plateau/20202_matsumoto-shi/54372776_bldg_6697_op.zip"]


def prepare(n: int, folder: Path, inputs: list[str], tiles: Path | None
            ) -> tuple[list[Path], Path]:
    from cityweaver.geometry.strip import strip_lod2
    from cityweaver.imagery.render import render_ortho
    from cityweaver.io.cityjson import write_stream
    from cityweaver.io.features import ListStream
    from cityweaver.io.inputs import open_buildings

    out = []
    epsg = None
    for rel in inputs:
        stream = open_buildings([CORPUS / rel])
        truth = []
        for f in stream:
            s = strip_lod2(f)
            if s is not None:
                out.append((stream.epsg, s))
                truth.append(f)
            if len(truth) >= n // len(inputs):
                break
        epsg = epsg or stream.epsg
        write_stream(ListStream(truth, epsg=stream.epsg), str(folder / f"truth-{len(out)}.json"))
    # one file per CRS (NRW and Japan differ): generate reads one CRS per input
    files = []
    for code in sorted({e for e, _ in out}, key=str):
        p = folder / f"input-{code}.city.json"
        write_stream(ListStream([f for e, f in out if e == code], epsg=code), str(p))
        files.append(p)
    if tiles is None:
        tiles = folder / "tiles"
        render_ortho(sorted(folder.glob("truth-*.json")), tiles, style="train", seed=1)
    return files, tiles


def run(method: str, files: list[Path], tiles: Path, folder: Path) -> dict[str, float]:
    """One `cityweaver generate` process per input file; summed over the files."""
    tot = {"buildings": 0, "wall": 0.0, "cpu": 0.0, "gen_seconds": 0.0, "rss_mb": 0.0}
    for f in files:
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        res = subprocess.run([sys.executable, "-m", "cityweaver", "generate", str(f),
                              "--method", method, "--images", str(tiles), "--threads", "1",
                              "-o", str(folder / f"out-{method}-{f.stem}.json")],
                             capture_output=True, text=True, check=False)
        wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        if res.returncode not in (0, 1):
            raise SystemExit(f"{method}: {res.stderr.strip().splitlines()[-1]}")
        m = re.search(r"generate: (\d+) buildings .*?, ([\d.]+) s,", res.stderr)
        if m is None:
            raise SystemExit(f"{method}: no summary in {res.stderr[-300:]}")
        tot["buildings"] += int(m.group(1))
        tot["gen_seconds"] += float(m.group(2))
        tot["wall"] += wall
        tot["cpu"] += (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        tot["rss_mb"] = max(tot["rss_mb"], after.ru_maxrss / 1024)
    return tot


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--buildings", type=int, default=200,
                   help="in all, an equal share from each input")
    p.add_argument("--methods", default="model,mesh,lod1")
    p.add_argument("--reference", default="mesh")
    p.add_argument("--runs", type=int, default=1)
    p.add_argument("--inputs", nargs="+", default=INPUTS,
                   help="ground-truth files, relative to ../shared/corpus")
    p.add_argument("--tiles", type=Path, default=None,
                   help="tiles already rendered from these inputs' ground truth")
    args = p.parse_args()
    methods = args.methods.split(",")
    with tempfile.TemporaryDirectory(prefix="cw-roof-speed-") as tmp:
        folder = Path(tmp)
        files, tiles = prepare(args.buildings, folder, args.inputs, args.tiles)
        results: dict[str, list[dict[str, float]]] = {m: [] for m in methods}
        for _ in range(args.runs):
            for m in methods:
                results[m].append(run(m, files, tiles, folder))
    best = {m: min(rs, key=lambda r: r["cpu"]) for m, rs in results.items()}
    ref = best.get(args.reference)
    print(f"roof_speed: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
          f"{best[methods[0]]['buildings']} buildings, one thread, best of {args.runs}")
    print("| method | buildings | wall s | CPU s | buildings / CPU s (process) | generation s "
          "| buildings / s (generation) | peak RSS MB | × reference (CPU) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for m, r in best.items():
        rate = r["buildings"] / max(r["cpu"], 1e-9)
        ratio = (ref["cpu"] / max(r["cpu"], 1e-9)) if ref else float("nan")
        print(f"| {m} | {int(r['buildings'])} | {r['wall']:.1f} | {r['cpu']:.1f} | {rate:.1f} | "
              f"{r['gen_seconds']:.1f} | {r['buildings'] / max(r['gen_seconds'], 1e-9):.1f} | "
              f"{r['rss_mb']:.0f} | {ratio:.2f} |")
    print(json.dumps(best))
    return 0


if __name__ == "__main__":
    sys.exit(main())
