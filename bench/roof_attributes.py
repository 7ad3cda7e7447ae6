"""Count what the roof-type attribute says about the roof on the roof model's training split,
and store it in the model's config.json (``choice.attributes``).

    python bench/roof_attributes.py DATASET [--model DIR] [--write]

``DATASET`` is the ``cityweaver dataset`` folder the model was trained on (its manifest's
sha256 must be the one the model's config.json records). Only its ``train`` shards are read:
per building (first sample of each), the input's ``roofType`` value and the kind of the roof
fitted to its ground truth. It prints, per value, the buildings and P(kind | value) as
:class:`cityweaver.generate.attribute_prior.AttributePrior` stores it, and per pitched kind the
median rise of the ground truth's roof as a share of the building's height (the 98th minus
the 2nd percentile of its relative height map): what the generator writes where the value
declares a pitched roof and the model's heights show no rise. ``--write`` stores both.
Nothing is asserted; this prints measurements.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from cityweaver.data.roofset import read_roof_shards
from cityweaver.generate import DEFAULT_ROOF_MODEL
from cityweaver.generate.attribute_prior import PITCHED_KINDS, AttributePrior
from cityweaver.geometry.roof_primitives import KINDS
from cityweaver.model.checkpoint import write_json

ATTRIBUTE = "roofType"  # what the dataset records as each sample's roof_type


def training_counts(dataset: Path) -> tuple[dict[str, Counter[str]], dict[str, list[float]]]:
    """value -> kind -> buildings, and pitched kind -> rise shares, over the train shards."""
    counts: dict[str, Counter[str]] = defaultdict(Counter)
    rises: dict[str, list[float]] = defaultdict(list)
    seen: set[tuple[str, str]] = set()
    z = read_roof_shards(dataset, "train")
    for i in range(len(z.get("id", ()))):
        key = (str(z["id"][i]), str(z["object"][i]))
        if key in seen:
            continue
        seen.add(key)
        kind = KINDS[int(z["kind"][i])]
        if str(z["roof_type"][i]):
            counts[str(z["roof_type"][i])][kind] += 1
        if kind in PITCHED_KINDS:
            t = z["target"][i].astype(np.float64)[z["mask"][i].astype(bool)]
            t = t[np.isfinite(t)]
            if len(t) >= 10:
                rises[kind].append(float(np.percentile(t, 98) - np.percentile(t, 2)))
    return counts, rises


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path, help="the model's training dataset folder")
    ap.add_argument("--model", type=Path, default=DEFAULT_ROOF_MODEL)
    ap.add_argument("--write", action="store_true",
                    help="store the table in the model's config.json (choice.attributes)")
    args = ap.parse_args()
    cfg_path = args.model / "config.json"
    cfg = json.loads(cfg_path.read_text())
    want = (cfg.get("dataset") or {}).get("manifest_sha256")
    got = hashlib.sha256((args.dataset / "manifest.json").read_bytes()).hexdigest()
    if want and want != got:
        sys.exit(f"roof_attributes: {args.dataset} is not the dataset {args.model} was trained "
                 f"on (manifest sha256 {got[:16]}…, the model records {want[:16]}…)")
    counts, rises = training_counts(args.dataset)
    rise = {k: float(np.median(v)) for k, v in sorted(rises.items()) if v}
    prior = AttributePrior.from_counts({ATTRIBUTE: counts}, rise)
    table = prior.tables[ATTRIBUTE]
    print(f"{ATTRIBUTE} on {table.buildings} training buildings; P(kind | value), values with "
          f"at least 20 buildings")
    print("| value | buildings | " + " | ".join(KINDS) + " |")
    print("|---|---:|" + "---:|" * len(KINDS))
    for value, c in sorted(counts.items(), key=lambda kv: -sum(kv[1].values())):
        p = table.values.get(value)
        cells = " | ".join(f"{x:.3f}" for x in p) if p is not None else "(too few)"
        print(f"| {value} | {sum(c.values())} | {cells} |")
    print("| (given) | | " + " | ".join(f"{x:.3f}" for x in table.given) + " |")
    print("rise of pitched roofs, median share of the height: "
          + ", ".join(f"{k} {v:.3f} ({len(rises[k])})" for k, v in rise.items()))
    if args.write:
        cfg["choice"] = {**(cfg.get("choice") or {}), "attributes": prior.to_json()}
        write_json(cfg_path, cfg)
        print(f"wrote choice.attributes to {cfg_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
