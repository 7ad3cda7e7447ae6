"""Check a built dataset against its sources: shard counts vs the manifest, and decoded samples
vs the buildings they came from.

    python bench/check_dataset.py DATASET_DIR [--per-file 3] [--compare OLD_DATASET_DIR]

For every source file in the manifest, up to ``--per-file`` samples are decoded and compared to
the building re-read from the file: the worst vertex error in half-bins (≤ 1 = within half a bin
per axis; buildings with roof overhangs beyond the box margin are reported apart).
``--compare`` checks that every (area, id) sample of an older build of the same inputs has the
very same tokens and box here, except for buildings this build lists as repaired, and counts
the samples that are new. The manifest's repairs are summarised.
"""

from __future__ import annotations

import argparse
from collections import Counter

import numpy as np

from cityweaver.data.shards import read_manifest, read_shard
from cityweaver.data.tokenizer import MeshTokenizer, NormBox
from cityweaver.geometry import mesh_from_feature
from cityweaver.io.inputs import open_buildings


def shard_counts(d: str, m: dict) -> tuple[Counter, dict[str, list]]:
    counts: Counter = Counter()
    by_file: dict[str, list] = {}
    for split, shards in m["shards"].items():
        for s in shards:
            a = read_shard(f"{d}/{s['file']}")
            for i, (src, area) in enumerate(zip(a["source"], a["area"], strict=True)):
                counts[(str(src), split)] += 1
                by_file.setdefault(str(area), []).append(
                    (str(a["id"][i]), a["tokens"][a["offsets"][i]:a["offsets"][i + 1]],
                     a["box"][i]))
    return counts, by_file


def samples_by_key(d: str, m: dict) -> dict[tuple[str, str], tuple[bytes, bytes]]:
    """(area, id) → (tokens, box) bytes of every sample of a dataset."""
    out = {}
    for shards in m["shards"].values():
        for s in shards:
            a = read_shard(f"{d}/{s['file']}")
            for i, (area, sid) in enumerate(zip(a["area"], a["id"], strict=True)):
                t = a["tokens"][a["offsets"][i]:a["offsets"][i + 1]]
                out[(str(area), str(sid))] = (t.tobytes(), a["box"][i].tobytes())
    return out


def compare(new_dir: str, new: dict, old_dir: str) -> None:
    old = read_manifest(old_dir)
    a, b = samples_by_key(old_dir, old), samples_by_key(new_dir, new)
    repaired = {e["id"] for e in new.get("repairs", {}).get("repaired", [])}
    both = a.keys() & b.keys()
    differ = [k for k in both if a[k] != b[k] and k[1] not in repaired]
    print(f"compared with {old_dir}: {len(both)} samples in both, {len(differ)} differ "
          f"(repaired excluded), {len(a.keys() - b.keys())} only in the old, "
          f"{len(b.keys() - a.keys())} new "
          f"({len([k for k in b.keys() - a.keys() if k[1] in repaired])}"
          " of them repaired)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset")
    ap.add_argument("--per-file", type=int, default=3)
    ap.add_argument("--compare", help="an older dataset of the same inputs")
    a = ap.parse_args()
    m = read_manifest(a.dataset)
    c = m["counts"]
    print(f"samples: {c['train']} train + {c['val']} val = {c['train'] + c['val']}; per source "
          f"{c['per_source']}; skipped {m['skipped']}")
    r = m.get("repairs")
    if r:
        print(f"repairs: {r['buildings']} buildings ({r['buildings_per_source']}), "
              f"{r['t_junction_vertices']} T-junction vertices inserted, {r['repaired_holes']} "
              f"holes filled {r['holes_by_type']}; not repaired {r['not_repaired']}")
    if a.compare:
        compare(a.dataset, m, a.compare)
    counts, by_area = shard_counts(a.dataset, m)
    want = Counter({(src, sp): n for src, v in m["counts"]["per_source"].items()
                    for sp, n in v.items() if n})
    print("shard counts match the manifest:", counts == want, dict(sorted(counts.items())))
    tok = MeshTokenizer.from_config(m["tokenizer"])
    worst, clipped, n = 0.0, 0, 0
    for f in m["sources"]:
        samples = {sid: (t, b) for sid, t, b in by_area.get(f["area"], [])}
        if not samples or not f["samples"]:
            continue
        taken = 0
        for feat in open_buildings([f["file"]]):
            if feat.id[:96] not in samples or taken >= a.per_file:
                continue
            mesh = mesh_from_feature(feat, min_lod=2)
            tokens, box = samples[feat.id[:96]]
            nb = NormBox.from_array(box)
            tris = mesh.vertices[mesh.faces].reshape(-1, 3)
            if (np.abs(nb.normalise(tris)) > 1).any():
                clipped += 1
                continue
            dec = tok.decode(tokens, nb).triangles.reshape(-1, 3)
            err = (np.abs(dec[:, None] - tris[None]) / tok.half_bin(nb)).max(axis=2).min(axis=1)
            worst = max(worst, float(err.max()))
            n += 1
            taken += 1
    print(f"decoded {n} samples against their source buildings: worst vertex error "
          f"{worst:.3f} half-bins; {clipped} sampled buildings with clipped overhangs skipped")


if __name__ == "__main__":
    main()
