"""Sampler throughput: generated tokens/s at batch 1 and batched, with and without KV cache,
per precision of the one-token step; and what a precision costs in validation quality.

    python bench/sample.py                     # small (~20 M) config, random weights
    python bench/sample.py --model cityweaver/models/default --threads 1
    python bench/sample.py --config tiny --faces 40 --batch 16 --candidates 4
    python bench/sample.py --model cityweaver/models/default --quality /tmp/Dall_shell

The prompts are real footprints: the first buildings of a corpus PLATEAU file, triangulated by
``MeshTokenizer.encode_prompt``. A model with random weights rarely emits EOS, so every row
runs to the face cap: the figures are the cost per generated token, the quantity the
generator's speed depends on. Each figure is the best of ``--repeat`` runs, in CPU time of
this process (``time.process_time``: the machine is shared, so wall time mostly measures the
neighbours) and in wall time; the load average is printed with them. Figures, not a timed
test.

``--quality DATASET`` prints, instead, the token-weighted cross-entropy and next-token accuracy
of the model on the first ``--samples`` usable validation samples, through the sampler's own
logits (``teacher_forced``: prefill, then one-token steps) in every precision, next to the
training code's ``evaluate`` (the full fp32 forward pass).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch

from cityweaver.data.tokenizer import MeshTokenizer
from cityweaver.model import step, transformer
from cityweaver.model.checkpoint import config_by_name, load_model
from cityweaver.model.sample import sample, teacher_forced
from cityweaver.model.transformer import STEP_PRECISIONS, MeshGenerator

ROOT = Path(__file__).resolve().parent.parent
PLATEAU = ROOT / "data" / "samples" / "52350301_bldg_6697_op.gml"


def footprint_prompts(n: int) -> list[np.ndarray]:
    """Prompts from real building footprints (the sample Osaka file)."""
    from cityweaver.geometry.footprint import footprint
    from cityweaver.geometry.mesh import mesh_from_feature
    from cityweaver.io.inputs import open_buildings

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


def run(model, prompts, n_cand, faces, use_cache, repeat,
        precision: str = "fp32") -> tuple[float, float, int]:
    """Best-of-``repeat`` generated tokens per CPU second and per wall second, and the count."""
    cpu = wall = 0.0
    for _ in range(repeat):
        t, w = time.process_time(), time.perf_counter()
        seqs = sample(model, prompts, None, n_candidates=n_cand, max_faces=faces, seed=0,
                      use_cache=use_cache, batch_size=len(prompts) * n_cand,
                      precision=precision)
        dt, dw = time.process_time() - t, time.perf_counter() - w
        gen = sum(len(s) - len(prompts[k // n_cand]) for k, s in enumerate(seqs))
        cpu, wall = max(cpu, gen / dt), max(wall, gen / dw)
    return cpu, wall, gen


@contextlib.contextmanager
def python_step() -> Iterator[None]:
    """Run the one-token step's blocks as plain Python instead of TorchScript (the reference
    of the TorchScript figures)."""
    saved = transformer.compiled_blocks
    transformer.compiled_blocks = step.StepBlocks
    try:
        yield
    finally:
        transformer.compiled_blocks = saved


def _report(label: str, fig: tuple[float, float, int], extra: str = "") -> None:
    print(f"{label:40s} {fig[0]:8.0f} tokens/CPU-s {fig[1]:8.0f} tokens/wall-s "
          f"({fig[2]} tokens){extra}", flush=True)


def quality(model: MeshGenerator, dataset: Path, n: int, precisions: list[str]) -> None:
    """Validation CE / accuracy of the sampler's logits per precision, and ``evaluate``'s."""
    from cityweaver.train.batches import load_split, usable_indices
    from cityweaver.train.losses import evaluate
    from cityweaver.train.settings import TrainSettings

    ds = load_split(dataset, "val")
    idx = usable_indices(ds, model.cfg.max_len)[0][:n]
    items = [ds[int(i)] for i in idx]
    ref = evaluate(model, ds, idx, TrainSettings(max_eval=n), torch.device("cpu"))
    print(f"{len(idx)} validation samples of {dataset}: evaluate() (full fp32 forward) "
          f"CE {ref['val_loss']:.4f}, accuracy {ref['val_acc']:.4f}, {ref['val_tokens']} tokens")
    seqs = [np.asarray(s.tokens) for s in items]
    plens = [int(s.prompt_len) for s in items]
    imgs = [np.asarray(s.image) if s.has_image else None for s in items]
    for prec in precisions:
        t = time.process_time()
        logits = teacher_forced(model, seqs, plens, imgs, precision=prec)
        lg = torch.cat(logits)
        tgt = torch.from_numpy(np.concatenate([q[n:] for q, n in zip(seqs, plens, strict=True)]))
        ce = float(torch.nn.functional.cross_entropy(lg, tgt))
        acc = float((lg.argmax(-1) == tgt).float().mean())
        print(f"sampler logits, {prec:5s}: CE {ce:.4f}, accuracy {acc:.4f} ({len(tgt)} tokens, "
              f"{time.process_time() - t:.0f} CPU-s)", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="small")
    ap.add_argument("--model", help="a trained model directory instead of random weights")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--faces", type=int, default=20, help="face cap per sequence")
    ap.add_argument("--batch", type=int, default=16, help="buildings per batch")
    ap.add_argument("--candidates", type=int, default=4)
    ap.add_argument("--repeat", type=int, default=3, help="best of this many runs")
    ap.add_argument("--precision", nargs="+", default=list(STEP_PRECISIONS),
                    choices=STEP_PRECISIONS)
    ap.add_argument("--quality", type=Path, help="dataset: print validation CE per precision")
    ap.add_argument("--samples", type=int, default=400, help="validation samples (--quality)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = load_model(args.model) if args.model else MeshGenerator(config_by_name(args.config))
    model.eval()
    print(f"model {model.cfg.name}: {model.num_parameters() / 1e6:.1f} M parameters, "
          f"{args.threads} thread(s), face cap {args.faces}, best of {args.repeat}, "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    if args.quality:
        quality(model, args.quality, args.samples, args.precision)
        return
    prompts = footprint_prompts(args.batch)
    print(f"prompts: {len(prompts)} real footprints, {np.mean([len(p) for p in prompts]):.0f} "
          "tokens on average")
    for prec in args.precision:
        run(model, prompts[:1], 1, 3, True, 1, prec)  # warm-up (and the weight copies)
    b1n = run(model, prompts[:1], 1, args.faces, False, args.repeat)
    _report("batch 1, no KV cache, fp32:", b1n)
    first = None  # the first precision's figures, the reference of the ratios
    base = args.precision[0]
    for prec in args.precision:
        with python_step():
            b1p = run(model, prompts[:1], 1, args.faces, True, args.repeat, prec)
        _report(f"batch 1, KV cache, {prec}, Python step:", b1p)
        b1 = run(model, prompts[:1], 1, args.faces, True, args.repeat, prec)
        bb = run(model, prompts, args.candidates, args.faces, True, args.repeat, prec)
        first = first or (b1, bb)
        _report(f"batch 1, KV cache, {prec}:", b1, f"  -> x{b1[0] / b1n[0]:.1f} over no cache, "
                f"x{b1[0] / first[0][0]:.2f} over {base}, x{b1[0] / b1p[0]:.2f} over the "
                "Python step (CPU)")
        _report(f"batch {len(prompts)}x{args.candidates}, KV cache, {prec}:", bb,
                f"  -> x{bb[0] / b1[0]:.1f} over batch 1, x{bb[0] / first[1][0]:.2f} over {base}")
    print(f"load average after: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
