"""`cityweaver validate` against val3dity: per-geometry agreement and CPU time, file by file.

    python bench/validate_val3dity.py --val3dity /path/to/val3dity [--runs 3] [FILE ...]
    python bench/validate_val3dity.py                # ours only (says so): timings, no agreement
    python bench/validate_val3dity.py --issue-only   # only the five files of issue 21's table

Without FILEs it takes issue 21's files (Rotterdam Delfshaven, NRW ground truth tile
LoD2_32_360_5641, PLATEAU 52350302, 3DBAG 5870, Vienna), the procedural ``generate`` output of
that NRW tile (made once), and then every other LoD≥2 file of ``../shared/corpus``. CityGML
inputs are imported once with ``cityweaver import`` into a cache folder (``--cache``, default
``/tmp/cityweaver-val3dity-bench``), so both tools validate the very same CityJSON file; files
without LoD≥2 geometry are skipped.

Each run is a fresh process of each tool, alternating: val3dity on the file, ``cityweaver
validate`` on the file, ``cityweaver validate`` on a one-building copy of it (our start-up: the
imports and the reading of a file, what every run pays). Both tools write their JSON report in
every timed run. CPU time (user + sys of the child, ``os.wait4``) is what is compared, medians
of ``--runs`` runs, because the machine may be shared: wall time is printed too. The package is
byte-compiled first, as an installed one is (``bench/bytecode.py``; ``--no-compile`` not).

Agreement is per geometry: every Building/BuildingPart geometry of LoD ≥ 2 that ``cityweaver
validate`` checks is valid or invalid for each tool (val3dity's error ids name the object and
the geometry index, ``coid=X|geom=N|...``; a 601 makes both geometries of its pair invalid).
Every geometry where the two disagree, and every geometry that both call invalid with different
codes, is listed by id with both codes and, where it is known, the reason (``REASONS``).
No timing is asserted anywhere; this prints measurements.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

from bytecode import compile_package

from cityweaver.io.cityjson import CityJSONWriter
from cityweaver.io.inputs import open_buildings
from cityweaver.quality.validate import validated_geometries

ROOT = Path(__file__).resolve().parent.parent
CORPUS = ROOT.parent / "shared" / "corpus"

ISSUE_FILES = [
    ("Rotterdam Delfshaven", "cityjson/rotterdam/3-20-DELFSHAVEN.city.json"),
    ("NRW ground truth", "citygml-de/nrw/LoD2_32_360_5641_1_NW.gml"),
    ("PLATEAU 52350302", "plateau/27100_osaka-shi/52350302_bldg_6697_op.gml"),
    ("3DBAG 5870", "cityjson/3dbag/5870_ext.jsonl"),
    ("Vienna", "cityjson/vienna/vienna.jsonl"),
]
REST = ["cityjson/rotterdam/*.json", "cityjson/3dbag/*.json*", "cityjson/denhaag/*.json*",
        "cityjson/zurich/*.json", "cityjson/plateau/*/*.json", "plateau/*/*.gml",
        "plateau/*/*.zip", "plateau/*/citygml3/*.gml", "citygml-nl/*/*.gml",
        "citygml-de/nrw/*.gml"]

# Known reasons of the differences that remain, by geometry id ("object|geom=N"); the bench
# prints them beside each difference. Anything not listed here is unexplained.
REASONS: dict[str, str] = {
    "{AA2C1789-AA4E-449B-AA92-530FF1A2077B}|geom=0":
        "deliberate: face 6 is an 11.3 m x 1 mm vertical strip, its 1 mm just above the snap "
        "tolerance (d² = 1.0000000000066e-6): a valid polygon. val3dity's 104 comes from "
        "rounding in its projection after it shifts the file by its minimum x, y: the same "
        "polygon alone in a file is valid for val3dity too",
    "BLD_7c1d58f7-01a0-47f2-8906-da0ec490c335|geom=0":
        "204 at the threshold, order-dependent in val3dity: same CDT (6 triangles); val3dity "
        "measures against the first triangle its CDT lists, itself 6.7° off, and gets 21.9°; "
        "against the fitted plane the worst triangle is 15.2°",
    "BLD_3aa6b5a7-22a4-4143-9edd-81b546618645|geom=0":
        "204 at the threshold, order-dependent in val3dity: same CDT; the worst triangle is "
        "22.6° off the fitted plane, but val3dity's first triangle deviates 18.8° the same way",
    "BLD_6d0a47ce-daa1-415a-95c5-0fbfc656210e|geom=0":
        "204 at the threshold, order-dependent in val3dity: 3 triangles, the worst 24.4° off "
        "the fitted plane; val3dity's first triangle is (by its verdict) that one's neighbour "
        "in direction",
    "UUID_LOD2_011630-201d335f-8ee9-4ffc-adca_2|geom=1":
        "codes only: val3dity's shell builder reports each face it cannot add, 303 or 307 "
        "depending on the faces added before it; the shell has an edge with > 2 faces (303)",
    "BLD_c400d2bd-32ca-4560-8eff-74ed70e6211d|geom=0":
        "codes only: face 24 is a 0.7 mm wide bow-tie (a 4-point ring whose edges cross in the "
        "least-squares plane, 0.37 mm off it): 104 here; val3dity's projection keeps it simple",
}


# running the tools -----------------------------------------------------------------------------
def timed(cmd: list[str]) -> tuple[float, float, int, str]:
    """(CPU seconds user+sys, wall seconds, exit code, stderr) of one child process."""
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    err = proc.stderr.read().decode("utf-8", "replace")
    _, status, usage = os.wait4(proc.pid, 0)
    return (usage.ru_utime + usage.ru_stime, time.perf_counter() - start,
            os.waitstatus_to_exitcode(status), err)


def ours_cmd(path: Path, report: Path) -> list[str]:
    return [sys.executable, "-m", "cityweaver", "validate", str(path), "--report", str(report),
            "--fail-on", "never", "-q"]


def val3dity_cmd(exe: str, path: Path, report: Path) -> list[str]:
    return [exe, str(path), "--report", str(report)]


def prepare(src: Path, cache: Path) -> tuple[Path, Path] | None:
    """(CityJSON file both tools read, one-building copy) for ``src``, made once in ``cache``;
    None when ``src`` has no building with LoD ≥ 2 geometry."""
    cache.mkdir(parents=True, exist_ok=True)
    rel = src.resolve().relative_to(CORPUS.resolve()) if src.resolve().is_relative_to(
        CORPUS.resolve()) else Path(src.name)
    stem = str(rel).replace("/", "__")
    if src.suffix.lower() in (".json", ".jsonl"):
        data = src
    else:
        data = cache / f"{stem}.city.json"
        if not data.exists():
            _, _, code, err = timed([sys.executable, "-m", "cityweaver", "import", str(src),
                                        "-o", str(data)])
            if code != 0:
                print(f"  import failed on {src}: {err.strip().splitlines()[-1:]}")
                return None
    one = cache / f"{stem}.one{'.city.jsonl' if data.suffix == '.jsonl' else '.city.json'}"
    none = cache / f"{stem}.nolod2"
    if none.exists():
        return None
    if not one.exists():
        stream = open_buildings([data], lod="all")
        first = next((f for f in stream if validated_geometries(f)), None)
        if first is None:
            none.touch()
            return None
        with CityJSONWriter(str(one), seq=one.suffix == ".jsonl", epsg=stream.epsg) as w:
            w.write(first)
    return data, one


# reading the reports ---------------------------------------------------------------------------
GEOM_ID = re.compile(r"coid=(.*?)\|geom=(\d+)")


def ours_geometries(report: dict[str, Any]) -> dict[str, set[int]]:
    """Codes per validated geometry ("object|geom=N") of a cityweaver report."""
    out: dict[str, set[int]] = {}
    for f in report["features"]:
        for p in f["primitives"]:
            out[f"{p['object']}|geom={p['geometry']}"] = set()
        for e in f["errors"]:
            if e["code"] >= 1000:  # our LoD2.0 findings: val3dity has no such check
                continue
            keys = [f"{e['object']}|geom={e['geometry']}"]
            if "other" in e:
                keys.append(f"{e['other']['object']}|geom={e['other']['geometry']}")
            for k in keys:
                out.setdefault(k, set()).add(e["code"])
    return out


def val3dity_primitives(path: Path) -> dict[str, list[tuple[str, int, str, str]]]:
    """Per Building, its primitives in val3dity's order: (object, geometry index, type, lod
    as val3dity spells it) of the building's own geometries, then of each child's."""
    out: dict[str, list[tuple[str, int, str, str]]] = {}

    def lod(g: dict[str, Any]) -> str:
        v = g.get("lod")
        return f"{v:f}" if isinstance(v, (int, float)) else str(v)

    def add(objects: dict[str, Any]) -> None:
        for oid, o in objects.items():
            if o.get("type") != "Building":
                continue
            prims = [(oid, i, g.get("type"), lod(g)) for i, g in enumerate(o.get("geometry", []))]
            for child in o.get("children", []) or []:
                c = objects.get(child, {})
                prims += [(child, i, g.get("type"), lod(g))
                          for i, g in enumerate(c.get("geometry", []))]
            out[oid] = prims

    with open(path, encoding="utf-8") as fh:
        first = fh.readline()
        try:
            doc = json.loads(first)
        except json.JSONDecodeError:
            doc = json.loads(first + fh.read())
        add(doc.get("CityObjects", {}))
        for line in fh:
            if line.strip():
                add(json.loads(line).get("CityObjects", {}))
    return out


def fix_601(pair: list[str], prims: list[tuple[str, int, str, str]]) -> list[str]:
    """The two solids val3dity 2.6.0 means by a 601's ids. It numbers the overlapping pair
    within the LoD's *solids* but prints the ids of the LoD's *primitives* at those numbers
    (do_primitives_interior_overlap skips MultiSurfaces when it makes its Nef polyhedra), so
    when a part has a MultiSurface before its Solid (Vienna) the printed ids are the wrong
    geometries. Mapped back here: the k-th primitive of that LoD → its k-th solid."""
    where = {f"{o}|geom={g}": (o, g, t, lod) for o, g, t, lod in prims}
    if not all(p in where for p in pair):
        return pair
    lod = where[pair[0]][3]
    group = [p for p in prims if p[3] == lod]
    solids = [p for p in group if p[2] in ("Solid", "CompositeSolid")]
    keys = [f"{o}|geom={g}" for o, g, _, _ in group]
    out = []
    for p in pair:
        k = keys.index(p)
        out.append(f"{solids[k][0]}|geom={solids[k][1]}" if k < len(solids) else p)
    return out


def val3dity_geometries(report: dict[str, Any], prims: dict[str, list] | None = None
                        ) -> dict[str, set[int]]:
    """Codes per geometry named in val3dity's error ids (601 names both of its pair, with
    :func:`fix_601`'s correction when ``prims`` are given)."""
    out: dict[str, set[int]] = {}
    for f in report.get("features", []):
        for e in f.get("errors", []):
            ids = [f"{m.group(1)}|geom={m.group(2)}"
                   for m in GEOM_ID.finditer(str(e.get("id", "")))]
            if int(e["code"]) == 601 and prims is not None and len(ids) == 2:
                ids = fix_601(ids, prims.get(f.get("id"), []))
            for k in ids:
                out.setdefault(k, set()).add(int(e["code"]))
    return out


def compare(ours: dict[str, set[int]], theirs: dict[str, set[int]]) -> dict[str, Any]:
    """Valid/invalid agreement over our validated geometries, and the differences."""
    n = len(ours)
    valid_diff, code_diff = [], []
    for gid, codes in ours.items():
        t = theirs.get(gid, set())
        if bool(codes) != bool(t):
            valid_diff.append((gid, sorted(codes), sorted(t)))
        elif codes != t:
            code_diff.append((gid, sorted(codes), sorted(t)))
    return {"geometries": n, "agree": n - len(valid_diff), "valid_diff": valid_diff,
            "code_diff": code_diff,
            "ours_invalid": sum(bool(c) for c in ours.values()),
            "val3dity_invalid": sum(bool(theirs.get(g)) for g in ours)}


# main ------------------------------------------------------------------------------------------
def generated(cache: Path) -> Path | None:
    """``cityweaver generate --method procedural`` of the NRW ground-truth tile, made once in
    the cache (issue 21: val3dity finds 601 in generated part-heavy buildings)."""
    out = cache / "generated_LoD2_32_360_5641_procedural.city.json"
    if not out.exists():
        src = prepare(CORPUS / ISSUE_FILES[1][1], cache)
        if src is None:
            return None
        _, _, code, err = timed([sys.executable, "-m", "cityweaver", "generate", str(src[0]),
                                 "--method", "procedural", "-o", str(out)])
        if code not in (0, 1) or not out.exists():
            print(f"  generate failed: {err.strip().splitlines()[-1:]}")
            return None
    return out


def inputs(args: argparse.Namespace) -> list[tuple[str, Path]]:
    if args.files:
        return [(Path(f).name, Path(f)) for f in args.files]
    out = [(name, CORPUS / rel) for name, rel in ISSUE_FILES]
    gen = generated(Path(args.cache))
    if gen is not None:
        out.append(("NRW generated (procedural)", gen))
    if args.issue_only:
        return out
    seen = {p.resolve() for _, p in out}
    for pat in REST:
        for p in sorted(CORPUS.glob(pat)):
            if p.resolve() not in seen:
                seen.add(p.resolve())
                out.append((str(p.relative_to(CORPUS)), p))
    return out


def median(xs: list[float]) -> float:
    return statistics.median(xs) if xs else float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", nargs="*", help="CityJSON / CityJSONSeq / CityGML files")
    ap.add_argument("--val3dity", help="path of a val3dity executable (2.6.0 was used)")
    ap.add_argument("--runs", type=int, default=3, help="timed runs of each tool per file")
    ap.add_argument("--cache", default="/tmp/cityweaver-val3dity-bench",
                    help="folder for imported CityGML and the one-building copies")
    ap.add_argument("--issue-only", action="store_true", help="only issue 21's five files")
    ap.add_argument("--json", help="write every figure and difference to this JSON file")
    ap.add_argument("--no-compile", action="store_true",
                    help="do not byte-compile cityweaver first (see bench/bytecode.py)")
    args = ap.parse_args()
    if not args.no_compile:
        compile_package()
    if args.val3dity:
        exe = str(Path(args.val3dity).resolve())
        if not os.access(exe, os.X_OK):
            print(f"val3dity not executable: {exe}")
            return 2
    else:
        exe = None
        print("no --val3dity given: running only cityweaver validate (no agreement, no ratio)")
    cache = Path(args.cache)
    reports = cache / "reports"
    reports.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    for name, src in inputs(args):
        prep = prepare(src, cache)
        if prep is None:
            continue
        data, one = prep
        ro, rv, r1 = reports / "ours.json", reports / "val3dity.json", reports / "one.json"
        cpu: dict[str, list[float]] = {"val3dity": [], "ours": [], "start": []}
        wall: dict[str, list[float]] = {"val3dity": [], "ours": [], "start": []}
        failed = None
        for _ in range(args.runs):
            if exe:
                c, w, code, err = timed(val3dity_cmd(exe, data, rv))
                if code != 0 or not rv.exists():
                    failed = f"val3dity exit {code}: {err.strip()[-200:]}"
                cpu["val3dity"].append(c)
                wall["val3dity"].append(w)
            for key, path, rep in (("ours", data, ro), ("start", one, r1)):
                c, w, code, err = timed(ours_cmd(path, rep))
                if code not in (0, 1):
                    raise SystemExit(f"cityweaver validate failed on {path}: {err.strip()}")
                cpu[key].append(c)
                wall[key].append(w)
        ours = json.loads(ro.read_text())
        row: dict[str, Any] = {
            "name": name, "file": str(src), "buildings": ours["features_overview"][0]["total"],
            "cpu": {k: median(v) for k, v in cpu.items()},
            "wall": {k: median(v) for k, v in wall.items()},
            "cpu_runs": cpu}
        og = ours_geometries(ours)
        if exe and failed is None:
            row["agreement"] = compare(og, val3dity_geometries(json.loads(rv.read_text()),
                                                               val3dity_primitives(data)))
        elif failed:
            row["val3dity_failed"] = failed
        row["ours_codes"] = dict(Counter(c for cs in og.values() for c in cs))
        rows.append(row)
        print_row(row, exe is not None)
    print_summary(rows, exe is not None)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


def print_row(row: dict[str, Any], with_v: bool) -> None:
    c = row["cpu"]
    net = c["ours"] - c["start"]
    line = (f"{row['name']}: {row['buildings']} buildings; CPU cityweaver {c['ours']:.3f} s "
            f"(start-up {c['start']:.3f} s, net {net:.3f} s)")
    if with_v and "agreement" in row:
        a = row["agreement"]
        ratio = c["val3dity"] / net if net > 0 else float("inf")
        line += (f", val3dity {c['val3dity']:.3f} s, val3dity / net {ratio:.2f}; "
                 f"agreement {a['agree']}/{a['geometries']} geometries "
                 f"(invalid: ours {a['ours_invalid']}, val3dity {a['val3dity_invalid']})")
    elif "val3dity_failed" in row:
        line += f"; val3dity failed: {row['val3dity_failed']}"
    print(line, flush=True)
    a = row.get("agreement")
    if a:
        for gid, mine, theirs in a["valid_diff"]:
            print(f"    valid/invalid differs  {gid}: ours {mine or 'valid'}, val3dity "
                  f"{theirs or 'valid'}  -- {REASONS.get(gid, 'reason not established')}")
        for gid, mine, theirs in a["code_diff"]:
            print(f"    codes differ           {gid}: ours {mine}, val3dity {theirs}  -- "
                  f"{REASONS.get(gid, 'reason not established')}")


def print_summary(rows: list[dict[str, Any]], with_v: bool) -> None:
    if not rows:
        return
    print()
    hdr = "| file | buildings | cityweaver | start-up | cityweaver − start-up |"
    if with_v:
        hdr += " val3dity | val3dity / (cityweaver − start-up) | agreement |"
    print(hdr)
    print("|" + "|".join(["---"] + ["---:"] * (hdr.count("|") - 2)) + "|")
    tot = Counter()
    for r in rows:
        c = r["cpu"]
        net = c["ours"] - c["start"]
        tot["ours"] += c["ours"]
        tot["net"] += net
        line = (f"| {r['name']} | {r['buildings']} | {c['ours']:.3f} s | {c['start']:.3f} s | "
                f"{net:.3f} s |")
        if with_v and "agreement" in r:
            a = r["agreement"]
            tot["val3dity"] += c["val3dity"]
            tot["geoms"] += a["geometries"]
            tot["agree"] += a["agree"]
            line += (f" {c['val3dity']:.3f} s | {c['val3dity'] / net if net > 0 else 0:.2f} | "
                     f"{a['agree']}/{a['geometries']} |")
        print(line)
    print()
    print(f"total over {len(rows)} files: cityweaver {tot['ours']:.2f} s CPU incl. start-ups "
          f"(without them {tot['net']:.2f} s)" + (
              f", val3dity {tot['val3dity']:.2f} s; agreement {tot['agree']}/{tot['geoms']} "
              f"geometries = {100 * tot['agree'] / max(tot['geoms'], 1):.2f} %" if with_v
              else ""))


if __name__ == "__main__":
    sys.exit(main())
