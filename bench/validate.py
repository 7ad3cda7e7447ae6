"""Throughput of `cityweaver validate` (val3dity checks + LoD2.0 findings + BMQI) on the corpus.

    python bench/validate.py [--corpus ../shared/corpus] [--sources plateau,3dbag,...] [--limit N]
                             [--repeat N] [--dump OUT.json | --compare BASE.json]

Buildings are read first (reading is not timed: the CityGML importer has its own bench), then
``validate_features`` runs on one core, ``BATCH`` buildings at a time as in
``cityweaver validate``. Prints buildings per CPU second (process time, so other
jobs on a shared machine do not distort it) and per wall second, per source and overall, and
the error counts per code. Target (issue 3): ≥ 1,000 LoD2 buildings/s on one core.

``--dump`` writes every building's report (errors with their values, warnings, BMQI and its
components unrounded, per-polygon tilt / outside measures) to a JSON file; ``--compare`` checks
the current code against such a dump (errors identical, numbers within 1e-9) and prints every
difference — the correctness oracle for optimisations.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections import Counter
from pathlib import Path
from typing import Any

from corpus_sources import SOURCES, source_files

from cityweaver.io.inputs import open_buildings
from cityweaver.quality.validate import BATCH, FeatureReport, validate_features

TOL = 1e-9


def _record(r: FeatureReport) -> dict[str, Any]:
    """Everything a report decides, in JSON (NaN as None)."""
    def clean(xs):
        return [None if not math.isfinite(x) else x for x in xs]
    return {"errors": r.errors, "warnings": r.warnings, "primitives": r.primitives,
            "bmqi": r.bmqi.as_dict() if r.bmqi is not None else None,
            "measures": {f"{o}|{g}": {k: clean(v.tolist()) for k, v in m.items()}
                         for (o, g), m in r.measures.items()}}


def _diff(a: Any, b: Any, path: str = "") -> list[str]:
    """Differences between two JSON values (floats within TOL)."""
    if isinstance(a, dict) and isinstance(b, dict):
        if a.keys() != b.keys():
            return [f"{path}: keys {sorted(a)} != {sorted(b)}"]
        return [d for k in a for d in _diff(a[k], b[k], f"{path}.{k}")]
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{path}: length {len(a)} != {len(b)}"]
        return [d for i, (x, y) in enumerate(zip(a, b, strict=True))
                for d in _diff(x, y, f"{path}[{i}]")]
    if isinstance(a, float) and isinstance(b, float | int) and not isinstance(b, bool):
        return [] if abs(a - b) <= TOL else [f"{path}: {a!r} != {b!r}"]
    return [] if a == b else [f"{path}: {a!r} != {b!r}"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--corpus", default=str(Path(__file__).resolve().parents[1].parent
                                             / "shared" / "corpus"))
    ap.add_argument("--sources", default=",".join(SOURCES))
    ap.add_argument("--limit", type=int, default=None, help="buildings per source")
    ap.add_argument("--repeat", type=int, default=1, help="best CPU time of N runs per source")
    ap.add_argument("--dump", help="write every building's report to this JSON file")
    ap.add_argument("--compare", help="compare every building's report with this dump")
    args = ap.parse_args()
    corpus = Path(args.corpus)
    total_n, total_t, codes = 0, 0.0, Counter()
    records: dict[str, Any] = {}
    for source in args.sources.split(","):
        feats = []
        for path in source_files(corpus, source):
            feats += list(open_buildings([path], lod="all"))
            if args.limit and len(feats) >= args.limit:
                feats = feats[:args.limit]
                break
        cpu, dt = float("inf"), float("inf")
        for _ in range(args.repeat):  # best of N: other jobs on a shared machine only add time
            t0, c0 = time.perf_counter(), time.process_time()
            reps = [r for i in range(0, len(feats), BATCH)
                    for r in validate_features(feats[i:i + BATCH]) if r is not None]
            dt = min(dt, time.perf_counter() - t0)
            cpu = min(cpu, time.process_time() - c0)
        if not reps:
            continue
        invalid = sum(not r.validity for r in reps)
        for i, r in enumerate(reps):
            codes.update({e["code"] for e in r.errors})
            if args.dump or args.compare:
                records[f"{source}|{i}|{r.id}"] = _record(r)
        print(f"{source:17s} {len(reps):5d} LoD2 buildings {cpu:6.2f} CPU s "
              f"{len(reps) / cpu:7.0f} buildings/s per CPU second ({len(reps) / dt:.0f}/s wall)"
              f"  invalid {invalid / len(reps):.1%}", flush=True)
        total_n += len(reps)
        total_t += cpu
    print(f"\nALL {total_n} LoD2 buildings in {total_t:.1f} CPU s: {total_n / total_t:.0f} "
          f"buildings/s on one core (target 1,000)")
    print("buildings per error code:", dict(sorted(codes.items())))
    if args.dump:
        Path(args.dump).write_text(json.dumps(records))
    if args.compare:
        _report_diffs(json.loads(Path(args.compare).read_text()), json.loads(json.dumps(records)))


def _report_diffs(base: dict[str, Any], new: dict[str, Any]) -> None:
    """Print the differences on the buildings both runs have (``--limit`` runs cover a prefix)."""
    common = [k for k in new if k in base]
    diffs = [d for k in common for d in _diff(base[k], new[k], k)]
    bad = {d.split(".")[0].split(":")[0].split("[")[0] for d in diffs}
    print(f"compare: {len(common)} buildings in both ({len(new) - len(common)} only new, "
          f"{len(base) - len(common)} only in the base), {len(bad)} with differences "
          f"({len(diffs)} values)")
    for d in diffs[:40]:
        print("  ", d)


if __name__ == "__main__":
    main()
