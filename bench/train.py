"""Training throughput and peak memory of the tiny and small configs on CPU.

    python bench/train.py                       # dataset from data/samples/ (built in /tmp)
    python bench/train.py --dataset DATASET_DIR --steps 10 --threads 1 --configs tiny small

Each config runs as a fresh ``python -m cityweaver train`` subprocess; tokens/s is the mean of
the logged steps after the first (which pays for warm-up), peak RSS comes from ``os.wait4`` for
that child alone. Figures, not a timed test.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def sample_dataset(tmp: Path) -> Path:
    """The small dataset of data/samples/ with rendered stand-in tiles (as the tests build)."""
    from cityweaver.data.build import BuildOptions, build_dataset
    from cityweaver.imagery.render import render_ortho

    render_ortho([ROOT / "data" / "samples"], tmp / "tiles", gsd=0.5)
    build_dataset([ROOT / "data" / "samples"], tmp / "ds",
                  BuildOptions(images=str(tmp / "tiles"), progress=False))
    return tmp / "ds"


def run_config(dataset: Path, config: str, steps: int, batch: int, threads: int,
               out: Path) -> dict[str, float]:
    cmd = [sys.executable, "-m", "cityweaver", "train", str(dataset), "-o", str(out),
           "--config", config, "--steps", str(steps), "--batch-size", str(batch),
           "--threads", str(threads), "--log-every", "1", "--eval-every", str(10 * steps),
           "--save-every", str(10 * steps), "--max-eval", "8", "--device", "cpu"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    err = proc.stderr.read().decode()
    if status != 0:
        raise SystemExit(f"{config}: training failed:\n{err}")
    recs = [json.loads(ln) for ln in (out / "metrics.jsonl").read_text().splitlines()]
    steps_ = [r for r in recs if "loss" in r]
    # tokens_per_s is cumulative: difference out the first step
    first, last = steps_[0], steps_[-1]
    tok_first = first["tokens_per_s"] * first["elapsed_s"]
    tok_last = last["tokens_per_s"] * last["elapsed_s"]
    tps = (tok_last - tok_first) / max(last["elapsed_s"] - first["elapsed_s"], 1e-9)
    params = json.loads((out / "config.json").read_text())["parameters"]
    return {"params_m": params / 1e6, "tokens_per_s": tps, "peak_rss_mb": usage.ru_maxrss / 1024,
            "final_loss": last["loss"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", type=Path)
    ap.add_argument("--configs", nargs="+", default=["tiny", "small"])
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="cw-bench-train-") as tmp:
        ds = args.dataset or sample_dataset(Path(tmp))
        print(f"dataset {ds}; {args.steps} steps of batch {args.batch}, {args.threads} thread(s)")
        for cfg in args.configs:
            r = run_config(ds, cfg, args.steps, args.batch, args.threads, Path(tmp) / cfg)
            print(f"{cfg:6s} {r['params_m']:6.1f} M params  {r['tokens_per_s']:8.0f} tokens/s  "
                  f"peak RSS {r['peak_rss_mb']:6.0f} MB  loss after {args.steps} steps "
                  f"{r['final_loss']:.3f}")


if __name__ == "__main__":
    main()
