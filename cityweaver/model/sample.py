"""Constrained, batched top-p sampling of mesh token sequences with a KV cache.

``sample(model, prompts, images, n_candidates)`` continues each footprint prompt
(``BOS, floor triangles, SEP``) ``n_candidates`` times, all buildings and candidates batched
(at most ``batch_size`` rows a batch). Prompts of different lengths are left-padded; padding is
masked out of attention and positions start at each row's own first token, so a row decodes
exactly as it would alone. Constraints applied to the logits at every step:

- position k after SEP may only emit a coordinate of axis ``k % 3`` (x, y, z; in unified mode any
  coordinate token), never PAD/BOS/SEP;
- EOS only at a face boundary (k % 9 == 0) and after at least one face;
- no face with a repeated vertex: the z of vertex 2 (3) is banned when its x, y equal those of an
  earlier vertex of the face and that z would complete the duplicate;
- a length cap: after ``max_faces`` faces (or when the model's ``max_len`` is reached) EOS is
  forced, so every returned sequence ends with EOS;
- with ``area_balance`` (a relative tolerance), an early end for rows that cannot close a
  solid: over a closed surface the signed areas projected on the xy plane cancel, so the
  generated faces' projected area must come to the floor's (the prompt's, facing down). A row
  whose faces already exceed it by more than the tolerance, or that has written
  :func:`face_budget` faces, is ended at the next face boundary, since it could only fail the
  generator's closure check. On the training buildings, 99.4 % never exceed their floor's area
  by 1 % at any prefix and 99.8 % fit the budget. (Banning EOS while a row is short of the
  area was tried too: on 40 validation buildings it doubled the tokens and closed one more
  candidate of 160, so it is not done.)

Finished rows are dropped from the batch (and from the KV cache) as they end.

``precision`` picks the arithmetic of the one-token steps (see :data:`STEP_PRECISIONS`): ``fp32``
(default, the model's own logits), ``bf16`` (fastest for batches of rows), ``int8`` or ``int4``
weight-only (fastest at one row per step); the reduced ones change the logits slightly, so the
samples of a seed differ from fp32's, while every constraint above holds the same way.
Rows are batched by prompt length (:func:`length_batches`), not in input order.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from cityweaver.data.tokenizer import BOS, EOS, N_SPECIAL, PAD, SEP
from cityweaver.model.transformer import N_SLOTS, STEP_PRECISIONS, KVCache, MeshGenerator

DEFAULT_IMAGE = 64


def _normalise_prompt(p: np.ndarray) -> np.ndarray:
    """Accept ``BOS … SEP``, or floor tokens alone (BOS/SEP added); reject anything else."""
    p = np.asarray(p, dtype=np.int64).reshape(-1)
    if len(p) == 0 or p[0] != BOS:
        p = np.concatenate([[BOS], p])
    if p[-1] != SEP:
        p = np.concatenate([p, [SEP]])
    body = p[1:-1]
    if (body < N_SPECIAL).any() or len(body) % 9:
        raise ValueError("a prompt is BOS, whole floor triangles (9 coordinate tokens each), SEP")
    return p


class _Rules:
    """The per-step vocabulary masks of the constraints (same slot for every row), as banned
    sets (True = not allowed) so that a step applies them with one ``masked_fill``."""

    def __init__(self, model: MeshGenerator, device: torch.device) -> None:
        cfg = model.cfg
        v = cfg.vocab_size
        axis = torch.zeros(3, v, dtype=torch.bool, device=device)
        for a in range(3):
            start = N_SPECIAL + (a * cfg.bins if cfg.tokenizer_mode == "axis" else 0)
            axis[a, start:start + cfg.bins] = True
        eos = torch.zeros(v, dtype=torch.bool, device=device)
        eos[EOS] = True
        self.not_axis = ~axis
        self.not_eos = ~eos
        self.not_x_or_eos = ~(axis[0] | eos)

    def banned(self, k: int, cap: int, gen: torch.Tensor) -> torch.Tensor:
        """(B, V) tokens banned at generated position k given the tokens so far (B, k)."""
        slot = k % 9
        if k >= cap:
            return self.not_eos.expand(gen.shape[0], -1)
        base = self.not_x_or_eos if (slot == 0 and k > 0) else self.not_axis[slot % 3]
        banned = base.expand(gen.shape[0], -1)
        if slot in (5, 8):  # the z completing a vertex equal to an earlier one of the face
            n = slot // 3  # earlier vertices of the face
            face = gen[:, k - slot:]  # (B, slot) tokens of the current face
            prev = face[:, :3 * n].view(-1, n, 3)
            same = (prev[:, :, :2] == face[:, None, slot - 2:slot]).all(-1)
            # PAD, banned at every coordinate slot, stands in for the vertices that differ
            banned = banned.clone().scatter_(1, torch.where(same, prev[:, :, 2], PAD), True)
        return banned


def _top_p(logits: torch.Tensor, top_p: float, temperature: float,
           gen: torch.Generator) -> torch.Tensor:
    """Sample one token per row from the nucleus (greedy when temperature <= 0).

    The nucleus is the most likely tokens up to the first whose cumulative probability exceeds
    ``top_p``; one uniform draw per row, scaled to the nucleus' mass, is looked up in the
    cumulative probabilities (inverse CDF). This is ``multinomial`` over the renormalised
    nucleus in a third of its time at one row, where a step's sampling is a tenth of its cost.
    """
    if temperature <= 0:
        return logits.argmax(-1)
    probs = torch.softmax(logits / temperature if temperature != 1.0 else logits, dim=-1)
    sp, si = probs.sort(-1, descending=True)
    cdf = sp.cumsum(-1)
    if top_p < 1.0:  # the nucleus' mass: the first cumulative value above top_p
        last = torch.searchsorted(cdf, cdf.new_full((len(cdf), 1), top_p), right=True)
        mass = cdf.gather(-1, last.clamp_max_(cdf.shape[-1] - 1))
    else:
        mass = cdf[:, -1:]
    u = torch.rand(mass.shape, generator=gen, device=mass.device).mul_(mass)
    # the first index whose cumulative value exceeds u has a non-zero probability, and lies
    # in the nucleus because u < mass; the clamp guards the rounding of the sum
    pick = torch.searchsorted(cdf, u, right=True).clamp_max_(cdf.shape[-1] - 1)
    return si.gather(-1, pick).squeeze(-1)


def _images_tensor(images: Sequence[np.ndarray | None] | None, n: int,
                   device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """Stack per-prompt images (None → the no-image token) into (n, S, S, 3) uint8 + mask."""
    imgs = list(images) if images is not None else [None] * n
    if len(imgs) != n:
        raise ValueError(f"{len(imgs)} images for {n} prompts")
    shape = next((np.asarray(i).shape for i in imgs if i is not None),
                 (DEFAULT_IMAGE, DEFAULT_IMAGE, 3))
    out = np.zeros((n,) + tuple(shape), dtype=np.uint8)
    has = np.zeros(n, dtype=bool)
    for j, im in enumerate(imgs):
        if im is not None:
            a = np.asarray(im)
            if a.shape != shape:
                raise ValueError(f"image {j} has shape {a.shape}, expected {shape}")
            out[j], has[j] = a, True
    return torch.from_numpy(out).to(device), torch.from_numpy(has).to(device)


@torch.inference_mode()
def sample(model: MeshGenerator, prompts: Sequence[np.ndarray],
           images: Sequence[np.ndarray | None] | None = None, n_candidates: int = 1,
           top_p: float = 0.95, temperature: float = 1.0, max_faces: int = 200,
           seed: int | None = 0, batch_size: int = 64, use_cache: bool = True,
           precision: str = "fp32", area_balance: float | None = None) -> list[np.ndarray]:
    """Sample ``n_candidates`` continuations of every prompt.

    Returns ``len(prompts) * n_candidates`` full sequences (prompt, generated tokens, EOS) as
    int64 arrays, building-major: candidate c of prompt i is at ``i * n_candidates + c``.
    ``images[i]`` is an (S, S, 3) uint8 crop or None. ``seed`` makes the draw reproducible.
    ``use_cache=False`` recomputes the whole prefix every step (for benchmarks and tests; fp32
    only). ``precision`` is that of the cached one-token steps, ``area_balance`` the closure
    constraint's relative tolerance (module docstring; None = off).
    """
    if precision not in STEP_PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(STEP_PRECISIONS)}, "
                         f"not {precision!r}")
    if precision != "fp32" and not use_cache:
        raise ValueError("reduced precision is a property of the KV-cache step: use_cache=True")
    model.eval()
    device = next(model.parameters()).device
    ps = [_normalise_prompt(p) for p in prompts]
    img, has = _images_tensor(images, len(ps), device)
    gen = torch.Generator(device=device)
    gen.manual_seed(int(seed) if seed is not None else int(torch.seed() % 2**63))
    rules = _Rules(model, device)
    rows = [(i, c) for i in range(len(ps)) for c in range(n_candidates)]
    out: list[np.ndarray] = [np.zeros(0, np.int64)] * len(rows)
    for batch in length_batches([len(ps[i]) for i, _ in rows], batch_size):
        chunk = [rows[r] for r in batch]
        bidx = sorted({i for i, _ in chunk})
        memory = model.encode(img[bidx], has[bidx])
        where = {b: j for j, b in enumerate(bidx)}
        mem_rows = memory[torch.tensor([where[i] for i, _ in chunk], device=device)]
        seqs = _decode_chunk(model, [ps[i] for i, _ in chunk], mem_rows, rules, top_p,
                             temperature, max_faces, gen, use_cache, precision, area_balance)
        for r, s in zip(batch, seqs, strict=True):
            out[r] = s
    return out


PAD_RATIO, PAD_SLACK = 2.0, 32  # a batch's longest prompt ≤ PAD_RATIO × its shortest + PAD_SLACK


def length_batches(lengths: Sequence[int], batch_size: int) -> list[list[int]]:
    """Row indices grouped into batches of similar prompt length, shortest first.

    Every row of a batch is left-padded to the batch's longest prompt and attends over that
    padding at every step: one 700-token footprint among 20-token ones (a real Osaka chunk)
    made all 64 rows of its batch pay for 700. Rows of one prompt stay together and in order.
    """
    batches: list[list[int]] = []
    cur: list[int] = []
    for r in sorted(range(len(lengths)), key=lengths.__getitem__):  # stable
        if cur and (len(cur) >= batch_size or lengths[r] > PAD_RATIO * lengths[cur[0]] + PAD_SLACK):
            batches.append(cur)
            cur = []
        cur.append(r)
    if cur:
        batches.append(cur)
    return batches


def face_budget(floor_faces: int) -> int:
    """Faces a building over ``floor_faces`` floor triangles may take under ``area_balance``:
    8 per floor triangle + 48 covers 99.8 % of the 7,595 training buildings."""
    return 8 * int(floor_faces) + 48


def _flux2(faces: torch.Tensor) -> torch.Tensor:
    """Twice the signed xy area of faces given as token ids (B, 9), exact in int64.

    Coordinate ids of one axis share one offset, which differences cancel, so the ids are used
    as they are."""
    x, y = faces[:, 0::3], faces[:, 1::3]
    return ((x[:, 1] - x[:, 0]) * (y[:, 2] - y[:, 0])
            - (y[:, 1] - y[:, 0]) * (x[:, 2] - x[:, 0]))


class _Balance:
    """Per-row state of the ``area_balance`` constraint: the floor's twice-area to match, the
    generated faces' running sum, and the face budget, in the rows' current order."""

    def __init__(self, prompts: list[np.ndarray], tolerance: float, max_faces: int,
                 device: torch.device) -> None:
        floors = [torch.from_numpy(p[1:-1].reshape(-1, 9)) for p in prompts]
        self.need = torch.stack([-_flux2(f).sum() for f in floors]).to(device)
        self.slack = (self.need.double().abs() * tolerance).to(device)
        self.budget = torch.tensor([9 * min(max_faces, face_budget(len(f))) for f in floors],
                                   device=device)
        self.acc = torch.zeros_like(self.need)

    def add_face(self, face: torch.Tensor) -> None:
        self.acc += _flux2(face)

    def ban(self, banned: torch.Tensor, k: int, rules: _Rules) -> torch.Tensor:
        """At face boundary k: EOS forced for rows over the floor's area or out of budget."""
        end = ((self.acc - self.need).double() > self.slack) | (k >= self.budget)
        return torch.where(end[:, None], rules.not_eos[None], banned)

    def keep(self, index: torch.Tensor) -> None:
        self.need, self.slack = self.need[index], self.slack[index]
        self.budget, self.acc = self.budget[index], self.acc[index]


class _Rows:
    """A batch of left-padded prompts, prefilled, advanced one generated token per step.

    Shared by sampling and :func:`teacher_forced`: the prompts are run through the module path
    (into the KV cache of ``precision`` when ``use_cache``), then every :meth:`step` appends one
    token per row, at body slot ``k % 9``, and gives the next logits (B, V).
    """

    def __init__(self, dec: Any, prompts: list[np.ndarray], memory: torch.Tensor, gen_len: int,
                 use_cache: bool, precision: str) -> None:
        device = memory.device
        plen = np.array([len(p) for p in prompts])
        self.p_max = p_max = int(plen.max())
        toks = np.full((len(prompts), p_max), PAD, dtype=np.int64)
        for j, p in enumerate(prompts):
            toks[j, p_max - len(p):] = p
        self.dec, self.memory = dec, memory
        self.pad = torch.from_numpy(p_max - plen).to(device)  # left padding per row
        total = p_max + gen_len
        self.valid = torch.arange(total, device=device)[None, :] >= self.pad[:, None]  # real keys
        self.padded = bool((self.pad > 0).any())
        self.seq = torch.from_numpy(toks).to(device)
        self.cache = dec.new_cache(total, precision) if use_cache else None
        self.rope = dec.rope_table(total) if use_cache and dec.pos is None else None
        self.logits = _forward(dec, self.seq, memory, self.pad, self.valid, self.padded,
                               self.cache, 0)

    def step(self, nxt: torch.Tensor, k: int) -> torch.Tensor:
        """Logits after appending generated token ``k`` (B,) to every row."""
        if self.cache is not None:
            # generated token k sits in the body (part 1) at triangle slot k % 9
            p = self.p_max + k
            mask = self.valid[:, None, None, :p + 1] if self.padded else None
            return self.dec.decode_step(nxt, N_SLOTS + k % 9, p - self.pad, self.cache, mask,
                                        self.rope)
        self.seq = torch.cat([self.seq, nxt[:, None]], 1)
        return _forward(self.dec, self.seq, self.memory, self.pad, self.valid, self.padded,
                        None, 0)

    def keep(self, index: torch.Tensor) -> None:
        """Keep only the rows in ``index``."""
        self.memory, self.pad = self.memory[index], self.pad[index]
        self.valid, self.seq = self.valid[index], self.seq[index]
        if self.cache is not None:
            self.cache.reorder(index)


def _decode_chunk(model: MeshGenerator, prompts: list[np.ndarray], memory: torch.Tensor,
                  rules: _Rules, top_p: float, temperature: float, max_faces: int,
                  gen: torch.Generator, use_cache: bool, precision: str = "fp32",
                  area_balance: float | None = None) -> list[np.ndarray]:
    """Decode one batch of rows to EOS; returns each row's full sequence."""
    device = memory.device
    dec = model.decoder
    b = len(prompts)
    p_max = max(len(p) for p in prompts)
    if p_max >= dec.cfg.max_len:
        raise ValueError(f"prompt of {p_max} tokens does not fit max_len {dec.cfg.max_len}")
    cap = 9 * min(max_faces, (dec.cfg.max_len - p_max - 1) // 9)
    rows = _Rows(dec, prompts, memory, cap + 1, use_cache, precision)
    active = torch.arange(b, device=device)
    results: list[np.ndarray | None] = [None] * b
    gen_toks = torch.zeros((b, cap + 1), dtype=torch.long, device=device)  # filled column-wise
    balance = None if area_balance is None else \
        _Balance(prompts, area_balance, max_faces, device)
    logits = rows.logits
    for k in range(cap + 1):
        banned = rules.banned(k, cap, gen_toks[:, :k])
        if balance is not None and k % 9 == 0 and 0 < k < cap:
            banned = balance.ban(banned, k, rules)
        nxt = _top_p(logits.float().masked_fill(banned, float("-inf")), top_p, temperature, gen)
        gen_toks[:, k] = nxt
        if balance is not None and k % 9 == 8:
            balance.add_face(gen_toks[:, k - 8:k + 1])
        done = nxt == EOS
        if bool(done.any()):
            for r in torch.nonzero(done).flatten().tolist():
                row = int(active[r])
                results[row] = np.concatenate([prompts[row], gen_toks[r, :k + 1].cpu().numpy()])
            keep = torch.nonzero(~done).flatten()
            if len(keep) == 0:
                break
            active, gen_toks, nxt = active[keep], gen_toks[keep], nxt[keep]
            rows.keep(keep)
            if balance is not None:
                balance.keep(keep)
        logits = rows.step(nxt, k)
    return [r if r is not None else np.zeros(0, np.int64) for r in results]


@torch.inference_mode()
def teacher_forced(model: MeshGenerator, sequences: Sequence[np.ndarray],
                   prompt_lens: Sequence[int], images: Sequence[np.ndarray | None] | None = None,
                   precision: str = "fp32", batch_size: int = 16) -> list[torch.Tensor]:
    """The sampler's logits along known sequences: for each ``BOS … SEP body EOS`` sequence, the
    (len - prompt_len, V) fp32 logits that predict its body tokens and EOS, computed exactly as
    :func:`sample` computes them (prefill, then cached one-token steps in ``precision``).

    What a reduced precision costs is measured with it: cross-entropy and accuracy of these
    logits against the sequence, per precision. Rows are batched by length.
    """
    if precision not in STEP_PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(STEP_PRECISIONS)}, "
                         f"not {precision!r}")
    model.eval()
    device = next(model.parameters()).device
    seqs = [np.asarray(q, dtype=np.int64).reshape(-1) for q in sequences]
    img, has = _images_tensor(images, len(seqs), device)
    order = np.argsort([len(q) - n for q, n in zip(seqs, prompt_lens, strict=True)], kind="stable")
    out: list[torch.Tensor] = [torch.zeros(0)] * len(seqs)
    for c in range(0, len(order), batch_size):
        idx = order[c:c + batch_size]
        body = [seqs[i][int(prompt_lens[i]):] for i in idx]
        n_gen = max(len(t) for t in body)
        feed = np.full((len(idx), n_gen), PAD, dtype=np.int64)
        for j, t in enumerate(body):
            feed[j, :len(t)] = t
        memory = model.encode(img[idx], has[idx])
        rows = _Rows(model.decoder, [seqs[i][:int(prompt_lens[i])] for i in idx], memory,
                     n_gen, True, precision)
        feed_t = torch.from_numpy(feed).to(device)
        steps = [rows.logits.float()]
        for k in range(n_gen - 1):
            steps.append(rows.step(feed_t[:, k], k).float())
        logits = torch.stack(steps, 1)
        for j, i in enumerate(idx):
            out[i] = logits[j, :len(body[j])]
    return out


def _forward(dec, x: torch.Tensor, memory: torch.Tensor, pad: torch.Tensor, valid: torch.Tensor,
             padded: bool, cache: KVCache | None, start: int,
             slots: torch.Tensor | None = None) -> torch.Tensor:
    """Last-position logits of x (B, T) placed at absolute positions start..start+T-1."""
    t = x.shape[1]
    pos = (torch.arange(start, start + t, device=x.device)[None, :] - pad[:, None]).clamp_min(0)
    mask = None
    if padded:
        keys = valid[:, : start + t]  # (B, L)
        if t == 1:
            mask = keys[:, None, None, :]
        else:
            causal = torch.ones(t, start + t, dtype=torch.bool, device=x.device).tril(start)
            eye = torch.eye(t, start + t, dtype=torch.bool, device=x.device)
            mask = ((causal[None] & keys[:, None, :]) | eye[None])[:, None]
    h = dec.hidden(x, memory, pos, mask, cache, slots)
    return dec.head(h[:, -1])
