"""Figures for cluster jobs (issue 19): buildings/s of import, validate and generate in one
process, on a LocalCluster of 1 and of 2 workers, the speed-up, and the cluster's overhead.

    nice python bench/cluster.py               # the first 40 NRW tiles (2,065 buildings)
    nice python bench/cluster.py --nrw 60      # more

Each command runs as a user runs it (``python -m cityweaver``, wall-clock time, cluster
start-up included): import on NRW CityGML tiles (one unit per tile; the four Matsumoto zips
hold ~9,700 buildings in only four units, too few to spread and too many for a quick
bench), validate and generate (the shipped roof model) on the import job's shards.
``--jobs 2`` is generate's own multi-process path, for comparison. The per-unit overhead:
(local:1 wall − start-up − single-process wall) / units, start-up being a job of one tiny
unit; against ``--jobs``: (local:2 wall − start-up − ``--jobs 2`` wall) / units. Figures,
not a timed test; run it on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CORPUS = ROOT.parent / "shared" / "corpus"
TINY = ROOT / "data" / "samples" / "51357382_bldg_6697_op.gml"


def run(*args: object) -> float:
    """Wall seconds of ``cityweaver ARGS`` (quiet; a failure stops the bench)."""
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "cityweaver", *map(str, args), "-q"],
                          capture_output=True, text=True, cwd=ROOT)
    if proc.returncode not in (0, 1):
        sys.exit(f"bench/cluster.py: cityweaver {' '.join(map(str, args))} failed:\n"
                 f"{proc.stderr[-2000:]}")
    return time.perf_counter() - t0


def buildings(job: Path) -> int:
    man = json.loads((job / "manifest.json").read_text())
    return sum(int(u["buildings"] or 0) for u in man["units"])


def row(label: str, n: int, seconds: float, base: float | None = None) -> str:
    speed = f"{base / seconds:5.2f}x" if base else "     "
    return f"  {label:<28} {n:6d} buildings {seconds:7.1f} s {n / seconds:8.1f} /s  {speed}"


def bench_command(name: str, args: list[object], tmp: Path, n: int
                  ) -> tuple[list[str], dict[str, float]]:
    """One command single-process, local:1, local:2 (and generate --jobs 2)."""
    lines = [f"{name}:"]
    single_out = tmp / f"{name}_single.city.jsonl"
    t_single = run(name, *args, "-o", single_out) if name != "validate" else \
        run(name, tmp / "imported.city.json", "-o", single_out, "--fail-on", "never")
    lines.append(row("one process", n, t_single))
    times = {"single": t_single}
    for workers in (1, 2):
        times[f"local{workers}"] = run(name, *args, "--cluster", f"local:{workers}",
                                       "-o", tmp / f"{name}_local{workers}")
    lines.append(row("--cluster local:1", n, times["local1"]))
    lines.append(row("--cluster local:2", n, times["local2"], times["local1"]))
    if name == "generate":
        times["jobs2"] = run(name, *args, "--jobs", "2", "-o", tmp / "generate_jobs2.city.jsonl")
        lines.append(row("--jobs 2 (one machine)", n, times["jobs2"], t_single))
    return lines, times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--nrw", type=int, default=40,
                    help="NRW tiles, one unit each (40: 2,065 buildings)")
    a = ap.parse_args()
    tiles = sorted((CORPUS / "citygml-de" / "nrw").glob("*.gml"))[:a.nrw]
    if not tiles:
        sys.exit("bench/cluster.py: needs ../shared/corpus (citygml-de/nrw)")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    with tempfile.TemporaryDirectory(prefix="cw-bench-cluster-") as t:
        tmp = Path(t)
        job = tmp / "import_local2"
        run("import", *tiles, "--cluster", "local:2", "-o", job)  # the shards, warm caches
        n = buildings(job)
        out = [f"cityweaver cluster bench: {os.cpu_count()} cores, {len(tiles)} NRW tiles "
               f"(one unit each), {n} buildings"]
        run("merge", job, "-o", tmp / "imported.city.json")
        shards = sorted(job.glob("*.city.jsonl"))
        gen: dict[str, float] = {}
        times_import: dict[str, float] = {}
        for name, args in (("import", list(tiles)), ("validate", list(shards)),
                           ("generate", list(shards))):
            lines, times = bench_command(name, args, tmp, n)
            out += lines
            gen = times
            if name == "import":
                times_import = times
        startup = {w: run("import", TINY, "--cluster", f"local:{w}", "-o", tmp / f"tiny{w}")
                   for w in (1, 2)}
        out.append(f"cluster start-up + one tiny unit: local:1 {startup[1]:.1f} s, "
                   f"local:2 {startup[2]:.1f} s")
        vs_jobs = (gen["local2"] - startup[2] - gen["jobs2"]) / len(shards)
        out.append(f"generate, local:2 against --jobs 2: {gen['local2'] - gen['jobs2']:+.1f} s "
                   f"in all, {vs_jobs:+.1f} s per unit beyond start-up ({len(shards)} units)")
        per_unit = (times_import["local1"] - startup[1] - times_import["single"]) / len(tiles)
        out.append(f"per-unit overhead of the cluster (import, local:1 against one process): "
                   f"{per_unit * 1000:.0f} ms per unit beyond start-up")
        print("\n".join(out))


if __name__ == "__main__":
    main()
