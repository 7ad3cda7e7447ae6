"""The mesh generator: a decoder-only transformer over mesh tokens that cross-attends to image
feature tokens (paper §3.2.2), nanoGPT-shaped so it reads in one sitting.

Every block is pre-norm: causal self-attention, cross-attention to the image tokens, MLP. All
attention goes through ``F.scaled_dot_product_attention`` so PyTorch picks the fused kernel.
Incremental decoding keeps a :class:`KVCache`: the self-attention keys/values grow by one
position per step into preallocated buffers; the cross-attention keys/values of the image tokens
are computed once per sequence and reused at every step. :meth:`MeshDecoder.decode_step` is
the one-token step the sampler runs: the same arithmetic as :meth:`MeshDecoder.hidden`, but
written with plain functional calls on tensors gathered once per cache (at batch 1 the per-step
cost of ``nn.Module`` dispatch, dropout no-ops and per-call position tables is as large as the
matrix-vector products themselves).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

# the token ids are the tokenizer's; re-exported here for the sampler and the tests
from cityweaver.model.tokenizer import BOS, EOS, N_SPECIAL, PAD, SEP  # noqa: F401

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
    """One block's cache: growing self-attention K/V and fixed cross-attention K/V."""

    def __init__(self) -> None:
        self.k: torch.Tensor | None = None  # (B, H, Lmax, Dh) preallocated
        self.v: torch.Tensor | None = None
        self.cross_k: torch.Tensor | None = None
        self.cross_v: torch.Tensor | None = None


class BlockTensors(NamedTuple):
    """One block's parameters for :meth:`MeshDecoder.decode_step`: norms and biases are the
    parameters themselves, weights ``*_wt`` contiguous (in, out) copies (see
    :meth:`MeshDecoder.transposed`)."""

    ln1_w: torch.Tensor
    ln1_b: torch.Tensor
    qkv_wt: torch.Tensor
    qkv_b: torch.Tensor
    out_wt: torch.Tensor
    out_b: torch.Tensor
    ln2_w: torch.Tensor
    ln2_b: torch.Tensor
    cq_wt: torch.Tensor
    cq_b: torch.Tensor
    cout_wt: torch.Tensor
    cout_b: torch.Tensor
    ln3_w: torch.Tensor
    ln3_b: torch.Tensor
    fc1_wt: torch.Tensor
    fc1_b: torch.Tensor
    fc2_wt: torch.Tensor
    fc2_b: torch.Tensor
    eps: float


class KVCache:
    """Per-layer caches plus the shared fill length (all rows advance together)."""

    def __init__(self, n_layers: int, max_len: int) -> None:
        self.layers = [LayerCache() for _ in range(n_layers)]
        self.max_len = max_len
        self.length = 0
        self.blocks: list[BlockTensors] = []  # filled by MeshDecoder.new_cache for decode_step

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
            if cache.k is None:
                # uninitialised: attention only ever reads the filled positions [0, start + t)
                shape = (b, self.n_heads, max_len, d // self.n_heads)
                cache.k = k.new_empty(shape)
                cache.v = v.new_empty(shape)
            cache.k[:, :, start:start + t] = k
            cache.v[:, :, start:start + t] = v
            k, v = cache.k[:, :, :start + t], cache.v[:, :, :start + t]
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
        if cache is not None and cache.cross_k is not None:
            k, v = cache.cross_k, cache.cross_v
        else:
            k, v = self.memory_kv(memory)
            if cache is not None:
                cache.cross_k, cache.cross_v = k, v
        q = self.q(x).view(b, t, self.n_heads, d // self.n_heads).transpose(1, 2)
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
        self.register_buffer("inv_freq", 1.0 / 10000 ** (torch.arange(0, hd, 2).float() / hd),
                             persistent=False)
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layers))
        self.ln_f = nn.LayerNorm(cfg.d_model)
        self.head = nn.Linear(cfg.d_model, cfg.vocab_size, bias=False)
        self.head.weight = self.tok.weight
        self._transposed: dict[int, tuple[tuple, torch.Tensor]] = {}  # see transposed()
        self.apply(_init_weights)
        for name, p in self.named_parameters():  # GPT-2 scaled init of residual projections
            if name.endswith(("out.weight", "mlp.2.weight")):
                nn.init.normal_(p, 0.0, 0.02 / math.sqrt(2 * cfg.n_layers))

    def new_cache(self, length: int | None = None) -> KVCache:
        """An empty cache for sequences of at most ``length`` tokens (default max_len)."""
        cache = KVCache(self.cfg.n_layers, min(length or self.cfg.max_len, self.cfg.max_len))
        cache.blocks = [self._block_tensors(blk) for blk in self.blocks]
        return cache

    def transposed(self, w: torch.Tensor) -> torch.Tensor:
        """``w.t()`` as a contiguous copy, kept until ``w`` changes (in place or moved).

        At one token per row a linear layer is a matrix-vector product bound by reading the
        weights; MKL reads an (in, out) matrix about 15 % faster than nn.Linear's (out, in).
        The copy is refreshed when the parameter's version counter or storage changes, so
        sampling between optimiser steps sees the current weights.
        """
        key = (w._version, w.data_ptr(), w.device)
        hit = self._transposed.get(id(w))
        if hit is None or hit[0] != key:
            with torch.inference_mode(False), torch.no_grad():
                hit = (key, w.detach().t().contiguous())
            self._transposed[id(w)] = hit
        return hit[1]

    def _block_tensors(self, blk: Block) -> BlockTensors:
        """Gather a block's tensors once per cache, so a step skips ``nn.Module`` lookups."""
        a, c, (fc1, _, fc2, _) = blk.attn, blk.cross, blk.mlp
        t = self.transposed
        return BlockTensors(blk.ln1.weight, blk.ln1.bias, t(a.qkv.weight), a.qkv.bias,
                            t(a.out.weight), a.out.bias, blk.ln2.weight, blk.ln2.bias,
                            t(c.q.weight), c.q.bias, t(c.out.weight), c.out.bias, blk.ln3.weight,
                            blk.ln3.bias, t(fc1.weight), fc1.bias, t(fc2.weight), fc2.bias,
                            blk.ln1.eps)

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
        cos_sin = None
        if self.pos is not None:
            x = x + F.embedding(positions, self.pos.weight)
        else:
            cos, sin = rope if rope is not None else self.rope_table(cache.max_len)
            cos_sin = (cos[positions][:, None, None, None], sin[positions][:, None, None, None])
        for p, lc in zip(cache.blocks, cache.layers, strict=True):
            x = _block_step(x, p, lc, start, cos_sin, mask, self.cfg.n_heads)
        cache.length = start + 1
        x = F.layer_norm(x, x.shape[-1:], self.ln_f.weight, self.ln_f.bias, self.ln_f.eps)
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


def _block_step(x: torch.Tensor, p: BlockTensors, lc: LayerCache, start: int,
                cos_sin: tuple[torch.Tensor, torch.Tensor] | None, mask: torch.Tensor | None,
                n_heads: int) -> torch.Tensor:
    """One block on one token per row (B, D): :meth:`Block.forward` at t = 1, eval mode."""
    b, d = x.shape
    hd = d // n_heads
    h = F.layer_norm(x, (d,), p.ln1_w, p.ln1_b, p.eps)
    qkv = torch.addmm(p.qkv_b, h, p.qkv_wt).view(b, 3, n_heads, 1, hd)
    if cos_sin is not None:  # q and k rotated together (see MeshDecoder.rope_table)
        qk = qkv[:, :2]
        swapped = qk.unflatten(-1, (hd // 2, 2)).flip(-1).flatten(-2)
        q, k = (qk * cos_sin[0] + swapped * cos_sin[1]).unbind(1)
    else:
        q, k = qkv[:, 0], qkv[:, 1]
    lc.k[:, :, start:start + 1] = k
    lc.v[:, :, start:start + 1] = qkv[:, 2]
    y = F.scaled_dot_product_attention(q, lc.k[:, :, :start + 1], lc.v[:, :, :start + 1],
                                       attn_mask=mask)
    x = x + torch.addmm(p.out_b, y.reshape(b, d), p.out_wt)
    h = F.layer_norm(x, (d,), p.ln2_w, p.ln2_b, p.eps)
    q = torch.addmm(p.cq_b, h, p.cq_wt).view(b, n_heads, 1, hd)
    y = F.scaled_dot_product_attention(q, lc.cross_k, lc.cross_v)
    x = x + torch.addmm(p.cout_b, y.reshape(b, d), p.cout_wt)
    h = F.layer_norm(x, (d,), p.ln3_w, p.ln3_b, p.eps)
    return x + torch.addmm(p.fc2_b, F.gelu(torch.addmm(p.fc1_b, h, p.fc1_wt)), p.fc2_wt)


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
        from cityweaver.model.encoders import build_encoder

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
