"""Start-up of `cityweaver` commands in CPU time (issue 21): what every run pays before work.

    python bench/startup.py [--runs 5] [--json OUT.json]

Each command runs as a fresh process of the installed console script (``cityweaver`` beside
this Python, else ``python -m cityweaver``), round-robin so that the host's load falls on all
of them alike; the figure is the best of ``--runs`` CPU times (user + sys of the child, from
``os.wait4``), with the median beside it. Commands:

- ``python -c pass`` and ``python -S -c pass``: the interpreter alone, with and without
  ``site`` (site-packages' ``.pth`` files; an editable install adds its import finder there),
  the floor under every figure; ``python -c "import numpy, shapely, click"`` (one BLAS
  thread, as the commands run): the libraries that validate cannot do without, the floor
  under its figure;
- ``cityweaver --version`` (target ≤ 0.06 s), ``cityweaver --help``;
- ``cityweaver validate ONE --report R -q --fail-on never`` on a one-building CityJSON file
  written from ``data/samples/osaka_51357382.city.json`` (target ≤ 0.15 s; the same run that
  ``bench/validate_val3dity.py`` subtracts as start-up);
- ``cityweaver import data/samples/51357382_bldg_6697_op.gml -o OUT -q`` (4 buildings, 54 KB).

The package is byte-compiled first (:mod:`bytecode`: what an installed package has;
``--no-compile`` times whatever is there). The targets are issue 21's; the ratio printed is
figure / target (≤ 1 meets it). Nothing is asserted: this prints measurements.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from bytecode import compile_package

from cityweaver.io.cityjson import CityJSONWriter
from cityweaver.io.inputs import open_buildings

ROOT = Path(__file__).resolve().parent.parent
SAMPLES = ROOT / "data" / "samples"
FLOOR = ("import os; os.environ.setdefault('OPENBLAS_NUM_THREADS', '1'); "
         "import numpy, shapely, click")
TARGETS = {"cityweaver --version": 0.06, "validate (one building)": 0.15}


def cpu_of(cmd: list[str], env: dict[str, str]) -> float:
    """CPU seconds (user + sys) of one child process; it must exit 0 or 1."""
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    assert proc.stderr is not None
    err = proc.stderr.read()
    _, status, usage = os.wait4(proc.pid, 0)
    code = os.waitstatus_to_exitcode(status)
    if code not in (0, 1):
        raise SystemExit(f"{' '.join(cmd)} failed ({code}): {err.decode(errors='replace')}")
    return usage.ru_utime + usage.ru_stime


def commands(tmp: Path) -> dict[str, list[str]]:
    script = Path(sys.executable).parent / "cityweaver"
    cw = [str(script)] if script.exists() else [sys.executable, "-m", "cityweaver"]
    one = tmp / "one.city.json"
    stream = open_buildings([SAMPLES / "osaka_51357382.city.json"], lod="all")
    first = next(iter(stream))
    with CityJSONWriter(str(one), epsg=stream.epsg) as w:
        w.write(first)
    return {
        "python -c pass": [sys.executable, "-c", "pass"],
        "python -S -c pass": [sys.executable, "-S", "-c", "pass"],
        "import numpy, shapely, click": [sys.executable, "-c", FLOOR],
        "cityweaver --version": [*cw, "--version"],
        "cityweaver --help": [*cw, "--help"],
        "validate (one building)": [*cw, "validate", str(one), "--report",
                                    str(tmp / "r.json"), "-q", "--fail-on", "never"],
        "import (4 buildings, 54 KB)": [*cw, "import",
                                        str(SAMPLES / "51357382_bldg_6697_op.gml"), "-o",
                                        str(tmp / "out.city.json"), "-q"],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5, help="runs of each command (best is kept)")
    ap.add_argument("--json", help="write the figures to this JSON file")
    ap.add_argument("--no-compile", action="store_true",
                    help="do not byte-compile the package first")
    args = ap.parse_args()
    if not args.no_compile:
        compile_package()
    env = dict(os.environ)
    with tempfile.TemporaryDirectory() as d:
        cmds = commands(Path(d))
        runs: dict[str, list[float]] = {k: [] for k in cmds}
        for _ in range(args.runs):
            for name, cmd in cmds.items():
                runs[name].append(cpu_of(cmd, env))
    floor = min(runs["python -c pass"])
    width = max(map(len, runs))
    sys.stdout.write(f"CPU seconds, best (median) of {args.runs}; "
                     f"load average {os.getloadavg()[0]:.1f}\n")
    rows = []
    for name, xs in runs.items():
        best, med = min(xs), statistics.median(xs)
        target = TARGETS.get(name)
        vs = f"  target {target:.2f} s: {best / target:.2f} x" if target else ""
        above = ("" if name.startswith(("python", "import")) else
                 f"  (+{best - floor:.3f} over python -c pass)")
        sys.stdout.write(f"{name:<{width}}  {best:.3f} s ({med:.3f}){vs}{above}\n")
        rows.append({"command": name, "best": best, "median": med, "runs": xs,
                     "target": target})
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
