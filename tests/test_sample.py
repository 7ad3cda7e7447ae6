"""The constrained, batched KV-cache sampler on real footprint prompts from data/samples/."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from cityweaver.data.shards import load_split
from cityweaver.data.tokenizer import BOS, EOS, SEP, MeshTokenizer
from cityweaver.model.checkpoint import load_model
from cityweaver.model.sample import sample, teacher_forced
from cityweaver.model.transformer import STEP_PRECISIONS, MeshGenerator, ModelConfig

torch.set_num_threads(1)
TOK = MeshTokenizer()


@pytest.fixture(scope="module")
def model() -> MeshGenerator:
    torch.manual_seed(0)
    cfg = ModelConfig(name="t", d_model=64, n_layers=2, n_heads=4, d_ff=128, max_len=512,
                      dropout=0.0, positions="rope", contrastive_dim=16,
                      image_encoder={"type": "cnn", "channels": [8, 16], "grid": 4})
    return MeshGenerator(cfg).eval()


@pytest.fixture(scope="module")
def prompts(sample_dataset) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Footprint prompts of different lengths and their image crops."""
    ds = load_split(sample_dataset, "train")
    picked, seen = [], set()
    for i in range(len(ds)):
        s = ds[i]
        if s.prompt_len not in seen and s.prompt_len < 150:
            seen.add(s.prompt_len)
            picked.append(s)
        if len(picked) == 4:
            break
    assert len(seen) >= 3
    return ([s.tokens[: s.prompt_len].numpy() for s in picked],
            [s.image.numpy() if s.has_image else None for s in picked])


def check_sequence(seq: np.ndarray, prompt: np.ndarray, max_faces: int) -> None:
    """Every constraint the sampler promises, on one returned sequence."""
    assert np.array_equal(seq[: len(prompt)], prompt)
    body = seq[len(prompt):]
    assert body[-1] == EOS and (body[:-1] != EOS).all()
    faces = body[:-1].reshape(-1, 9)
    assert 1 <= len(faces) <= max_faces
    for axis in range(3):
        lo, hi = TOK.axis_range(axis)
        assert ((faces[:, axis::3] >= lo) & (faces[:, axis::3] < hi)).all()
    v = faces.reshape(-1, 3, 3)
    assert not (v[:, 0] == v[:, 1]).all(1).any()
    assert not (v[:, 0] == v[:, 2]).all(1).any()
    assert not (v[:, 1] == v[:, 2]).all(1).any()
    box = np.array([0, 0, 0, 10, 10, 5.0])
    assert len(TOK.decode(seq, box).triangles) == (len(prompt) - 2) // 9 + len(faces)


@pytest.mark.parametrize("precision", STEP_PRECISIONS)
def test_constraints_hold(model, prompts, precision):
    ps, ims = prompts
    out = sample(model, ps, ims, n_candidates=3, max_faces=12, seed=1, precision=precision)
    assert len(out) == 3 * len(ps)
    for k, seq in enumerate(out):
        check_sequence(seq, ps[k // 3], 12)
    assert len({tuple(s) for s in out}) == len(out)  # candidates differ


@pytest.mark.parametrize("precision", STEP_PRECISIONS)
def test_repeated_vertices_banned_even_when_likely(model, prompts, precision):
    """At temperature 0 an untrained model repeats tokens; the sampler still never closes a
    face on a repeated vertex, in every precision of the step."""
    ps, ims = prompts
    out = sample(model, ps, ims, temperature=0.0, max_faces=20, precision=precision)
    for seq, p in zip(out, ps, strict=True):
        check_sequence(seq, p, 20)


def test_kv_cache_equals_recompute(model, prompts):
    ps, ims = prompts
    a = sample(model, ps, ims, n_candidates=2, max_faces=6, seed=5)
    b = sample(model, ps, ims, n_candidates=2, max_faces=6, seed=5, use_cache=False)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


def test_batched_equals_alone(model, prompts):
    """Left padding does not change a row: greedy batched decoding equals one-by-one."""
    ps, ims = prompts
    batched = sample(model, ps, ims, temperature=0.0, max_faces=8)
    for p, im, seq in zip(ps, ims, batched, strict=True):
        alone = sample(model, [p], [im], temperature=0.0, max_faces=8)[0]
        assert np.array_equal(alone, seq)
    chunked = sample(model, ps, ims, temperature=0.0, max_faces=8, batch_size=3)
    assert all(np.array_equal(x, y) for x, y in zip(batched, chunked, strict=True))


def test_seed_and_top_p(model, prompts):
    ps, ims = prompts
    a = sample(model, ps[:2], ims[:2], max_faces=5, seed=7)
    b = sample(model, ps[:2], ims[:2], max_faces=5, seed=7)
    c = sample(model, ps[:2], ims[:2], max_faces=5, seed=8)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c, strict=True))
    greedy = sample(model, ps[:2], ims[:2], max_faces=5, temperature=0.0)
    nucleus = sample(model, ps[:2], ims[:2], max_faces=5, top_p=1e-9, seed=3)
    assert all(np.array_equal(x, y) for x, y in zip(greedy, nucleus, strict=True))


@pytest.mark.parametrize("top_p,expected", [
    (0.8, [0.4 / 0.9, 0.3 / 0.9, 0.2 / 0.9, 0, 0, 0]),  # the nucleus: 0.4 + 0.3 + 0.2 >= 0.8
    (0.5, [0.4 / 0.7, 0.3 / 0.7, 0, 0, 0, 0]),
    (0.35, [1, 0, 0, 0, 0, 0]),  # the most likely token alone exceeds top_p
    (1.0, [0.4, 0.3, 0.2, 0.06, 0.04, 0]),
])
def test_top_p_draws_the_renormalised_nucleus(top_p, expected):
    """The inverse-CDF draw follows the nucleus' renormalised probabilities, never a token
    outside it nor a banned (-inf) one, for rows in any order of their vocabulary."""
    from cityweaver.model.sample import _top_p

    probs = torch.tensor([0.4, 0.3, 0.2, 0.06, 0.04, 0.0])
    perm = torch.randperm(6, generator=torch.Generator().manual_seed(0))
    logits = probs[perm].log().expand(40_000, -1)  # token i: probability probs[perm[i]]
    picks = _top_p(logits, top_p, 1.0, torch.Generator().manual_seed(1))
    freq = torch.bincount(picks, minlength=6).double() / len(picks)
    want = torch.tensor(expected, dtype=torch.float64)[perm]
    assert (freq - want).abs().max() < 0.01, (freq, want)
    assert bool((freq[want == 0] == 0).all())


def test_prompt_forms_and_errors(model, prompts):
    ps, _ = prompts
    bare = ps[0][1:-1]  # floor tokens only: BOS and SEP are added
    out = sample(model, [bare], None, temperature=0.0, max_faces=3)[0]
    assert out[0] == BOS and out[len(ps[0]) - 1] == SEP
    with pytest.raises(ValueError, match="whole floor triangles"):
        sample(model, [ps[0][:-3]], None)
    with pytest.raises(ValueError, match="images"):
        sample(model, ps, [None])


@pytest.mark.parametrize("precision", STEP_PRECISIONS)
def test_length_cap_respects_max_len(model, prompts, precision):
    """A cap beyond max_len is cut to what fits, and the sequence still ends with EOS."""
    ps, ims = prompts
    seq = sample(model, ps[:1], ims[:1], max_faces=10_000, temperature=0.0,
                 precision=precision)[0]
    assert len(seq) <= model.cfg.max_len and seq[-1] == EOS


def test_precision_errors(model, prompts):
    ps, ims = prompts
    with pytest.raises(ValueError, match="precision must be one of"):
        sample(model, ps[:1], ims[:1], precision="fp8")
    with pytest.raises(ValueError, match="use_cache=True"):
        sample(model, ps[:1], ims[:1], precision="int8", use_cache=False)


@pytest.fixture(scope="module")
def shipped_val(sample_dataset):
    """The shipped model and real sequences (prompt, mesh, EOS) with their crops."""
    from pathlib import Path

    m = load_model(Path(__file__).resolve().parent.parent / "cityweaver" / "models" / "mesh")
    ds = load_split(sample_dataset, "val")
    items = [ds[i] for i in range(min(len(ds), 6))]
    return (m, [s.tokens.numpy() for s in items], [int(s.prompt_len) for s in items],
            [s.image.numpy() if s.has_image else None for s in items])


def test_teacher_forced_is_the_forward_pass(shipped_val):
    """The sampler's logits along a real sequence (prefill + fp32 one-token steps, batched with
    left padding) are the full forward pass's at the same positions, to fp32 rounding."""
    m, seqs, plens, ims = shipped_val
    got = teacher_forced(m, seqs, plens, ims, batch_size=4)
    with torch.no_grad():
        for q, n, im, lg in zip(seqs, plens, ims, got, strict=True):
            img = torch.from_numpy(im if im is not None else np.zeros((64, 64, 3), np.uint8))
            full = m(torch.from_numpy(q)[None], img[None], torch.tensor([im is not None]))[0][0]
            assert lg.shape == (len(q) - n, m.cfg.vocab_size)
            assert torch.allclose(full[n - 1:-1], lg, atol=1e-4), (full[n - 1:-1] - lg).abs().max()


@pytest.mark.parametrize("precision,max_logit,max_tv,agree", [
    ("bf16", 0.35, 0.05, 0.99), ("int8", 0.45, 0.08, 0.99), ("int4", 2.5, 0.5, 0.97)])
def test_reduced_precision_logits_close_to_fp32(shipped_val, precision, max_logit, max_tv,
                                                agree):
    """Reduced-precision steps change the shipped model's logits on real sequences by at most
    ``max_logit`` (measured for the step-6,500 model: bf16 0.22, int8 0.30, int4 1.34; the
    sharper a model's logits, the larger: step 4,500 gave 0.12 / 0.16 / 1.57, step 500
    0.06 / 0.06 / 0.4), the next-token distributions by at most ``max_tv`` in total variation
    (0.031, 0.052, 0.36), and keep the most likely token at ``agree`` of the positions or
    more (100 %, 100 %, 98.9 %)."""
    m, seqs, plens, ims = shipped_val
    ref = torch.cat(teacher_forced(m, seqs, plens, ims))
    low = torch.cat(teacher_forced(m, seqs, plens, ims, precision=precision))
    assert 0 < float((low - ref).abs().max()) < max_logit
    tv = 0.5 * (torch.softmax(low, -1) - torch.softmax(ref, -1)).abs().sum(-1)
    assert float(tv.max()) < max_tv
    assert float((low.argmax(-1) == ref.argmax(-1)).float().mean()) >= agree


def test_cli_offers_every_precision():
    """``cityweaver generate --precision`` lists exactly the sampler's precisions (written out
    there so that the CLI starts without importing torch)."""
    from cityweaver.cli.generate_cmd import generate

    opt = next(o for o in generate.params if o.name == "precision")
    assert tuple(opt.type.choices) == STEP_PRECISIONS


@settings(max_examples=200, deadline=None)
@given(lengths=st.lists(st.integers(1, 2000), min_size=1, max_size=300),
       batch=st.integers(1, 64))
def test_length_batches_cover_every_row_once_with_little_padding(lengths, batch):
    """Each row in exactly one batch of at most ``batch`` rows, whose longest prompt is within
    PAD_RATIO x shortest + PAD_SLACK; equal lengths (one prompt's candidates) keep their order."""
    from cityweaver.model.sample import PAD_RATIO, PAD_SLACK, length_batches

    batches = length_batches(lengths, batch)
    flat = [r for b in batches for r in b]
    assert sorted(flat) == list(range(len(lengths)))
    for b in batches:
        ls = [lengths[r] for r in b]
        assert 1 <= len(b) <= batch and max(ls) <= PAD_RATIO * min(ls) + PAD_SLACK
        same = [r for r in b if lengths[r] == ls[0]]
        assert same == sorted(same)


def _twice_areas(faces: np.ndarray) -> np.ndarray:
    x, y = faces[:, 0::3], faces[:, 1::3]
    return (x[:, 1] - x[:, 0]) * (y[:, 2] - y[:, 0]) - (y[:, 1] - y[:, 0]) * (x[:, 2] - x[:, 0])


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_area_balance_ends_rows_that_overshoot_the_floor(model, prompts, precision):
    """With area_balance, no row goes on past a face boundary at which its faces' projected
    area exceeds the floor's by more than the tolerance, nor past its face budget; rows that
    stay under it run as without the rule, and every other constraint still holds."""
    from cityweaver.model.sample import face_budget

    ps, ims = prompts
    tol, cap = 0.01, 40
    out = sample(model, ps, ims, n_candidates=4, max_faces=cap, seed=2, precision=precision,
                 area_balance=tol)
    ended_over = 0
    for k, seq in enumerate(out):
        p = ps[k // 4]
        check_sequence(seq, p, cap)
        floor = p[1:-1].reshape(-1, 9)
        need = -_twice_areas(floor).sum()
        faces = seq[len(p):-1].reshape(-1, 9)
        acc = np.cumsum(_twice_areas(faces))
        assert len(faces) <= min(cap, face_budget(len(floor)))
        assert (acc[:-1] - need <= tol * abs(need)).all()  # went on only while not over
        ended_over += bool(len(acc)) and acc[-1] - need > tol * abs(need) and len(faces) < cap
    assert ended_over > 0  # the untrained model overshoots: the rule fired
