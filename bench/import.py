"""Benchmark and whole-corpus check of ``cityweaver import``.

    python bench/import.py                 # throughput + peak RSS (largest PLATEAU file,
                                           # largest NRW tile, synthetic >= 200 MB file)
    python bench/import.py --corpus-check  # also: every CityGML file of ../shared/corpus
                                           # imports schema-valid with the GML's counts
    python bench/import.py --plateaukit /tmp/pkenv/bin/python   # compare with plateaukit
                                           # (add --plateaukit-synthetic for the big file)

Each timed run is a fresh ``python -m cityweaver import ... --seq`` subprocess, and its peak
RSS and CPU time (user + sys) come from ``os.wait4`` for that child (and the children it
reaped). Against plateaukit three ratios are printed: reader vs reader, our whole
``import --seq`` vs plateaukit's whole CityJSONSeq export, and our whole import vs their
reader alone. The machine is shared,
so comparisons with plateaukit are made on CPU time (wall time is printed too, and is only
comparable on an idle machine). The synthetic file repeats the members of the
largest PLATEAU file (ids prefixed per copy so they stay unique) and is written to /tmp, never
to the repository.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from cityweaver.geo.crs import horizontal_epsg

ROOT = Path(__file__).resolve().parent.parent
CORPUS = ROOT.parent / "shared" / "corpus"


CPU: dict[str, float] = {}  # CPU seconds (user + sys) of the last timed() child


def timed(cmd: list[str]) -> tuple[float, float, int, str]:
    """(wall seconds, peak RSS in MB, exit code, stderr) of one subprocess; CPU in ``CPU``."""
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    err = proc.stderr.read().decode("utf-8", "replace")
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    CPU["last"] = usage.ru_utime + usage.ru_stime
    return time.perf_counter() - start, usage.ru_maxrss / 1024, proc.returncode, err


def run_import(path: Path, out: Path) -> dict[str, float]:
    secs, rss, code, err = timed([sys.executable, "-m", "cityweaver", "import", str(path),
                                  "--seq", "-o", str(out)])
    if code != 0:
        raise SystemExit(f"import failed on {path}: {err.strip()}")
    m = re.search(r"buildings (\d+)", err)
    buildings = int(m.group(1)) if m else 0
    mb = path.stat().st_size / 1e6
    crs = re.search(r"CRS EPSG:(\d+)", err)  # plateaukit reprojects to its horizontal part
    return {"epsg": horizontal_epsg(int(crs.group(1))) if crs else 0, "seconds": secs,
            "cpu": CPU["last"], "rss_mb": rss, "buildings": buildings, "mb": mb,
            "buildings_per_s": buildings / secs, "mb_per_s": mb / secs}


def report(label: str, r: dict[str, float]) -> None:
    print(f"{label:<44} {r['mb']:8.1f} MB {r['buildings']:7.0f} bldg {r['seconds']:7.1f} s "
          f"{r['buildings_per_s']:8.0f} bldg/s {r['mb_per_s']:6.2f} MB/s "
          f"peak RSS {r['rss_mb']:6.0f} MB | CPU {r['cpu']:6.1f} s "
          f"{r['buildings'] / r['cpu']:6.0f} bldg/s {r['mb'] / r['cpu']:6.2f} MB/s", flush=True)


def synthetic(source: Path, target_mb: float, dest: Path) -> Path:
    """Write a CityGML file of >= target_mb by repeating ``source``'s members."""
    text = source.read_text(encoding="utf-8-sig")
    first = text.index("<core:cityObjectMember")
    last = text.rindex("</core:cityObjectMember>") + len("</core:cityObjectMember>")
    head, body, tail = text[:first], text[first:last], text[last:]
    copies = int(target_mb * 1e6 // len(body.encode("utf-8"))) + 1
    with open(dest, "w", encoding="utf-8") as fh:
        fh.write(head)
        fh.writelines(body.replace('gml:id="', f'gml:id="r{i}_')
                      .replace('xlink:href="#', f'xlink:href="#r{i}_') + "\n"
                      for i in range(copies))
        fh.write(tail)
    return dest


READER_CODE = {
    "cityweaver": ("import sys, time\n"
                   "from cityweaver.io.citygml import read_citygml\n"
                   "import pyproj\n"
                   "t, w = time.process_time(), time.perf_counter()\n"
                   "n = sum(1 for _ in read_citygml([sys.argv[1]]))\n"
                   "print(n, time.process_time() - t, time.perf_counter() - w, "
                   "file=sys.stderr)\n"),
    "plateaukit": ("import sys, time\n"
                   "from plateaukit.readers.citygml.parsers.city_gml_parser import "
                   "PLATEAUCityGMLParser\n"
                   "p = PLATEAUCityGMLParser(target_epsg=6677)\n"
                   "t, w = time.process_time(), time.perf_counter()\n"
                   "with open(sys.argv[1], 'rb') as fh:\n"
                   "    n = sum(1 for _ in p.iterparse(fh))\n"
                   "print(n, time.process_time() - t, time.perf_counter() - w, "
                   "file=sys.stderr)\n"),
}


# plateaukit's own end-to-end conversion, what `plateaukit export-cityjson --seq` runs: its
# reader, LoD filter, reprojection to the JGD2011 zone and its CityJSONSeq writer (in a
# process pool). Its CLI refuses loose .gml files without a code-list folder
# (NotImplementedError in CityGMLReader.scan_files/read_files), so the same pipeline is driven
# here with one empty code list, which changes nothing for files whose codes are not decoded.
PK_EXPORT_CODE = (
    "import sys, os\n"
    "from plateaukit.readers.citygml.reader import Readable, CityGMLReader\n"
    "from plateaukit.transformers.filter_lod import LODFilteringTransformer\n"
    "from plateaukit.transformers.reprojection import ReprojectionTransformer\n"
    "from plateaukit.exporters.parallel_writer import ParallelWriter\n"
    "from plateaukit.exporters.cityjson.writer import CityJSONWriter\n"
    "src, out = sys.argv[1], sys.argv[2]\n"
    "cl = os.path.join(os.path.dirname(out), 'empty-codelist.xml')\n"
    "open(cl, 'w').write('<?xml version=\"1.0\"?><gml:Dictionary '\n"
    "                    'xmlns:gml=\"http://www.opengis.net/gml\"/>')\n"
    "r = Readable([src], reader_cls=CityGMLReader, codelist_infiles=[cl], zipfile=None,\n"
    "             selection=None)\n"
    "for t in (LODFilteringTransformer(mode='highest'),\n"
    "          ReprojectionTransformer(target_epsg=int(sys.argv[3]))):\n"
    "    r = t.transform(r)\n"
    "ParallelWriter(CityJSONWriter).transform(r, out, seq=True, split=1)\n"
    "print(sum(1 for _ in open(out)) - 1, file=sys.stderr)\n")


def pk_export_once(python: str, path: Path, out: Path, epsg: int) -> dict[str, float] | None:
    """One fresh process of plateaukit's CityJSONSeq export of ``path`` to ``epsg``: CPU
    seconds (its pool workers included: they are reaped, so os.wait4 counts them), peak RSS,
    features."""
    _, rss, rc, err = timed([python, "-c", PK_EXPORT_CODE, str(path), str(out), str(epsg)])
    if rc != 0:
        print(f"plateaukit export failed: {err.strip().splitlines()[-1:]}")
        return None
    return {"cpu": CPU["last"], "rss_mb": rss, "features": int(err.strip().splitlines()[-1])}


def reader_once(python: str, which: str, path: Path) -> dict[str, float] | None:
    """One fresh process iterating a reader alone (no writing): in-process CPU and wall
    seconds of the iteration (no start-up), the whole process's CPU seconds and peak RSS,
    and the buildings; None when that reader is not installed or fails."""
    try:
        _, rss, rc, err = timed([python, "-c", READER_CODE[which], str(path)])
    except FileNotFoundError:
        return None
    if rc != 0:
        print(f"{which} reader failed: {err.strip().splitlines()[-1:]}")
        return None
    n, cpu, wall = err.strip().splitlines()[-1].split()[:3]
    return {"cpu": float(cpu), "wall": float(wall), "process_cpu": CPU["last"], "rss_mb": rss,
            "buildings": int(n)}


def best_median(values: list[float]) -> tuple[float, float]:
    return min(values), sorted(values)[len(values) // 2]


def ratio_line(what: str, ours: list[float], theirs: list[float]) -> str:
    """``what``: best and median CPU seconds of both and plateaukit / cityweaver."""
    (a, ma), (b, mb) = best_median(ours), best_median(theirs)
    return (f"{what}, best of {len(ours)}: CPU cityweaver {a:.2f} s, plateaukit {b:.2f} s -> "
            f"{b / a:.2f}x (target >= 3x: {'met' if b / a >= 3 else 'NOT met'}); median "
            f"{ma:.2f} s vs {mb:.2f} s -> {mb / ma:.2f}x "
            f"({'met' if mb / ma >= 3 else 'NOT met'})")


def against_plateaukit(python: str, path: Path, out: Path, runs: int) -> bool:
    """plateaukit's reader, our reader alone and our whole ``import --seq`` on ``path``,
    ``runs`` fresh processes each, alternating so that all three see the same load (CPU time
    is what is robust to a loaded machine); best and median ratios. False when plateaukit is
    not there."""
    ours: list[dict[str, float]] = []
    theirs: list[dict[str, float]] = []
    whole: list[dict[str, float]] = []
    exports: list[dict[str, float]] = []
    for _ in range(runs):
        b = reader_once(python, "plateaukit", path)
        if b is None:
            return False
        a = reader_once(sys.executable, "cityweaver", path)
        if a is None:
            return False
        theirs.append(b)
        ours.append(a)
        whole.append(run_import(path, out))
        e = pk_export_once(python, path, out.with_name("plateaukit.city.jsonl"),
                           whole[-1]["epsg"])
        if e is not None:
            exports.append(e)
    mb = path.stat().st_size / 1e6
    pk = min(theirs, key=lambda r: r["process_cpu"])
    print(f"{'plateaukit ' + path.name:<44} {mb:8.1f} MB {pk['buildings']:7.0f} bldg "
          f"peak RSS {pk['rss_mb']:6.0f} MB | reader CPU {pk['cpu']:6.1f} s "
          f"{pk['buildings'] / pk['cpu']:6.0f} bldg/s {mb / pk['cpu']:6.2f} MB/s | wall "
          f"{pk['wall']:6.1f} s {pk['buildings'] / pk['wall']:6.0f} bldg/s "
          f"{mb / pk['wall']:6.2f} MB/s (best of {runs})", flush=True)
    print(ratio_line(f"reader only on {path.name}, in process", [r["cpu"] for r in ours],
                     [r["cpu"] for r in theirs]), flush=True)
    print(ratio_line(f"whole process on {path.name} (cityweaver import --seq incl. start-up "
                     f"and writing, vs plateaukit's reader process)",
                     [r["cpu"] for r in whole], [r["process_cpu"] for r in theirs]), flush=True)
    if exports:
        pe = min(exports, key=lambda r: r["cpu"])
        print(f"{'plateaukit export --seq ' + path.name:<44} {pe['features']:7.0f} features "
              f"peak RSS {pe['rss_mb']:6.0f} MB | CPU {pe['cpu']:6.1f} s (best of "
              f"{len(exports)})", flush=True)
        print(ratio_line(f"whole conversion on {path.name} (cityweaver import --seq vs "
                         f"plateaukit's CityJSONSeq export, both whole processes)",
                         [r["cpu"] for r in whole], [r["cpu"] for r in exports]), flush=True)
    report(f"cityweaver import --seq {path.name} (best)", min(whole, key=lambda r: r["cpu"]))
    return True


def corpus_check(corpus: Path, tmp: Path) -> bool:
    """Every CityGML 1.0/2.0 file of the corpus: schema-valid, counts equal to the GML's."""
    from lxml import etree

    from cityweaver.io.citygml import read_citygml
    from cityweaver.io.cityjson import write_stream
    from cityweaver.io.cityjson.schema import validate_file

    files = [f for f in sorted((corpus / "plateau").rglob("*.gml")) if "citygml3" not in f.parts]
    files += sorted((corpus / "citygml-de").rglob("*.gml"))
    files += sorted((corpus / "citygml-nl").rglob("*.gml"))
    ok = True
    totals = {"files": 0, "buildings": 0, "parts": 0, "lod2": 0}
    by_source: dict[str, list[int]] = {}
    start = time.perf_counter()
    for f in files:
        tree = etree.parse(str(f), etree.XMLParser(resolve_entities=False, no_network=True))
        b = int(tree.xpath("count(//*[local-name()='Building'])"))
        p = int(tree.xpath("count(//*[local-name()='BuildingPart'])"))
        del tree
        out = tmp / "check.city.json"
        stream = read_citygml([str(f)])
        write_stream(stream, str(out))
        errors = validate_file(out)
        doc = json.loads(out.read_text(encoding="utf-8"))
        types = [o["type"] for o in doc["CityObjects"].values()]
        lod2 = sum(1 for o in doc["CityObjects"].values() if o["type"] == "Building" and (
            any(g["lod"] == "2" for g in o.get("geometry", [])) or any(
                g["lod"] == "2" for c in o.get("children", [])
                for g in doc["CityObjects"][c].get("geometry", []))))
        good = not errors and types.count("Building") == b and types.count("BuildingPart") == p
        ok &= good
        src = f.relative_to(corpus).parts[0]
        agg = by_source.setdefault(src, [0, 0, 0, 0])
        for i, v in enumerate((1, b, p, lod2)):
            agg[i] += v
        totals["files"] += 1
        totals["buildings"] += b
        totals["parts"] += p
        totals["lod2"] += lod2
        if not good:
            print(f"MISMATCH {f}: Building {types.count('Building')}/{b}, "
                  f"BuildingPart {types.count('BuildingPart')}/{p}, schema errors {errors[:3]}")
    secs = time.perf_counter() - start
    for src, (n, b, p, l2) in by_source.items():
        print(f"corpus {src:<12} files {n:4d}  buildings {b:6d}  parts {p:6d}  "
              f"buildings with LoD2 {l2:6d}")
    print(f"corpus check: {totals['files']} files, {totals['buildings']} buildings, "
          f"{totals['parts']} parts, {totals['lod2']} with LoD2 — "
          f"{'all schema-valid with equal counts' if ok else 'MISMATCHES above'} "
          f"({secs:.0f} s)")
    return ok


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--corpus", type=Path, default=CORPUS)
    ap.add_argument("--corpus-check", action="store_true")
    ap.add_argument("--synthetic-mb", type=float, default=200.0)
    ap.add_argument("--no-synthetic", action="store_true")
    ap.add_argument("--plateaukit", default=None, metavar="PYTHON",
                    help="interpreter with plateaukit installed (default: this one, if it has it)")
    ap.add_argument("--plateaukit-synthetic", action="store_true",
                    help="also run plateaukit on the synthetic file (slow: minutes)")
    ap.add_argument("--runs", type=int, default=7, help="comparison runs on the corpus file")
    ap.add_argument("--synthetic-runs", type=int, default=3,
                    help="comparison runs on the synthetic file")
    args = ap.parse_args()
    corpus = args.corpus
    ok = True
    with tempfile.TemporaryDirectory(prefix="cw-bench-") as td:
        tmp = Path(td)
        plateau = max((f for f in (corpus / "plateau").rglob("*.gml")
                       if "citygml3" not in f.parts), key=lambda f: f.stat().st_size)
        nrw = max((corpus / "citygml-de").rglob("*.gml"), key=lambda f: f.stat().st_size)
        out = tmp / "out.city.jsonl"
        report(f"largest PLATEAU {plateau.name}", run_import(plateau, out))
        report(f"largest NRW {nrw.name}", run_import(nrw, out))
        big = None
        if not args.no_synthetic:
            big = synthetic(plateau, args.synthetic_mb, Path(tempfile.gettempdir())
                            / "cw-synthetic-plateau.gml")
            r = run_import(big, out)
            report(f"synthetic {big.name}", r)
            print(f"peak RSS target < 300 MB on the synthetic file: "
                  f"{'met' if r['rss_mb'] < 300 else 'NOT met'} ({r['rss_mb']:.0f} MB)")
        python = args.plateaukit or sys.executable
        if not against_plateaukit(python, plateau, out, runs=args.runs):
            print("plateaukit: not installed (or failed) — no comparison")
        elif big is not None and args.plateaukit_synthetic:
            against_plateaukit(python, big, out, runs=args.synthetic_runs)
        if big is not None:
            big.unlink(missing_ok=True)
        # last: the check grows this process, and a forked child's peak RSS counts the parent's
        if args.corpus_check:
            ok = corpus_check(corpus, tmp)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
