"""Sampler throughput: generated tokens/s at batch 1 and batched, with and without KV cache.

    python bench/sample.py                     # small (~20 M) config, random weights
    python bench/sample.py --model cityweaver/models/default --threads 1
    python bench/sample.py --config tiny --faces 40 --batch 16 --candidates 4

The prompts are real footprints: the first buildings of a corpus PLATEAU file, triangulated by
``MeshTokenizer.encode_prompt``. A model with random weights rarely emits EOS, so every row
runs to the face cap: the figures are the cost per generated token, the quantity the
generator's speed depends on. Each figure is the best of ``--repeat`` runs, in CPU time of
this process (``time.process_time``: the machine is shared, so wall time mostly measures the
neighbours) and in wall time; the load average is printed with them. Figures, not a timed
test.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
import torch

from cityweaver.model.checkpoint import config_by_name, load_model
from cityweaver.model.sample import sample
from cityweaver.model.tokenizer import MeshTokenizer
from cityweaver.model.transformer import MeshGenerator

ROOT = Path(__file__).resolve().parent.parent
PLATEAU = ROOT / "data" / "samples" / "52350301_bldg_6697_op.gml"


def footprint_prompts(n: int) -> list[np.ndarray]:
    """Prompts from real building footprints (the sample Osaka file)."""
    from cityweaver.geometry.footprint import footprint
    from cityweaver.geometry.mesh import mesh_from_feature
    from cityweaver.sources import open_buildings

    tok, out = MeshTokenizer(), []
    for f in open_buildings([str(PLATEAU)]):
        m = mesh_from_feature(f)
        if m is None:
            continue
        z = float(np.asarray(m.vertices)[:, 2].min())
        ids, _ = tok.encode_prompt(footprint(m), z, 10.0)
        out.append(ids)
        if len(out) == n:
            break
    return out


def run(model, prompts, n_cand, faces, use_cache, repeat) -> tuple[float, float, int]:
    """Best-of-``repeat`` generated tokens per CPU second and per wall second, and the count."""
    cpu = wall = 0.0
    for _ in range(repeat):
        t, w = time.process_time(), time.perf_counter()
        seqs = sample(model, prompts, None, n_candidates=n_cand, max_faces=faces, seed=0,
                      use_cache=use_cache, batch_size=len(prompts) * n_cand)
        dt, dw = time.process_time() - t, time.perf_counter() - w
        gen = sum(len(s) - len(prompts[k // n_cand]) for k, s in enumerate(seqs))
        cpu, wall = max(cpu, gen / dt), max(wall, gen / dw)
    return cpu, wall, gen


def _report(label: str, fig: tuple[float, float, int], extra: str = "") -> None:
    print(f"{label:26s} {fig[0]:8.0f} tokens/CPU-s {fig[1]:8.0f} tokens/wall-s "
          f"({fig[2]} tokens){extra}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="small")
    ap.add_argument("--model", help="a trained model directory instead of random weights")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--faces", type=int, default=20, help="face cap per sequence")
    ap.add_argument("--batch", type=int, default=16, help="buildings per batch")
    ap.add_argument("--candidates", type=int, default=4)
    ap.add_argument("--repeat", type=int, default=3, help="best of this many runs")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = load_model(args.model) if args.model else MeshGenerator(config_by_name(args.config))
    model.eval()
    print(f"model {model.cfg.name}: {model.num_parameters() / 1e6:.1f} M parameters, "
          f"{args.threads} thread(s), face cap {args.faces}, best of {args.repeat}, "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    prompts = footprint_prompts(args.batch)
    print(f"prompts: {len(prompts)} real footprints, {np.mean([len(p) for p in prompts]):.0f} "
          "tokens on average")
    run(model, prompts[:1], 1, 3, True, 1)  # warm-up
    b1 = run(model, prompts[:1], 1, args.faces, True, args.repeat)
    b1n = run(model, prompts[:1], 1, args.faces, False, args.repeat)
    bb = run(model, prompts, args.candidates, args.faces, True, args.repeat)
    _report("batch 1, KV cache:", b1)
    _report("batch 1, no KV cache:", b1n, f"  -> cache speed-up x{b1[0] / b1n[0]:.1f} (CPU)")
    _report(f"batch {len(prompts)}x{args.candidates}, KV cache:", bb,
            f"  -> x{bb[0] / b1[0]:.1f} over batch 1 (CPU)")
    print(f"load average after: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
