"""The mesh generator: a decoder-only transformer over mesh tokens that cross-attends to image
feature tokens (paper §3.2.2), nanoGPT-shaped so it reads in one sitting.

Every block is pre-norm: causal self-attention, cross-attention to the image tokens, MLP. All
attention goes through ``F.scaled_dot_product_attention`` so PyTorch picks the fused kernel.
Incremental decoding keeps a :class:`KVCache`: the self-attention keys/values grow by one
position per step into preallocated buffers; the cross-attention keys/values of the image tokens
are computed once per sequence and reused at every step. :meth:`MeshDecoder.decode_step` is
the one-token step the sampler runs: the same arithmetic as :meth:`MeshDecoder.hidden`, but
written with plain functional calls on tensors gathered once per cache and run by TorchScript
(:mod:`cityweaver.model.step`: at batch 1 the per-step cost of ``nn.Module`` dispatch, dropout
no-ops, per-call position tables and Python calls is as large as the matrix-vector products
themselves).

The step runs in one of :data:`STEP_PRECISIONS`, chosen per cache
(``new_cache(length, precision)``):
``fp32`` is the module path's arithmetic; ``bf16`` (bf16 weights and activations in the
matrix products, oneDNN's AMX/avx512_bf16 kernels when several rows share a step) and ``int8``
(weight-only int8 with per-output-channel scales, bf16 activations: a quarter of the weight
bytes, for one row at a time, where a step only reads weights) and ``int4`` (weight-only,
asymmetric per group of :data:`~cityweaver.model.step.INT4_GROUP` input channels: an eighth of
the bytes) change the logits slightly.
The reduced ones keep the residual stream in bf16 too (an fp32 one measured the same logits
and cost ~6 % more casts); the layer norms' statistics, the final norm and the vocabulary head
stay fp32, and the prefill runs the fp32 module path, storing its keys/values in the cache's
dtype.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any, cast

import torch
import torch.nn.functional as F
from torch import nn

from cityweaver.data.tokenizer import N_SPECIAL, SEP
from cityweaver.model.encoders import build_encoder
from cityweaver.model.step import (
    BlockTensors,
    StepLinear,
    compiled_blocks,
    prepare_linear,
)

# the token ids are the tokenizer's; re-exported here for the sampler and the tests

# of the one-token step, see MeshDecoder.new_cache (training's are TRAIN_PRECISIONS)
STEP_PRECISIONS = ("fp32", "bf16", "int8", "int4")
N_SLOTS = 10  # 9 coordinate slots of a triangle (x, y, z of 3 vertices) + "special token"


def token_slots(tokens: torch.Tensor) -> torch.Tensor:
    """Structural id of every token: (part, slot) with part 0 up to the prompt, 1 from SEP on,
    and slot = index of the coordinate within its triangle (0–8) or 9 for special tokens.

    Tokens are triangle-aligned (floors are whole triangles), so the slot is the running count
    of coordinate tokens mod 9. Giving it to the model directly spares it from inferring the
    x/y/z rhythm from absolute positions, which vary with the prompt length.
    """
    coord = tokens >= N_SPECIAL
    slot = torch.where(coord, (coord.long().cumsum(1) - 1) % 9, torch.full_like(tokens, 9))
    part = ((tokens == SEP).long().cumsum(1) > 0).long()
    return part * N_SLOTS + slot


@dataclass
class ModelConfig:
    """Hyper-parameters of the decoder and its image encoder (stored in config.json)."""

    name: str = "tiny"
    bins: int = 128
    tokenizer_mode: str = "axis"  # "axis" (x/y/z ranges) or "unified" (MeshXL)
    d_model: int = 192
    n_layers: int = 4
    n_heads: int = 4
    d_ff: int = 768
    max_len: int = 2048
    dropout: float = 0.1
    positions: str = "learned"  # "learned" or "rope"
    contrastive_dim: int = 128
    image_encoder: dict[str, Any] = field(default_factory=lambda: {"type": "cnn"})

    @property
    def vocab_size(self) -> int:
        """Specials plus one range per axis (axis mode) or one shared range (unified mode)."""
        return N_SPECIAL + self.bins * (3 if self.tokenizer_mode == "axis" else 1)

    @property
    def vocab_mode(self) -> str:
        """Alias of ``tokenizer_mode`` (the name the generator reads)."""
        return self.tokenizer_mode

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        known = {k: v for k, v in d.items() if k in cls.__dataclass_fields__}
        return cls(**known)


def rope_tables(positions: torch.Tensor, inv_freq: torch.Tensor,
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """cos/sin tables (B, 1, T, head_dim/2) for rotary embeddings at integer positions (B, T)."""
    ang = positions.float()[:, None, :, None] * inv_freq
    return ang.cos(), ang.sin()


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate pairs (even, odd) of x (B, H, T, Dh) by the position angles."""
    x1, x2 = x[..., 0::2], x[..., 1::2]
    out = torch.stack((x1 * cos - x2 * sin, x1 * sin + x2 * cos), dim=-1)
    return out.flatten(-2).type_as(x)


class LayerCache:
    """One block's cache: growing self-attention K/V and fixed cross-attention K/V, stored in
    ``dtype`` (the one-token step's activation dtype; the module path casts what it reads)."""

    def __init__(self, dtype: torch.dtype = torch.float32) -> None:
        self.dtype = dtype
        self.k: torch.Tensor | None = None  # (B, H, Lmax, Dh) preallocated
        self.v: torch.Tensor | None = None
        self.cross_k: torch.Tensor | None = None
        self.cross_v: torch.Tensor | None = None


class KVCache:
    """Per-layer caches plus the shared fill length (all rows advance together)."""

    def __init__(self, n_layers: int, max_len: int, dtype: torch.dtype = torch.float32) -> None:
        self.layers = [LayerCache(dtype) for _ in range(n_layers)]
        self.max_len = max_len
        self.length = 0
        self.blocks: list[BlockTensors] = []  # filled by MeshDecoder.new_cache for decode_step
        self.step: Callable[..., torch.Tensor] | None = None  # their compiled_blocks, likewise

    def reorder(self, index: torch.Tensor) -> None:
        """Keep only the rows in ``index`` (drop finished sequences from the batch).

        Only the filled ``length`` positions of the self-attention buffers are copied (the
        buffers are allocated uninitialised for the longest possible sequence, and the filled
        part is what attention reads).
        """
        n = self.length
        for lc in self.layers:
            for name in ("k", "v"):
                t = getattr(lc, name)
                if t is not None:
                    kept = t.new_empty((len(index),) + t.shape[1:])
                    kept[:, :, :n] = t[:, :, :n].index_select(0, index)
                    setattr(lc, name, kept)
            for name in ("cross_k", "cross_v"):
                t = getattr(lc, name)
                if t is not None:
                    setattr(lc, name, t.index_select(0, index))


class SelfAttention(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.n_heads = cfg.n_heads
        self.qkv = nn.Linear(cfg.d_model, 3 * cfg.d_model)
        self.out = nn.Linear(cfg.d_model, cfg.d_model)

    def forward(self, x: torch.Tensor, rope: tuple | None, mask: torch.Tensor | None,
                cache: LayerCache | None, start: int, max_len: int) -> torch.Tensor:
        b, t, d = x.shape
        q, k, v = self.qkv(x).view(b, t, 3, self.n_heads, d // self.n_heads).permute(2, 0, 3, 1, 4)
        if rope is not None:
            q, k = apply_rope(q, *rope), apply_rope(k, *rope)
        causal = mask is None and cache is None
        if cache is not None:
            ck, cv = cache.k, cache.v
            if ck is None or cv is None:
                # uninitialised: attention only ever reads the filled positions [0, start + t)
                shape = (b, self.n_heads, max_len, d // self.n_heads)
                ck = cache.k = k.new_empty(shape, dtype=cache.dtype)
                cv = cache.v = v.new_empty(shape, dtype=cache.dtype)
            ck[:, :, start:start + t] = k
            cv[:, :, start:start + t] = v
            # type_as: a no-op for an fp32 cache; a reduced-precision one is read back in fp32
            k, v = ck[:, :, :start + t].type_as(q), cv[:, :, :start + t].type_as(q)
            if mask is None and t > 1:
                causal = True  # prefill from an empty cache: plain causal attention
        # no attention dropout: on CPU it forces the unfused path (dropout stays on residuals)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, is_causal=causal)
        return self.out(y.transpose(1, 2).reshape(b, t, d))


class CrossAttention(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.n_heads = cfg.n_heads
        self.q = nn.Linear(cfg.d_model, cfg.d_model)
        self.kv = nn.Linear(cfg.d_model, 2 * cfg.d_model)
        self.out = nn.Linear(cfg.d_model, cfg.d_model)

    def memory_kv(self, memory: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, m, d = memory.shape
        k, v = self.kv(memory).view(b, m, 2, self.n_heads, d // self.n_heads).permute(2, 0, 3, 1, 4)
        return k, v

    def forward(self, x: torch.Tensor, memory: torch.Tensor | None,
                cache: LayerCache | None) -> torch.Tensor:
        b, t, d = x.shape
        q = self.q(x).view(b, t, self.n_heads, d // self.n_heads).transpose(1, 2)
        if cache is not None and cache.cross_k is not None and cache.cross_v is not None:
            k, v = cache.cross_k.type_as(q), cache.cross_v.type_as(q)
        else:
            if memory is None:
                raise ValueError("cross-attention needs image memory (or a filled cache)")
            k, v = self.memory_kv(memory)
            if cache is not None:
                cache.cross_k, cache.cross_v = k.to(cache.dtype), v.to(cache.dtype)
        y = F.scaled_dot_product_attention(q, k, v)
        return self.out(y.transpose(1, 2).reshape(b, t, d))


class Block(nn.Module):
    """Pre-norm: x + SelfAttn(LN x), + CrossAttn(LN x, image), + MLP(LN x)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.ln1, self.ln2, self.ln3 = (nn.LayerNorm(cfg.d_model) for _ in range(3))
        self.attn = SelfAttention(cfg)
        self.cross = CrossAttention(cfg)
        self.mlp = nn.Sequential(nn.Linear(cfg.d_model, cfg.d_ff), nn.GELU(),
                                 nn.Linear(cfg.d_ff, cfg.d_model), nn.Dropout(cfg.dropout))
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, x, memory, rope, mask, cache, start, max_len):
        x = x + self.drop(self.attn(self.ln1(x), rope, mask, cache, start, max_len))
        x = x + self.drop(self.cross(self.ln2(x), memory, cache))
        return x + self.mlp(self.ln3(x))


class MeshDecoder(nn.Module):
    """Token + position embeddings, the blocks, a final norm and a head tied to the embedding."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        if cfg.d_model % cfg.n_heads:
            raise ValueError("d_model must be a multiple of n_heads")
        if cfg.positions not in ("learned", "rope"):
            raise ValueError(f"positions must be 'learned' or 'rope', not {cfg.positions!r}")
        self.cfg = cfg
        self.tok = nn.Embedding(cfg.vocab_size, cfg.d_model)
        self.slot = nn.Embedding(2 * N_SLOTS, cfg.d_model)
        self.pos = nn.Embedding(cfg.max_len, cfg.d_model) if cfg.positions == "learned" else None
        hd = cfg.d_model // cfg.n_heads
        self.inv_freq: torch.Tensor  # buffers (moved with the module), registered here
        self.pair_swap: torch.Tensor
        self.register_buffer("inv_freq", 1.0 / 10000 ** (torch.arange(0, hd, 2).float() / hd),
                             persistent=False)
        # index that swaps each (even, odd) pair of a head: one gather in decode_step's RoPE
        self.register_buffer("pair_swap", torch.arange(hd).view(-1, 2).flip(-1).flatten(),
                             persistent=False)
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layers))
        self.ln_f = nn.LayerNorm(cfg.d_model)
        self.head = nn.Linear(cfg.d_model, cfg.vocab_size, bias=False)
        self.head.weight = self.tok.weight
        self._prepared: dict[tuple[int, str], tuple[tuple, StepLinear]] = {}  # see prepared()
        self.apply(_init_weights)
        for name, p in self.named_parameters():  # GPT-2 scaled init of residual projections
            if name.endswith(("out.weight", "mlp.2.weight")):
                nn.init.normal_(p, 0.0, 0.02 / math.sqrt(2 * cfg.n_layers))

    def new_cache(self, length: int | None = None, precision: str = "fp32") -> KVCache:
        """An empty cache for sequences of at most ``length`` tokens (default max_len), whose
        :meth:`decode_step` runs in ``precision`` (one of :data:`STEP_PRECISIONS`)."""
        if precision not in STEP_PRECISIONS:
            raise ValueError(f"precision must be one of {', '.join(STEP_PRECISIONS)}, "
                             f"not {precision!r}")
        dtype = torch.float32 if precision == "fp32" else torch.bfloat16
        cache = KVCache(self.cfg.n_layers, min(length or self.cfg.max_len, self.cfg.max_len),
                        dtype)
        cache.blocks = [self._block_tensors(cast(Block, blk), precision) for blk in self.blocks]
        cache.step = compiled_blocks(cache.blocks)
        return cache

    def prepared(self, lin: nn.Linear, precision: str) -> StepLinear:
        """``lin`` as a :class:`StepLinear` of ``precision``, kept until its weight changes.

        At one token per row a linear layer is a matrix-vector product bound by reading the
        weights; MKL reads an (in, out) matrix about 15 % faster than nn.Linear's (out, in), and
        int8 weights are a quarter of the bytes. The copy is refreshed when the weight's version
        counter or storage changes, so sampling between optimiser steps sees the current weights.
        """
        w, b = lin.weight, lin.bias
        key = (w._version, w.data_ptr(), w.device, b._version)
        hit = self._prepared.get((id(w), precision))
        if hit is None or hit[0] != key:
            with torch.inference_mode(False), torch.no_grad():
                hit = (key, prepare_linear(w.detach(), b.detach(), precision))
            self._prepared[(id(w), precision)] = hit
        return hit[1]

    def _block_tensors(self, blk: Block, precision: str) -> BlockTensors:
        """Gather a block's tensors once per cache, so a step skips ``nn.Module`` lookups."""
        a, c, (fc1, _, fc2, _) = blk.attn, blk.cross, blk.mlp
        lins = [self.prepared(cast(nn.Linear, m), precision)
                for m in (a.qkv, a.out, c.q, c.out, fc1, fc2)]
        # bf16's erf GELU costs ~0.1 ms a block on this CPU; the tanh form differs from it by
        # < 1e-3, below bf16's resolution of the activations
        low = precision != "fp32"
        qkv, out, cq, cout, l1, l2 = lins
        return BlockTensors(blk.ln1.weight, blk.ln1.bias, qkv, out, blk.ln2.weight,
                            blk.ln2.bias, cq, cout, blk.ln3.weight, blk.ln3.bias, l1, l2,
                            blk.ln1.eps, torch.bfloat16 if low else torch.float32,
                            "tanh" if low else "none")

    def rope_table(self, length: int) -> tuple[torch.Tensor, torch.Tensor]:
        """cos and signed sin (length, head_dim) for positions 0..length-1, looked up by
        :meth:`decode_step`: the values of :func:`rope_tables` repeated per (even, odd) pair,
        sin negated on the even element, so that the rotation is ``x * cos + swap(x) * sin``
        (two products and one sum per element, the very roundings of :func:`apply_rope`)."""
        ang = torch.arange(length, device=self.inv_freq.device).float()[:, None] * self.inv_freq
        sin = ang.sin()
        return ang.cos().repeat_interleave(2, -1), torch.stack((-sin, sin), -1).flatten(-2)

    def decode_step(self, tokens: torch.Tensor, slot: int, positions: torch.Tensor,
                    cache: KVCache, mask: torch.Tensor | None = None,
                    rope: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """Logits (B, V) of one new token per row, appended to a prefilled ``cache``.

        ``tokens`` (B,) sit at structural ``slot`` (see :func:`token_slots`, same for all rows)
        and at ``positions`` (B,); ``mask`` (B, 1, 1, L) bool as in :meth:`hidden`; ``rope`` is
        :meth:`rope_table` of at least ``cache.max_len`` (built here when not given). Equal to
        ``head(hidden(tokens[:, None], …, cache=cache))[:, 0]`` up to fp32 rounding, in eval
        mode (no dropout).
        """
        start = cache.length
        if start + 1 > cache.max_len:
            raise ValueError(f"sequence of {start + 1} tokens exceeds max_len {cache.max_len}")
        x = F.embedding(tokens, self.tok.weight) + self.slot.weight[slot]
        dt = cache.blocks[0].dtype  # the step's dtype (the casts below are no-ops in fp32)
        cos_sin = None
        if self.pos is not None:
            x = x + F.embedding(positions, self.pos.weight)
        else:
            cos, sin = rope if rope is not None else self.rope_table(cache.max_len)
            shape = (len(positions), 1, 1, 1, cos.shape[-1])
            cos_sin = (cos.index_select(0, positions).view(shape).to(dt),
                       sin.index_select(0, positions).view(shape).to(dt), self.pair_swap)
        buffers = [[lc.k, lc.v, lc.cross_k, lc.cross_v] for lc in cache.layers]
        if cache.step is None:
            raise ValueError("decode_step needs a cache made by new_cache")
        x = cache.step(x.to(dt), buffers, start, cos_sin, mask, self.cfg.n_heads)
        cache.length = start + 1
        x = torch.layer_norm(x.float(), x.shape[-1:], self.ln_f.weight, self.ln_f.bias,
                             self.ln_f.eps)
        return F.linear(x, self.head.weight)

    def hidden(self, tokens: torch.Tensor, memory: torch.Tensor | None,
               positions: torch.Tensor | None = None, mask: torch.Tensor | None = None,
               cache: KVCache | None = None, slots: torch.Tensor | None = None) -> torch.Tensor:
        """Final-norm hidden states (B, T, D).

        ``positions`` (B, T) default to ``cache.length + arange(T)``; ``mask`` is a boolean
        (B, 1, T, L) attention mask (True = attend), used by the sampler for left-padded prompts;
        without it attention is causal. ``slots`` (see :func:`token_slots`) default to those of
        ``tokens`` read as a sequence from BOS; incremental decoding passes them explicitly.
        """
        b, t = tokens.shape
        start = cache.length if cache is not None else 0
        limit = cache.max_len if cache is not None else self.cfg.max_len
        if start + t > limit:
            raise ValueError(f"sequence of {start + t} tokens exceeds max_len {limit}")
        if positions is None:
            positions = torch.arange(start, start + t, device=tokens.device).expand(b, t)
        if slots is None:
            slots = token_slots(tokens)
        x = self.tok(tokens) + self.slot(slots)
        rope = None
        if self.pos is not None:
            x = x + self.pos(positions)
        else:
            rope = rope_tables(positions, self.inv_freq)
        for i, blk in enumerate(self.blocks):
            lc = cache.layers[i] if cache is not None else None
            x = blk(x, memory, rope, mask, lc, start, cache.max_len if cache else self.cfg.max_len)
        if cache is not None:
            cache.length = start + t
        return self.ln_f(x)

    def forward(self, tokens, memory, positions=None, mask=None, cache=None,
                slots=None) -> torch.Tensor:
        return self.head(self.hidden(tokens, memory, positions, mask, cache, slots))


def _init_weights(m: nn.Module) -> None:
    if isinstance(m, nn.Linear):
        nn.init.normal_(m.weight, 0.0, 0.02)
        if m.bias is not None:
            nn.init.zeros_(m.bias)
    elif isinstance(m, nn.Embedding):
        nn.init.normal_(m.weight, 0.0, 0.02)


class MeshGenerator(nn.Module):
    """Image encoder + decoder + the two projection heads of the cross-modal (contrastive) term."""

    def __init__(self, cfg: ModelConfig, encoder: nn.Module | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        self.meta: dict[str, Any] = {}  # config.json of a loaded checkpoint
        self.encoder = encoder if encoder is not None else build_encoder(cfg.image_encoder,
                                                                          cfg.d_model)
        self.decoder = MeshDecoder(cfg)
        self.text_proj = nn.Linear(cfg.d_model, cfg.contrastive_dim, bias=False)
        self.image_proj = nn.Linear(cfg.d_model, cfg.contrastive_dim, bias=False)

    @property
    def config(self) -> ModelConfig:
        return self.cfg

    def encode(self, images: torch.Tensor, has_image: torch.Tensor) -> torch.Tensor:
        """(B, S, S, 3) uint8 + (B,) bool → image tokens (B, M, D)."""
        return self.encoder(images, has_image)

    def forward(self, tokens: torch.Tensor, images: torch.Tensor,
                has_image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Logits (B, T, V), the decoder's hidden states (B, T, D) and image tokens (B, M, D)."""
        memory = self.encode(images, has_image)
        h = self.decoder.hidden(tokens, memory)
        return self.decoder.head(h), h, memory

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())
