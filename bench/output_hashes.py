"""sha256 of what the commands write on a fixed slice of the corpus: a refactoring check.

    python bench/output_hashes.py > /tmp/hashes_before.txt      # before a change
    python bench/output_hashes.py > /tmp/hashes_after.txt       # after it
    diff /tmp/hashes_before.txt /tmp/hashes_after.txt

Every run is the command line itself (``python -m cityweaver ...`` in a fresh process), so the
script does not depend on the library's module layout and runs unchanged on both sides of a
move. It covers ``import`` (PLATEAU GML, a Matsumoto zip, NRW CityGML 1.0, Den Haag, LoD and
CRS options, CityJSONSeq), ``validate --report -o`` (imported files, CityJSON sets, CityGML
read on the fly), ``generate --method procedural`` and ``--method lod1`` (CityGML and
CityJSON, roof options, ``--replace-lods``, ``--seq``, ``--jobs 2``) and, with ``--model``,
the shipped model on the four-building sample and on Den Haag's five (~30 s).

Per output one line: ``name  exit=N  file=<sha256 of the bytes>  body=<sha256 of the JSON
without metadata.cw_generate>`` (16 hex digits each). The ``body`` hash leaves out the
generate options header, whose shape may change on purpose, so a change of the header and a
change of the buildings can be told apart. The temporary output folder's path is replaced by
``<OUT>`` before hashing; nothing else in the outputs is volatile (no timestamps).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CORPUS = Path("../shared/corpus")  # relative, as the tests find it: paths land in metadata

P = "plateau"
IMPORTS = [  # (name, input, extra options)
    ("osaka_52350301", f"{P}/27100_osaka-shi/52350301_bldg_6697_op.gml", []),
    ("osaka_51357382_seq", f"{P}/27100_osaka-shi/51357382_bldg_6697_op.gml", ["--seq"]),
    ("matsumoto_54372776", f"{P}/20202_matsumoto-shi/54372776_bldg_6697_op.zip", []),
    ("ota_53392633", f"{P}/13111_ota-ku/53392633_bldg_6697_2_op.gml", []),
    ("yokosuka_all_keep", f"{P}/14201_yokosuka-shi/52397519_bldg_6697_op.gml",
     ["--lod", "all", "--crs", "keep"]),
    ("yokosuka", f"{P}/14201_yokosuka-shi/52397519_bldg_6697_op.gml", []),
    ("kaga_54363371", f"{P}/17206_kaga-shi/54363371_bldg_6697_op.gml", []),
    ("sapporo_lod1", f"{P}/01100_sapporo-shi/64413325_bldg_6697_op.gml", []),
    ("chiyoda_365", f"{P}/13101_chiyoda-ku/Issue32_13101-bldg-365.gml", []),
    ("nrw_328_5724", "citygml-de/nrw/LoD2_32_328_5724_1_NW.gml", []),
    ("nrw_360_5641", "citygml-de/nrw/LoD2_32_360_5641_1_NW.gml", []),
    ("denhaag_dh1", "citygml-nl/denhaag/dh_1.gml", []),
]
CJ = "cityjson"
CITYJSON = {  # name -> corpus CityJSON set
    "rotterdam_subset": f"{CJ}/rotterdam/rotterdam_subset.json",
    "3dbag_901": f"{CJ}/3dbag/tile_901_trimmed.jsonl",
    "3dbag_5870": f"{CJ}/3dbag/5870_ext.jsonl",
    "vienna": f"{CJ}/vienna/vienna.jsonl",
    "zurich": f"{CJ}/zurich/zurich_subset_lod2.json",
    "denhaag_random_5": f"{CJ}/denhaag/denhaag_random_5.city.jsonl",
    "japanese": f"{CJ}/plateau/13103_minato-ku/japanese.city.json",
}
VALIDATE = ["osaka_52350301", "matsumoto_54372776", "nrw_328_5724", "yokosuka",
            "rotterdam_subset", "3dbag_901", "vienna", "zurich", "denhaag_random_5", "japanese",
            f"{P}/14201_yokosuka-shi/52397519_bldg_6697_op.gml"]
GENERATE = [  # (name, input, options)
    ("osaka_52350301_gml", f"{P}/27100_osaka-shi/52350301_bldg_6697_op.gml", []),
    ("yokosuka_gml", f"{P}/14201_yokosuka-shi/52397519_bldg_6697_op.gml", []),
    ("matsumoto", "matsumoto_54372776", []),
    ("nrw_328_5724", "nrw_328_5724", []),
    ("rotterdam_subset", "rotterdam_subset", []),
    ("3dbag_5870", "3dbag_5870", []),
    ("denhaag_random_5", "denhaag_random_5", []),
    ("japanese", "japanese", []),
]
GENERATE_VARIANTS = [  # procedural only: (name, input, options)
    ("osaka_gable_40", "osaka_52350301", ["--roof", "gable", "--pitch", "40"]),
    ("osaka_flat_replace_seq", "osaka_52350301", ["--roof", "flat", "--replace-lods", "--seq"]),
    ("osaka_hip", "osaka_52350301", ["--roof", "hip"]),
    ("rotterdam_jobs2", "rotterdam_subset", ["--jobs", "2"]),
]

MODEL_RUNS = [  # (name, input relative to the repository root, options): --model only
    ("sample_osaka", "data/samples/osaka_51357382.city.json",
     ["--images", "data/samples/tiles/"]),
    ("denhaag_random_5", str(CORPUS / CITYJSON["denhaag_random_5"]), ["--max-rounds", "3"]),
]


def run(args: list[str]) -> int:
    """One ``python -m cityweaver`` run from the repository root; its exit code."""
    proc = subprocess.run([sys.executable, "-m", "cityweaver", *args], cwd=ROOT,
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                          env={**os.environ, "PYTHONHASHSEED": "0"})
    if proc.returncode not in (0, 1):
        sys.stderr.write(f"{' '.join(args)}: exit {proc.returncode}\n{proc.stderr[-2000:]}\n")
    return proc.returncode


def digests(path: Path, out: Path) -> tuple[str, str]:
    """(hash of the bytes, hash of the JSON body without metadata.cw_generate)."""
    if not path.exists():
        return "missing", "missing"
    text = path.read_text(encoding="utf-8").replace(str(out), "<OUT>")
    lines = [ln for ln in text.splitlines() if ln.strip()]
    try:
        docs = [json.loads(text)]
    except json.JSONDecodeError:
        docs = [json.loads(ln) for ln in lines]
    for d in docs:
        if isinstance(d, dict) and isinstance(d.get("metadata"), dict):
            d["metadata"].pop("cw_generate", None)
    body = "\n".join(json.dumps(d, sort_keys=True, ensure_ascii=False) for d in docs)
    return _h(text.encode()), _h(body.encode())


def _h(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()[:16]


def line(name: str, code: int, path: Path, out: Path) -> str:
    file_hash, body_hash = digests(path, out)
    return f"{name:40s} exit={code} file={file_hash} body={body_hash}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--corpus", type=Path, default=CORPUS)
    ap.add_argument("--model", action="store_true", help="also the shipped model on a sample")
    ap.add_argument("--only", choices=["import", "validate", "generate", "model"], default=None)
    args = ap.parse_args()
    corpus = args.corpus
    with tempfile.TemporaryDirectory(prefix="cw-hashes-") as tmp:
        out = Path(tmp)
        inputs = {k: str(corpus / v) for k, v in CITYJSON.items()}
        for name, src, opts in IMPORTS:
            suffix = ".city.jsonl" if "--seq" in opts else ".city.json"
            target = out / f"import_{name}{suffix}"
            code = run(["import", str(corpus / src), "-o", str(target), "-q", *opts])
            inputs[name] = str(target)
            if args.only in (None, "import"):
                print(line(f"import/{name}", code, target, out), flush=True)
        if args.only in (None, "validate"):
            for name in VALIDATE:
                src = inputs.get(name) or str(corpus / name)
                label = Path(name).name if "/" in name else name
                rep, ann = out / f"validate_{label}.json", out / f"validate_{label}.city.json"
                code = run(["validate", src, "--report", str(rep), "-o", str(ann), "-q"])
                print(line(f"validate/{label}/report", code, rep, out), flush=True)
                print(line(f"validate/{label}/annotated", code, ann, out), flush=True)
        if args.only in (None, "generate"):
            jobs = [(n, s, o, m) for m in ("procedural", "lod1") for n, s, o in GENERATE]
            jobs += [(n, s, o, "procedural") for n, s, o in GENERATE_VARIANTS]
            for name, src, opts, method in jobs:
                src = inputs.get(src) or str(corpus / src)
                suffix = ".city.jsonl" if "--seq" in opts else ".city.json"
                target = out / f"generate_{method}_{name}{suffix}"
                code = run(["generate", src, "--method", method, "-o", str(target), "-q",
                            *opts])
                print(line(f"generate/{method}/{name}", code, target, out), flush=True)
        if args.model or args.only == "model":
            for name, src, opts in MODEL_RUNS:
                target = out / f"generate_model_{name}.city.json"
                code = run(["generate", src, "-o", str(target), "-q", *opts])
                print(line(f"generate/model/{name}", code, target, out), flush=True)


if __name__ == "__main__":
    main()
