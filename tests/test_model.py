"""Transformer, KV cache, image encoders and checkpoints."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from cityweaver.errors import InputError
from cityweaver.model.checkpoint import config_by_name, load_model, save_model
from cityweaver.model.encoders import parse_encoder_option
from cityweaver.model.transformer import MeshGenerator, ModelConfig, token_slots

torch.set_num_threads(1)


def small_cfg(**kw) -> ModelConfig:
    base = {"name": "t", "d_model": 32, "n_layers": 2, "n_heads": 4, "d_ff": 64, "max_len": 128,
            "dropout": 0.0, "contrastive_dim": 16,
            "image_encoder": {"type": "cnn", "channels": [8, 16], "grid": 4}}
    base.update(kw)
    return ModelConfig(**base)


@pytest.mark.parametrize("name,lo,hi", [("tiny", 1e6, 5e6), ("small", 15e6, 25e6),
                                        ("base", 100e6, 140e6)])
def test_config_sizes(name, lo, hi):
    n = MeshGenerator(config_by_name(name)).num_parameters()
    assert lo <= n <= hi, n


@pytest.mark.parametrize("positions", ["learned", "rope"])
def test_kv_cache_matches_full_forward(positions):
    """Logits from incremental decoding with the cache equal the full causal forward pass."""
    torch.manual_seed(0)
    m = MeshGenerator(small_cfg(positions=positions)).eval()
    toks = torch.randint(4, m.cfg.vocab_size, (2, 20))
    img = torch.randint(0, 255, (2, 16, 16, 3), dtype=torch.uint8)
    has = torch.tensor([True, False])
    with torch.no_grad():
        full, _, mem = m(toks, img, has)
        cache = m.decoder.new_cache(32)
        sl = token_slots(toks)
        step = [m.decoder(toks[:, :7], mem, cache=cache, slots=sl[:, :7])]
        for i in range(7, 20):
            step.append(m.decoder(toks[:, i:i + 1], mem, cache=cache, slots=sl[:, i:i + 1]))
        inc = torch.cat(step, 1)
    assert cache.length == 20
    assert torch.allclose(full, inc, atol=1e-4)
    # the cross-attention keys/values were computed once and kept
    assert cache.layers[0].cross_k.shape[2] == mem.shape[1]


@pytest.mark.parametrize("positions", ["learned", "rope"])
def test_decode_step_matches_cached_hidden(positions):
    """The sampler's functional one-token step gives the logits of the module path (the cached
    ``hidden`` one token at a time) to fp32 rounding, and the full forward pass's to 1e-4."""
    torch.manual_seed(1)
    m = MeshGenerator(small_cfg(positions=positions)).eval()
    toks = torch.randint(4, m.cfg.vocab_size, (3, 24))
    img = torch.randint(0, 255, (3, 16, 16, 3), dtype=torch.uint8)
    with torch.no_grad():
        full, _, mem = m(toks, img, torch.tensor([True, False, True]))
        sl = token_slots(toks)
        ref, fast = m.decoder.new_cache(32), m.decoder.new_cache(32)
        m.decoder(toks[:, :5], mem, cache=ref, slots=sl[:, :5])
        m.decoder(toks[:, :5], mem, cache=fast, slots=sl[:, :5])
        rope = m.decoder.rope_table(32)
        for i in range(5, 24):
            a = m.decoder(toks[:, i:i + 1], mem, cache=ref, slots=sl[:, i:i + 1])[:, 0]
            pos = torch.full((3,), i)
            b = m.decoder.decode_step(toks[:, i], int(sl[0, i]), pos, fast, rope=rope)
            assert torch.allclose(a, b, atol=1e-5, rtol=0), (i, (a - b).abs().max())
            assert torch.allclose(full[:, i], b, atol=1e-4)
    assert fast.length == 24
    with pytest.raises(ValueError, match="exceeds max_len"):
        for _ in range(9):
            m.decoder.decode_step(toks[:, 0], 0, torch.full((3,), 0), fast)


def test_token_slots():
    """Slots follow the x/y/z rhythm of triangles across the SEP, specials get slot 9."""
    floor = list(range(4, 13))
    toks = torch.tensor([[1, *floor, 3, *floor, *floor, 2, 0]])
    sl = token_slots(toks)[0].tolist()
    assert sl[0] == 9 and sl[1:10] == list(range(9)) and sl[10] == 19
    assert sl[11:29] == [10 + i % 9 for i in range(18)] and sl[29:] == [19, 19]


def test_causality():
    """Changing a later token never changes earlier logits."""
    torch.manual_seed(0)
    m = MeshGenerator(small_cfg()).eval()
    a = torch.randint(4, 100, (1, 16))
    b = a.clone()
    b[0, 10:] = 7
    img, has = torch.zeros(1, 16, 16, 3, dtype=torch.uint8), torch.tensor([False])
    with torch.no_grad():
        la, lb = m(a, img, has)[0], m(b, img, has)[0]
    assert torch.allclose(la[0, :10], lb[0, :10], atol=1e-5)
    assert not torch.allclose(la[0, 10:], lb[0, 10:])


def test_no_image_token_and_image_matters():
    """Rows without an image get the learned token everywhere; real images differ per image."""
    torch.manual_seed(0)
    m = MeshGenerator(small_cfg()).eval()
    img = torch.randint(0, 255, (3, 16, 16, 3), dtype=torch.uint8)
    out = m.encode(img, torch.tensor([True, True, False]))
    assert out.shape == (3, 16, 32)
    assert torch.allclose(out[2], m.encoder.no_image.expand(16, 32))
    assert not torch.allclose(out[0], out[1])


def test_checkpoint_roundtrip(tmp_path):
    torch.manual_seed(0)
    m = MeshGenerator(small_cfg(positions="rope")).eval()
    save_model(m, tmp_path / "m", {"tokenizer": {"bins": 128, "mode": "axis"}})
    meta = json.loads((tmp_path / "m" / "config.json").read_text())
    assert meta["model"]["positions"] == "rope" and meta["tokenizer"]["bins"] == 128
    m2 = load_model(tmp_path / "m")
    assert m2.meta["tokenizer"]["mode"] == "axis" and m2.config.vocab_mode == "axis"
    for (k, a), (_, b) in zip(m.state_dict().items(), m2.state_dict().items(), strict=True):
        assert torch.equal(a, b), k
    # the head stays tied to the embedding after loading
    assert m2.decoder.head.weight.data_ptr() == m2.decoder.tok.weight.data_ptr()


def test_checkpoint_rejects_foreign_files(tmp_path):
    (tmp_path / "config.json").write_text('{"hello": 1}')
    with pytest.raises(InputError, match="not a cityweaver model"):
        load_model(tmp_path)
    (tmp_path / "config.json").write_text("{nope")
    with pytest.raises(InputError, match="not valid JSON"):
        load_model(tmp_path)
    save_model(MeshGenerator(small_cfg()), tmp_path / "ok")
    (tmp_path / "ok" / "model.safetensors").write_bytes(b"\x80\x04pickle?")
    with pytest.raises(InputError, match="cannot read model weights"):
        load_model(tmp_path / "ok")


def test_encoder_option_parsing():
    assert parse_encoder_option("cnn") == {"type": "cnn"}
    assert parse_encoder_option("clip:/x") == {"type": "clip", "path": "/x", "freeze": True}
    assert parse_encoder_option("clip-tune:/x")["freeze"] is False
    with pytest.raises(InputError):
        parse_encoder_option("resnet")


def test_clip_encoder_from_local_dir(tmp_path):
    """A tiny random CLIP vision tower saved to disk loads through the same code path as a real
    one; the checkpoint then rebuilds it without the original directory."""
    transformers = pytest.importorskip("transformers")
    cfg = transformers.CLIPVisionConfig(hidden_size=32, intermediate_size=64,
                                        num_hidden_layers=2, num_attention_heads=4,
                                        image_size=32, patch_size=8)
    transformers.CLIPVisionModel(cfg).save_pretrained(tmp_path / "clip")
    mcfg = small_cfg(image_encoder=parse_encoder_option(f"clip:{tmp_path / 'clip'}"))
    torch.manual_seed(0)
    m = MeshGenerator(mcfg).eval()
    assert not any(p.requires_grad for p in m.encoder.clip.parameters())  # frozen
    img = torch.randint(0, 255, (2, 48, 48, 3), dtype=torch.uint8)  # resized to 32 inside
    has = torch.tensor([True, False])
    mem = m.encode(img, has)
    assert mem.shape == (2, 17, 32)  # 16 patches + class token
    save_model(m, tmp_path / "run")
    (tmp_path / "clip" / "config.json").unlink()  # the original folder is no longer needed
    m2 = load_model(tmp_path / "run")
    with torch.no_grad():
        assert torch.allclose(m2.encode(img, has), mem, atol=1e-5)
    with pytest.raises(InputError, match="local directory"):
        MeshGenerator(small_cfg(image_encoder={"type": "clip", "path": str(tmp_path / "nope")}))


def test_vocab_matches_tokenizer():
    from cityweaver.data.tokenizer import MeshTokenizer

    for mode in ("axis", "unified"):
        assert ModelConfig(tokenizer_mode=mode).vocab_size == MeshTokenizer(mode=mode).vocab_size
    assert np.all(MeshTokenizer().axis_range(2)[1] == ModelConfig().vocab_size)


def test_shipped_default_model_loads_and_samples(sample_dataset):
    """The packaged default model loads without pickle, matches its tokenizer, and finishes a
    real footprint prompt with EOS on its own."""
    from pathlib import Path

    from cityweaver.data.shards import load_split
    from cityweaver.model.sample import sample

    d = Path(__file__).resolve().parent.parent / "cityweaver" / "models" / "mesh"
    assert (d / "model.safetensors").stat().st_size <= 30 * 2**20
    m = load_model(d)
    assert m.cfg.name == "tiny" and m.num_parameters() <= 5e6
    assert m.meta["tokenizer"]["bins"] == m.cfg.bins and 0 < m.meta["step"] <= m.meta["total_steps"]
    # the shipped training log ends at the shipped weights' step (MODEL.md: stopped at 500)
    import json

    logged = [json.loads(line) for line in (d / "metrics.jsonl").read_text().splitlines()]
    assert max(r.get("step", 0) for r in logged) == m.meta["step"]
    s = load_split(sample_dataset, "train")[0]
    outs = sample(m, [s.tokens[: s.prompt_len].numpy()], [s.image.numpy()], n_candidates=2,
                  max_faces=150, seed=0)
    # top-p sampling stops on its own (EOS before the 150-face cap)
    assert all(o[-1] == 2 and len(o) < s.prompt_len + 9 * 150 + 1 for o in outs)


@pytest.mark.parametrize("precision,tol", [("bf16", 0.05), ("int8", 0.05), ("int4", 0.2)])
def test_reduced_precision_step(precision, tol):
    """A reduced-precision cache keeps its keys/values in bf16 and gives logits within
    quantisation error ``tol`` of the fp32 step (random weights of std 0.02); the prepared
    weights follow an in-place change of the parameters, and unknown precisions are refused."""
    from cityweaver.model.step import prepare_linear, step_linear

    torch.manual_seed(2)
    m = MeshGenerator(small_cfg(positions="rope")).eval()
    toks = torch.randint(4, m.cfg.vocab_size, (2, 12))
    img = torch.randint(0, 255, (2, 16, 16, 3), dtype=torch.uint8)
    with torch.no_grad():
        mem = m.encode(img, torch.tensor([True, False]))
        sl = token_slots(toks)
        logits = {}
        for prec in ("fp32", precision):
            c = m.decoder.new_cache(16, prec)
            m.decoder(toks[:, :6], mem, cache=c, slots=sl[:, :6])
            logits[prec] = torch.stack([m.decoder.decode_step(
                toks[:, i], int(sl[0, i]), torch.full((2,), i), c) for i in range(6, 12)])
        assert c.layers[0].k.dtype == c.layers[0].cross_v.dtype == torch.bfloat16
        diff = (logits[precision] - logits["fp32"]).abs().max()
        assert 0 < diff < tol, diff
        lin = m.decoder.blocks[0].mlp[0]
        x = torch.randn(3, lin.in_features)
        prep = prepare_linear(lin.weight, lin.bias, precision)
        exact = x @ lin.weight.T + lin.bias
        assert (step_linear(x.bfloat16(), prep).float() - exact).abs().max() < tol
        before = [t.clone() for t in m.decoder.new_cache(16, precision).blocks[0].fc1[:3]
                  if t is not None]
        lin.weight.mul_(2)  # (int8: the same integers, a doubled scale)
        after = [t for t in m.decoder.new_cache(16, precision).blocks[0].fc1[:3] if t is not None]
        assert not all(torch.equal(a, b) for a, b in zip(before, after, strict=True))
    with pytest.raises(ValueError, match="precision must be one of"):
        m.decoder.new_cache(16, "fp16")


@pytest.mark.parametrize("precision", ["fp32", "bf16", "int8", "int4"])
def test_scripted_step_is_the_plain_step(precision):
    """The one-token step runs compiled by TorchScript on the pinned torch, and the compiled
    blocks compute exactly what the plain Python function does, cache writes included (the
    shipped model's weights, padded rows masked, after TorchScript's profiling runs)."""
    from cityweaver.generate import DEFAULT_MESH_MODEL
    from cityweaver.model.step import StepBlocks

    torch.manual_seed(3)
    m = load_model(DEFAULT_MESH_MODEL)
    toks = torch.randint(4, m.cfg.vocab_size, (3, 10))
    img = torch.randint(0, 255, (3, 64, 64, 3), dtype=torch.uint8)
    mask = torch.ones(3, 1, 1, 10, dtype=torch.bool)
    mask[0, ..., :2] = False
    with torch.inference_mode():
        mem = m.encode(img, torch.tensor([True, False, True]))
        c = m.decoder.new_cache(16, precision)
        assert isinstance(c.step, torch.jit.ScriptModule)  # what decode_step runs
        m.decoder(toks[:, :9], mem, cache=c, slots=token_slots(toks)[:, :9])
        dt = c.blocks[0].dtype
        x = torch.randn(3, m.cfg.d_model).to(dt)
        cos, sin = m.decoder.rope_table(16)
        rope = (cos[9].view(1, 1, 1, 1, -1).to(dt), sin[9].view(1, 1, 1, 1, -1).to(dt),
                m.decoder.pair_swap)
        out, keys = [], []
        for fn in (StepBlocks(c.blocks), c.step):
            for _ in range(3):
                b = [[lc.k.clone(), lc.v.clone(), lc.cross_k, lc.cross_v] for lc in c.layers]
                y = fn(x, b, 9, rope, mask, m.cfg.n_heads)
            out.append(y)
            keys.append(torch.stack([bl[0][:, :, :10] for bl in b]))
    assert torch.equal(out[0], out[1])
    assert torch.equal(keys[0], keys[1])
    assert keys[0][:, :, :, 9].abs().sum() > 0  # the new key was written at position 9
