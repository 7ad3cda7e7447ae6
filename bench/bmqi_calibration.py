"""BMQI calibration on the whole shared corpus: per-source BMQI distribution of the ground-truth
LoD2 buildings, and how often each deliberately broken copy ranks below its original.

    python bench/bmqi_calibration.py [--corpus ../shared/corpus] [--limit N] [--sources a,b]

Targets (issue 3): median BMQI ≥ 0.95 over the ground truth; ≥ 99 % of (original, broken)
pairs ranked right.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from corpus_sources import SOURCES, source_files

from cityweaver.quality.calibration import Calibration, iter_meshes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--corpus", default=str(Path(__file__).resolve().parents[1].parent
                                             / "shared" / "corpus"))
    ap.add_argument("--limit", type=int, default=None, help="buildings per source (default all)")
    ap.add_argument("--sources", default=",".join(SOURCES))
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = ap.parse_args()
    corpus = Path(args.corpus)
    total = Calibration()
    table = {}
    t0 = time.perf_counter()
    for source in args.sources.split(","):
        cal = Calibration()
        for _, mesh in iter_meshes(source_files(corpus, source), args.limit):
            cal.add(mesh)
        total.original += cal.original
        for k, v in cal.broken.items():
            total.broken[k] += v
        s = cal.summary()
        table[source] = {**s, "ranked_right": cal.ranked_right()}
        if s["n"]:
            print(f"{source:17s} n={s['n']:5d}  median {s['median']:.3f}  p10 {s['p10']:.3f}  "
                  f"p90 {s['p90']:.3f}  min {s['min']:.3f}  ≥0.95: {s['share_ge_0.95']:.1%}  "
                  f"pairs ranked right {cal.pairs_ranked_right():.1%}", flush=True)
    s = total.summary()
    print(f"\nALL               n={s['n']:5d}  median {s['median']:.3f}  "
          f"≥0.95: {s['share_ge_0.95']:.1%}   ({time.perf_counter() - t0:.0f} s)")
    print("median BMQI of broken copies:")
    for k, r in total.ranked_right().items():
        print(f"  {k:20s} median {np.median(total.broken[k]):.3f}   ranked below original "
              f"{r:.2%}")
    print(f"pairs ranked right overall: {total.pairs_ranked_right():.2%}")
    if args.json:
        table["ALL"] = {**s, "ranked_right": total.ranked_right(),
                        "pairs_ranked_right": total.pairs_ranked_right()}
        Path(args.json).write_text(json.dumps(table, indent=1))


if __name__ == "__main__":
    main()
