"""The training objective and the validation figures.

Loss = CE(next mesh token; prompt excluded, EOS included) + λ·InfoNCE(pooled decoder state,
pooled image tokens) — our reading of the paper's cross-modal term (eq. 5): it pulls the
decoder's summary of the mesh towards the embedding of its own aerial crop and away from the
other crops in the batch, so the image must inform what is generated.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from cityweaver.model.transformer import MeshGenerator
from cityweaver.train.batches import Batch
from cityweaver.train.settings import TrainSettings, autocast


def lm_loss(logits: torch.Tensor, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean CE over mesh tokens and the number of correctly predicted ones."""
    lg = logits[:, :-1][batch.mask].float()
    tgt = batch.tokens[:, 1:][batch.mask]
    ce = F.cross_entropy(lg, tgt)
    return ce, (lg.argmax(-1) == tgt).sum()


def contrastive_loss(model: MeshGenerator, hidden: torch.Tensor, memory: torch.Tensor,
                     batch: Batch, temperature: float) -> torch.Tensor:
    """Symmetric InfoNCE between pooled decoder states and pooled image tokens (rows with an
    image only; zero when fewer than two such rows)."""
    rows = batch.has_image
    if int(rows.sum()) < 2:
        return hidden.new_zeros(())
    m = batch.mask[rows].unsqueeze(-1).to(hidden.dtype)
    h = (hidden[rows][:, :-1] * m).sum(1) / m.sum(1).clamp_min(1.0)
    t = F.normalize(model.text_proj(h).float(), dim=-1)
    i = F.normalize(model.image_proj(memory[rows].mean(1)).float(), dim=-1)
    logits = t @ i.T / temperature
    target = torch.arange(len(t), device=t.device)
    return 0.5 * (F.cross_entropy(logits, target) + F.cross_entropy(logits.T, target))


@torch.no_grad()
def evaluate(model: MeshGenerator, ds: Any, idx: np.ndarray, s: TrainSettings,
             device: torch.device) -> dict[str, float]:
    """Token-weighted validation CE and next-token accuracy over (at most max_eval) samples."""
    was = model.training
    model.eval()
    idx = idx[: s.max_eval]
    tot_loss = tot_ok = tot_n = 0.0
    for c in range(0, len(idx), s.batch_size):
        b = Batch([ds[int(i)] for i in idx[c:c + s.batch_size]], device, s.use_images)
        with autocast(device, s.precision):
            logits, _, _ = model(b.tokens, b.images, b.has_image)
        ce, ok = lm_loss(logits, b)
        tot_loss += float(ce) * b.n_tokens
        tot_ok += float(ok)
        tot_n += b.n_tokens
    model.train(was)
    return {"val_loss": tot_loss / max(tot_n, 1), "val_acc": tot_ok / max(tot_n, 1),
            "val_tokens": int(tot_n)}


def axis_frequency_baseline(train: Any, train_idx: np.ndarray, val: Any,
                            val_idx: np.ndarray) -> float:
    """Accuracy of the unconditional baseline that predicts, at each mesh position, the most
    frequent training token of that position's slot (x/y/z of vertex 1–3, or EOS at a face
    boundary) — what a model that ignores footprint and image could reach by counting."""
    def slots(ds: Any, idx: np.ndarray) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        for i in idx:
            s = ds[int(i)]
            tgt = np.asarray(s.tokens, dtype=np.int64)[int(s.prompt_len):]
            yield tgt, np.arange(len(tgt)) % 9

    size = 1 + max(int(np.asarray(train[int(i)].tokens).max()) for i in train_idx)
    counts = np.zeros((9, size), dtype=np.int64)
    for tgt, slot in slots(train, train_idx):
        np.add.at(counts, (slot, tgt), 1)
    best = counts.argmax(1)
    ok = n = 0
    for tgt, slot in slots(val, val_idx):
        ok += int((best[slot] == tgt).sum())  # (a val token beyond `size` simply misses)
        n += len(tgt)
    return ok / max(n, 1)
