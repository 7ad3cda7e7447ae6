"""Throughput of `cityweaver validate` (val3dity checks + LoD2.0 findings + BMQI) on the corpus.

    python bench/validate.py [--corpus ../shared/corpus] [--sources plateau,3dbag,...] [--limit N]

Buildings are read first (reading is not timed: the CityGML importer has its own bench), then
``validate_feature`` runs on one core. Prints buildings per CPU second (process time, so other
jobs on a shared machine do not distort it) and per wall second, per source and overall, and
the error counts per code. Target (issue 3): ≥ 1,000 LoD2 buildings/s on one core.
"""

from __future__ import annotations

import argparse
import time
from collections import Counter
from pathlib import Path

from cityweaver.quality.calibration import SOURCES, source_files
from cityweaver.quality.validate import validate_feature
from cityweaver.sources import open_buildings


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--corpus", default=str(Path(__file__).resolve().parents[1].parent
                                             / "shared" / "corpus"))
    ap.add_argument("--sources", default=",".join(SOURCES))
    ap.add_argument("--limit", type=int, default=None, help="buildings per source")
    args = ap.parse_args()
    corpus = Path(args.corpus)
    total_n, total_t, codes = 0, 0.0, Counter()
    for source in args.sources.split(","):
        feats = []
        for path in source_files(corpus, source):
            feats += list(open_buildings([path], lod="all"))
            if args.limit and len(feats) >= args.limit:
                feats = feats[:args.limit]
                break
        t0, c0 = time.perf_counter(), time.process_time()
        reps = [r for r in (validate_feature(f) for f in feats) if r is not None]
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
        if not reps:
            continue
        invalid = sum(not r.validity for r in reps)
        for r in reps:
            codes.update({e["code"] for e in r.errors})
        print(f"{source:17s} {len(reps):5d} LoD2 buildings  {len(reps) / cpu:7.0f} buildings/s "
              f"per CPU second ({len(reps) / dt:.0f}/s wall)  invalid {invalid / len(reps):.1%}",
              flush=True)
        total_n += len(reps)
        total_t += cpu
    print(f"\nALL {total_n} LoD2 buildings in {total_t:.1f} CPU s: {total_n / total_t:.0f} "
          f"buildings/s on one core (target 1,000)")
    print("buildings per error code:", dict(sorted(codes.items())))


if __name__ == "__main__":
    main()
