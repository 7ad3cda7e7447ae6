"""Sampler throughput: generated tokens/s at batch 1 and batched, with and without KV cache.

    python bench/sample.py                     # small (~20 M) config, random weights
    python bench/sample.py --model cityweaver/models/default --threads 1
    python bench/sample.py --config tiny --faces 40 --batch 16 --candidates 4

The prompts are real footprints: the first buildings of a corpus PLATEAU file, triangulated by
``MeshTokenizer.encode_prompt``. A model with random weights rarely emits EOS, so every row
runs to the face cap: the figures are the cost per generated token, the quantity the
generator's speed depends on. Figures, not a timed test.
"""

from __future__ import annotations

import argparse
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


def run(model, prompts, n_cand, faces, use_cache) -> tuple[float, int]:
    t = time.perf_counter()
    seqs = sample(model, prompts, None, n_candidates=n_cand, max_faces=faces, seed=0,
                  use_cache=use_cache, batch_size=len(prompts) * n_cand)
    dt = time.perf_counter() - t
    gen = sum(len(s) - len(prompts[k // n_cand]) for k, s in enumerate(seqs))
    return gen / dt, gen


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="small")
    ap.add_argument("--model", help="a trained model directory instead of random weights")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--faces", type=int, default=40, help="face cap per sequence")
    ap.add_argument("--batch", type=int, default=16, help="buildings per batch")
    ap.add_argument("--candidates", type=int, default=4)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = load_model(args.model) if args.model else MeshGenerator(config_by_name(args.config))
    model.eval()
    print(f"model {model.cfg.name}: {model.num_parameters() / 1e6:.1f} M parameters, "
          f"{args.threads} thread(s), face cap {args.faces}")
    prompts = footprint_prompts(args.batch)
    print(f"prompts: {len(prompts)} real footprints, {np.mean([len(p) for p in prompts]):.0f} "
          "tokens on average")
    run(model, prompts[:1], 1, 3, True)  # warm-up
    b1, n1 = run(model, prompts[:1], 1, args.faces, True)
    b1n, _ = run(model, prompts[:1], 1, args.faces, False)
    bb, nb = run(model, prompts, args.candidates, args.faces, True)
    print(f"batch 1, KV cache:     {b1:8.0f} tokens/s ({n1} tokens)")
    print(f"batch 1, no KV cache:  {b1n:8.0f} tokens/s  -> cache speed-up x{b1 / b1n:.1f}")
    print(f"batch {len(prompts)}x{args.candidates}, KV cache: {bb:8.0f} tokens/s ({nb} tokens)"
          f"  -> x{bb / b1:.1f} over batch 1")


if __name__ == "__main__":
    main()
