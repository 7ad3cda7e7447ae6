"""Acceptance figures for ``cityweaver generate``: LoD2 stripped from the corpus and regenerated.

    python bench/generate.py                          # procedural, the default corpus sets
    python bench/generate.py --method lod1
    python bench/generate.py --method model --model cityweaver/models/default --images tiles/
    python bench/generate.py --nrw 5                  # add the first 5 NRW tiles

For every input the LoD2 geometries are removed after the footprint and height have been read
(LoD0 / LoD1 / measuredHeight, else the LoD2 base and top for sets that carry only LoD2), a
LoD2.0 solid is generated per building, the result is written as CityJSON and checked against
the schemas, and each building's BMQI and validator errors are counted. Printed per input and
in total: buildings, failed, schema errors, share with BMQI >= 0.9 and no validator error
(target >= 95 %), share by method, buildings/s, and for the model tokens/s of the loop
(``bench/sample.py`` gives the sampler's batch-1 / batched / no-KV-cache figures).
Figures, not a timed test.
"""

from __future__ import annotations

import argparse
import collections
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CORPUS = ROOT.parent / "shared" / "corpus"
DEFAULT_SETS = [
    "plateau/27100_osaka-shi/52350301_bldg_6697_op.gml",
    "plateau/27100_osaka-shi/52350302_bldg_6697_op.gml",
    "plateau/27100_osaka-shi/51357371_bldg_6697_op.gml",
    "plateau/27100_osaka-shi/51357382_bldg_6697_op.gml",
    "plateau/13111_ota-ku/53392633_bldg_6697_2_op.gml",
    "plateau/13104_shinjuku-ku/53394517_bldg_6697_op.gml",
    "plateau/13104_shinjuku-ku/53394525_bldg_6697_2_op.gml",
    "plateau/13101_chiyoda-ku/Issue32_13101-bldg-365.gml",
    "plateau/14201_yokosuka-shi/52397519_bldg_6697_op.gml",
    "plateau/17206_kaga-shi/54363371_bldg_6697_op.gml",
    "cityjson/plateau/13103_minato-ku/japanese.city.json",
    "cityjson/rotterdam/3-20-DELFSHAVEN.city.json",
    "cityjson/rotterdam/rotterdam_subset.json",
    "cityjson/denhaag/denhaag_random_5.city.jsonl",
    "cityjson/denhaag/DH_01_subs.city.json",
    "cityjson/3dbag/tile_901_trimmed.jsonl",
    "cityjson/3dbag/extension.city.jsonl",
    "cityjson/vienna/vienna.jsonl",
    "cityjson/zurich/zurich_subset_lod2.json",
]


def _had_lod2(feature) -> set[str]:
    """Buildings / parts to generate that carry LoD2 geometry in the input."""
    from cityweaver.geometry.targets import generation_targets

    return {oid for oid in generation_targets(feature)
            if any(str(g.get("lod", "")).startswith("2")
                   for g in feature.city_objects[oid].get("geometry") or [])}


class Counting:
    """Pass features through, remembering which objects had LoD2 before generation."""

    def __init__(self, stream):
        self.stream = stream
        self.lod2: set[str] = set()

    @property
    def epsg(self):
        return self.stream.epsg

    @property
    def metadata(self):
        return self.stream.metadata

    def __iter__(self):
        for f in self.stream:
            self.lod2 |= _had_lod2(f)
            yield f


def run_one(path: Path, args) -> dict:
    """Generate one input with LoD2 stripped; the figures of that run."""
    import json

    from cityweaver import log
    from cityweaver.generate import GenerateOptions, RoofParams, generate_stream
    from cityweaver.io.cityjson import write_stream
    from cityweaver.io.cityjson.schema import validate_file
    from cityweaver.io.inputs import open_buildings

    opts = GenerateOptions(drop_lods=("2",), max_rounds=args.max_rounds,
                           patience=args.patience, precision=args.precision,
                           simplify=args.simplify,
                           candidates=args.candidates, roof=RoofParams(pitch_deg=args.pitch),
                           device=args.device, max_faces=args.max_faces,
                           threads=args.threads, jobs=args.jobs)
    src = Counting(open_buildings([str(path)]))
    gen = generate_stream(src, images=args.images, method=args.method, model=args.model,
                          options=opts)
    log.set_quiet(True)  # per-building warnings would drown the table
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out.city.json"
        t0, c0 = time.perf_counter(), _cpu()
        write_stream(gen, str(out))
        seconds, cpu = time.perf_counter() - t0, _cpu() - c0
        schema = validate_file(out)
        doc = json.loads(out.read_text())
    lod2_back = sum(1 for oid in src.lod2 if any(
        g.get("lod") == "2.0" for g in doc["CityObjects"].get(oid, {}).get("geometry", [])))
    recs = gen.summary.records
    good = sum(1 for _, b, e in recs if b is not None and b >= 0.9 and e == 0)
    return {"input": str(path.relative_to(CORPUS)) if CORPUS in path.parents else str(path),
            "buildings": gen.summary.buildings, "failed": gen.summary.failed,
            "had_lod2": len(src.lod2), "lod2_regenerated": lod2_back,
            "schema_errors": len(schema), "good": good,
            "methods": collections.Counter(m for m, _, _ in recs), "seconds": seconds, "cpu": cpu,
            "tokens": gen.counters["tokens"],
            "sampling_s": gen.counters["sampling_seconds"],
            "bmqi": [b for _, b, _ in recs if b is not None],
            "errors": sum(1 for _, _, e in recs if e)}


def _cpu() -> float:
    """CPU seconds of this process and of its finished children (the --jobs workers)."""
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + kids.ru_utime + kids.ru_stime


def _line(r: dict) -> str:
    n = max(r["buildings"], 1)
    return (f"{r['input'][:58]:58s} {r['buildings']:5d} {r['failed']:4d} "
            f"{r['lod2_regenerated']:5d}/{r['had_lod2']:<5d} {r['schema_errors']:3d} "
            f"{100 * r['good'] / n:6.1f}% {r['buildings'] / max(r['seconds'], 1e-9):7.1f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("inputs", nargs="*", help="inputs (default: the corpus LoD2 sets)")
    ap.add_argument("--method", default="procedural", choices=["model", "procedural", "lod1"])
    ap.add_argument("--model", default=None)
    ap.add_argument("--images", default=None)
    ap.add_argument("--max-rounds", type=int, default=10)
    ap.add_argument("--patience", type=int, default=1,
                    help="generate --patience (0 = always --max-rounds)")
    ap.add_argument("--precision", default="fp32", help="generate --precision")
    ap.add_argument("--simplify", type=float, default=1.0, help="generate --simplify")
    ap.add_argument("--candidates", type=int, default=4)
    ap.add_argument("--pitch", type=float, default=30.0)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--max-faces", type=int, default=200)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--jobs", type=int, default=1, help="worker processes (generate --jobs)")
    ap.add_argument("--nrw", type=int, default=0, help="also the first N NRW LoD2 tiles")
    args = ap.parse_args()
    paths = [Path(p) for p in args.inputs] or [CORPUS / s for s in DEFAULT_SETS]
    if args.nrw:
        paths += sorted((CORPUS / "citygml-de" / "nrw").glob("*.gml"))[: args.nrw]
    print(f"{'input':58s} {'bldg':>5s} {'fail':>4s} {'LoD2 back':>11s} {'sch':>3s} "
          f"{'good':>7s} {'bldg/s':>7s}")
    total = collections.Counter()
    methods: collections.Counter = collections.Counter()
    bmqi: list[float] = []
    for p in paths:
        try:
            r = run_one(p, args)
        except Exception as e:  # noqa: BLE001 - a bench reports and goes on
            print(f"{str(p)[-58:]:58s} ERROR {type(e).__name__}: {e}")
            continue
        print(_line(r), flush=True)
        for k in ("buildings", "failed", "had_lod2", "lod2_regenerated", "schema_errors", "good",
                  "seconds", "cpu", "tokens", "sampling_s", "errors"):
            total[k] += r[k]
        methods.update(r["methods"])
        bmqi += r["bmqi"]
    n = max(total["buildings"], 1)
    print(f"\ntotal: {total['buildings']} buildings, {total['failed']} failed, "
          f"{total['lod2_regenerated']}/{total['had_lod2']} LoD2 buildings got a LoD2.0 solid, "
          f"{total['schema_errors']} schema errors")
    print(f"BMQI >= 0.9 and no validator error: {total['good']}/{total['buildings']} "
          f"= {100 * total['good'] / n:.1f}% (target >= 95%); with validator errors: "
          f"{total['errors']}")
    if bmqi:
        import numpy as np
        print(f"BMQI mean {np.mean(bmqi):.3f}, p5 {np.percentile(bmqi, 5):.3f}, "
              f"median {np.median(bmqi):.3f}")
    print("by method: " + ", ".join(f"{k} {v} ({100 * v / n:.1f}%)"
                                    for k, v in sorted(methods.items())))
    print(f"time {total['seconds']:.1f} s, {total['buildings'] / max(total['seconds'], 1e-9):.1f} "
          f"buildings/s ({args.jobs} process(es)); CPU time {total['cpu']:.1f} s, "
          f"{total['buildings'] / max(total['cpu'], 1e-9):.1f} buildings per CPU-s "
          f"(load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs)")
    per_bldg = total["seconds"] / n
    print(f"1 km² of PLATEAU (~3,000 buildings) at this rate: {3000 * per_bldg / 60:.0f} min "
          f"wall with --jobs {args.jobs} (target < 60)")
    if total["tokens"]:
        print(f"model: {total['tokens']} tokens in {total['sampling_s']:.1f} s sampling = "
              f"{total['tokens'] / max(total['sampling_s'], 1e-9):.0f} tokens/s in the loop")
    sys.exit(0)


if __name__ == "__main__":
    main()
