"""The one-token decode step of :meth:`cityweaver.model.transformer.MeshDecoder.decode_step`:
linear layers prepared per precision, and the blocks' arithmetic on one token per row.

At one row per step the cost is not the arithmetic but the ~40 small tensor operations of a
block, each a Python call into the dispatcher. :func:`compiled_blocks` runs all blocks
through TorchScript, which drops the Python part of each call: on the 20 M ``small`` config at
batch 1 in int4, the step takes ~16 % less time than the same function run by Python (3.1 vs
3.7 ms, same process, one thread). ``torch.compile`` of the same function measured no gain
(4.5-4.8 ms against 4.7 ms plain, after a minute of compiling). TorchScript is deprecated
upstream, so the compiled function is only a cache of the plain one, bit for bit (see
:func:`step_linear`): where scripting fails, the plain function runs.

This module has no ``from __future__ import annotations``: TorchScript reads the annotations
of :class:`StepLinear` and :class:`BlockTensors` as types, not strings.
"""

import functools
import warnings
from collections.abc import Callable
from typing import NamedTuple

import torch
import torch.nn.functional as F

INT4_GROUP = 32  # input channels sharing one int4 scale / zero point


class StepLinear(NamedTuple):
    """A linear layer prepared for one-token steps (see ``MeshDecoder.prepared``).

    fp32 / bf16: ``weight`` is a contiguous (in, out) copy in that dtype and ``scale`` None;
    int8: ``weight`` is the (out, in) int8 matrix and ``scale`` its per-output-channel bf16
    scale; int4: ``weight`` is torch's packed int4 layout and ``scale`` the bf16 (in / group,
    out, 2) scales and zero points of groups of ``group`` input channels. ``bias`` is in the
    step's activation dtype.
    """

    weight: torch.Tensor
    bias: torch.Tensor
    scale: torch.Tensor | None
    group: int = 0  # int4 only


class BlockTensors(NamedTuple):
    """One block's parameters for the step: norms are the (fp32) parameters themselves, linear
    layers :class:`StepLinear` in the cache's precision, whose activation dtype is ``dtype``."""

    ln1_w: torch.Tensor
    ln1_b: torch.Tensor
    qkv: StepLinear
    out: StepLinear
    ln2_w: torch.Tensor
    ln2_b: torch.Tensor
    cq: StepLinear
    cout: StepLinear
    ln3_w: torch.Tensor
    ln3_b: torch.Tensor
    fc1: StepLinear
    fc2: StepLinear
    eps: float
    dtype: torch.dtype
    gelu: str  # "none" (erf, the trained one) in fp32, else "tanh" (MeshDecoder._block_tensors)


def step_linear(x: torch.Tensor, lin: StepLinear) -> torch.Tensor:
    """``x @ W.T + b`` for (B, in) activations of the step's dtype.

    The bias is added after the product, not by ``addmm``: TorchScript decomposes ``addmm``
    this way, so the plain function rounds as the compiled one does (in bf16 they would differ
    by an ulp otherwise)."""
    scale = lin.scale
    if scale is None:
        y = torch.mm(x, lin.weight)
    elif lin.group:
        y = torch.ops.aten._weight_int4pack_mm_for_cpu(x, lin.weight, lin.group, scale)
    else:
        y = torch.ops.aten._weight_int8pack_mm(x, lin.weight, scale)
    return y.add_(lin.bias)


def block_step(x: torch.Tensor, p: BlockTensors, cache: list[torch.Tensor], start: int,
               rope: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None,
               mask: torch.Tensor | None, n_heads: int) -> torch.Tensor:
    """One block on one token per row (B, D): ``Block.forward`` at t = 1, eval mode.

    ``cache`` is the block's [self K, self V, cross K, cross V]; the new key and value are
    written at position ``start``. ``rope`` is (cos, signed sin, pair swap) as built by
    ``MeshDecoder.decode_step``, None for learned positions. ``x`` is in the block's dtype; the
    layer norms take fp32 weights (their statistics are fp32 for bf16 input too).
    """
    b, d = x.shape[0], x.shape[1]
    hd = d // n_heads
    k_buf, v_buf = cache[0], cache[1]
    h = torch.layer_norm(x, [d], p.ln1_w, p.ln1_b, p.eps)
    qkv = step_linear(h, p.qkv).view(b, 3, n_heads, 1, hd)
    if rope is not None:  # q and k rotated together (see MeshDecoder.rope_table)
        qk = qkv[:, :2]
        qk = qk * rope[0] + qk.index_select(-1, rope[2]) * rope[1]
        q, k = qk[:, 0], qk[:, 1]
    else:
        q, k = qkv[:, 0], qkv[:, 1]
    k_buf.narrow(2, start, 1).copy_(k)
    v_buf.narrow(2, start, 1).copy_(qkv[:, 2])
    y = F.scaled_dot_product_attention(q, k_buf.narrow(2, 0, start + 1),
                                       v_buf.narrow(2, 0, start + 1), attn_mask=mask)
    x = x + step_linear(y.view(b, d), p.out)
    h = torch.layer_norm(x, [d], p.ln2_w, p.ln2_b, p.eps)
    q = step_linear(h, p.cq).view(b, n_heads, 1, hd)
    y = F.scaled_dot_product_attention(q, cache[2], cache[3])
    x = x + step_linear(y.view(b, d), p.cout)
    h = torch.layer_norm(x, [d], p.ln3_w, p.ln3_b, p.eps)
    return x + step_linear(F.gelu(step_linear(h, p.fc1), approximate=p.gelu), p.fc2)


def layers_step(x: torch.Tensor, blocks: list[BlockTensors], caches: list[list[torch.Tensor]],
                start: int, rope: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None,
                mask: torch.Tensor | None, n_heads: int) -> torch.Tensor:
    """All blocks, in order, on one token per row (see :func:`block_step`)."""
    for i in range(len(blocks)):
        x = block_step(x, blocks[i], caches[i], start, rope, mask, n_heads)
    return x


class StepBlocks(torch.nn.Module):
    """A cache's blocks as a module whose ``forward`` is :func:`layers_step` over them.

    The blocks are an attribute, not an argument: passing them to a TorchScript function
    converts their ~200 tensors and tuples at every call (~0.1 ms a token on the 20 M config),
    an attribute of a scripted module converts them once."""

    blocks: list[BlockTensors]

    def __init__(self, blocks: list[BlockTensors]) -> None:
        super().__init__()
        self.blocks = blocks

    def forward(self, x: torch.Tensor, caches: list[list[torch.Tensor]], start: int,
                rope: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None,
                mask: torch.Tensor | None, n_heads: int) -> torch.Tensor:
        return layers_step(x, self.blocks, caches, start, rope, mask, n_heads)


def compiled_blocks(blocks: list[BlockTensors]) -> Callable[..., torch.Tensor]:
    """:class:`StepBlocks` of ``blocks`` compiled by TorchScript (~5 ms, once per cache: the
    compiled type is reused), or the plain module where this torch cannot script it (the same
    arithmetic, only slower at batch 1)."""
    plain = StepBlocks(blocks)
    if not _scripting_works():
        return plain
    with warnings.catch_warnings():  # its deprecation notice is for whole-model export
        warnings.simplefilter("ignore", DeprecationWarning)
        return torch.jit.script(plain)


@functools.cache
def _scripting_works() -> bool:
    """Whether this torch scripts :class:`StepBlocks`, tried once per process."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            torch.jit.script(StepBlocks([]))
    except Exception:  # noqa: BLE001 - any scripting failure leaves the plain module
        return False
    return True


def prepare_linear(w: torch.Tensor, b: torch.Tensor, precision: str) -> StepLinear:
    """The step copy of one linear layer (weight ``w`` (out, in), bias ``b``) in ``precision``.

    int8 is symmetric per output channel, int4 asymmetric per group of input channels (the
    kernel's ``(q - 8) * scale + zero``). Scales and zero points are rounded to bf16 first (the
    kernels' dtype) and the weights quantised against the rounded values, so that the
    dequantised weight is the one the kernel multiplies by.
    """
    if precision == "fp32":
        return StepLinear(w.t().contiguous(), b, None)
    if precision == "bf16":
        return StepLinear(w.t().contiguous().bfloat16(), b.bfloat16(), None)
    if precision == "int8":
        scale = (w.abs().amax(1) / 127).clamp_min(1e-12).bfloat16()
        q = (w / scale.float()[:, None]).round().clamp(-127, 127).to(torch.int8).contiguous()
        return StepLinear(q, b.bfloat16(), scale)
    n, k = w.shape
    if k % INT4_GROUP or n % 16:  # the packing kernel's tiles
        raise ValueError(f"int4 needs input sizes that are multiples of {INT4_GROUP} and output "
                         f"sizes that are multiples of 16, not {k} and {n}")
    wg = w.float().reshape(n, k // INT4_GROUP, INT4_GROUP)
    lo, hi = wg.amin(-1), wg.amax(-1)
    scale = ((hi - lo) / 15).clamp_min(1e-12).bfloat16()
    zero = (lo + 8 * scale.float()).bfloat16()
    q = ((wg - zero.float()[..., None]) / scale.float()[..., None]).round().add(8).clamp(0, 15)
    packed = torch.ops.aten._convert_weight_to_int4pack_for_cpu(
        q.to(torch.int32).reshape(n, k), 1)
    sz = torch.stack((scale, zero), -1).transpose(0, 1).contiguous()
    return StepLinear(packed, b.bfloat16(), sz, INT4_GROUP)
