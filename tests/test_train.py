"""`cityweaver train` on a small real dataset: the loss falls, runs are deterministic, and a run
killed with SIGKILL resumes to exactly the weights of an uninterrupted run (CPU)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st
from safetensors.numpy import load_file

from cityweaver.cli import main
from cityweaver.data.tokenizer import MeshTokenizer
from cityweaver.model.checkpoint import CONFIGS_DIR
from cityweaver.train.batches import axis_to_unified, load_split

SAMPLES = Path(__file__).resolve().parent.parent / "data" / "samples"

STEPS = 12
ARGS = ["--config", "tiny", "--steps", str(STEPS), "--batch-size", "4", "--lr", "2e-3",
        "--warmup", "2", "--eval-every", "6", "--save-every", "3", "--log-every", "1",
        "--max-eval", "12", "--threads", "1", "--seed", "3", "--device", "cpu"]


@pytest.fixture(scope="module")
def dataset(sample_dataset) -> Path:
    """The dataset built from data/samples/ (tests/conftest.py)."""
    return sample_dataset


@pytest.fixture(scope="module")
def full_run(dataset, tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("full")
    res = CliRunner().invoke(main, ["train", str(dataset), "-o", str(run), *ARGS])
    assert res.exit_code == 0, res.output
    return run


def metrics(run: Path) -> list[dict]:
    return [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()]


def test_val_loss_falls_and_outputs(full_run):
    m = metrics(full_run)
    val = [r for r in m if "val_loss" in r]
    assert val[0]["step"] == 0 and val[-1]["step"] == STEPS
    assert val[-1]["val_loss"] < val[0]["val_loss"] - 0.3
    assert val[-1]["val_acc"] > val[0]["val_acc"]
    base = [r for r in m if "baseline_val_acc" in r]
    assert len(base) == 1 and 0 < base[0]["baseline_val_acc"] < 1
    train = [r for r in m if "loss" in r]
    assert len(train) == STEPS and all(r["tokens_per_s"] > 0 for r in train)
    assert all(0.1 <= r["lambda"] <= 0.5 for r in train)
    cfg = json.loads((full_run / "config.json").read_text())
    assert cfg["model"]["name"] == "tiny" and cfg["tokenizer"]["bins"] == 128
    assert len(cfg["dataset"]["manifest_sha256"]) == 64 and cfg["step"] == STEPS
    # no pickle anywhere in the run folder
    files = {p.suffix for p in full_run.rglob("*") if p.is_file()}
    assert files <= {".json", ".jsonl", ".safetensors"}, files


def _wait_for_checkpoint(proc: subprocess.Popen, run: Path, step: int, timeout: float) -> None:
    t0 = time.time()
    while time.time() - t0 < timeout:
        latest = run / "latest.json"
        if latest.is_file() and json.loads(latest.read_text())["step"] >= step:
            return
        if proc.poll() is not None:
            raise AssertionError(f"training ended before the kill: {proc.stderr.read()}")
        time.sleep(0.05)
    raise AssertionError("no checkpoint in time")


def test_kill_and_resume_equals_uninterrupted(dataset, full_run, tmp_path):
    """SIGKILL right after the step-3 checkpoint, --resume: identical final weights and the
    same loss curve (the same seed gives the same run, in another process too)."""
    run = tmp_path / "killed"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    proc = subprocess.Popen([sys.executable, "-m", "cityweaver", "train", str(dataset), "-o",
                             str(run), *ARGS], stderr=subprocess.PIPE, text=True, env=env)
    try:
        _wait_for_checkpoint(proc, run, 3, timeout=120)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    done_before = json.loads((run / "latest.json").read_text())["step"]
    assert done_before < STEPS
    res = CliRunner().invoke(main, ["train", str(dataset), "-o", str(run), *ARGS, "--resume"])
    assert res.exit_code == 0, res.output
    assert "resumed" in res.output
    a = load_file(str(full_run / "model.safetensors"))
    b = load_file(str(run / "model.safetensors"))
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    la = [r["loss"] for r in metrics(full_run) if "loss" in r]
    lb = [r["loss"] for r in metrics(run) if "loss" in r]
    assert la == lb


def test_resume_refuses_changed_settings(dataset, full_run, tmp_path):
    res = CliRunner().invoke(main, ["train", str(dataset), "-o", str(full_run), *ARGS,
                                    "--resume", "--seed", "4"])
    assert res.exit_code == 2 and "differ" in res.output


def test_bad_dataset_is_one_line_error(tmp_path):
    res = CliRunner().invoke(main, ["train", str(tmp_path), "-o", str(tmp_path / "r")])
    assert res.exit_code == 2
    assert "no manifest.json" in res.output


def test_augment_and_no_images_ablation(dataset, tmp_path):
    """Rotation augmentation and the no-image ablation run through the same loop and are
    recorded in the checkpoint config."""
    run = tmp_path / "abl"
    args = [a if a != str(STEPS) else "2" for a in ARGS]
    res = CliRunner().invoke(main, ["train", str(dataset), "-o", str(run), *args, "--augment",
                                    "--no-images", "--max-len", "600"])
    assert res.exit_code == 0, res.output
    cfg = json.loads((run / "config.json").read_text())["training"]
    assert cfg["augment"] and not cfg["use_images"] and cfg["max_train_len"] == 600
    assert all(r["contrastive"] == 0.0 for r in metrics(run) if "loss" in r)


def test_batch_larger_than_split_is_one_line_error(dataset, tmp_path):
    """Was a ZeroDivisionError: now exit 2 and the largest batch size that fits."""
    n = len(load_split(dataset, "train"))
    args = [a if a != "4" else str(n + 1) for a in ARGS]
    res = CliRunner().invoke(main, ["train", str(dataset), "-o", str(tmp_path / "r"), *args])
    assert res.exit_code == 2, res.output
    assert f"--batch-size {n + 1} is larger than the" in res.output
    assert "Traceback" not in res.output


def test_unified_view_decodes_to_the_axis_mesh(dataset):
    """Every sample of the real dataset, converted to unified ids on load, decodes (with a
    unified tokenizer) to exactly the triangles the axis ids decode to."""
    axis, uni = load_split(dataset, "train"), load_split(dataset, "train", unified_bins=128)
    ta, tu = MeshTokenizer(128, "axis"), MeshTokenizer(128, "unified")
    assert len(axis) == len(uni) > 0
    for i in range(len(axis)):
        a, u = axis[i], uni[i]
        assert u.prompt_len == a.prompt_len and len(u.tokens) == len(a.tokens)
        assert int(u.tokens.max()) < tu.vocab_size
        da, du = ta.decode(a.tokens, a.box.numpy()), tu.decode(u.tokens, u.box.numpy())
        assert len(da.triangles) > 0
        np.testing.assert_array_equal(da.triangles, du.triangles)
        np.testing.assert_array_equal(da.part, du.part)


@settings(max_examples=60, deadline=None)
@given(bins=st.integers(2, 256), seed=st.integers(0, 2**32 - 1), n=st.integers(1, 30))
def test_conversion_equals_unified_encoding(bins, seed, n):
    """Converting axis ids gives the very ids a unified tokenizer encodes the mesh to."""
    rng = np.random.default_rng(seed)
    tris = rng.uniform(-50, 50, (n, 3, 3))
    types = rng.integers(0, 4, n)
    ea = MeshTokenizer(bins, "axis").encode_triangles(tris, types)
    eu = MeshTokenizer(bins, "unified").encode_triangles(tris, types, ea.box)
    np.testing.assert_array_equal(axis_to_unified(ea.ids, bins), eu.ids)


def test_unified_config_trains_and_generates(dataset, tmp_path):
    """tiny_unified on the axis dataset: a 132-id model whose checkpoint says "unified", and
    `cityweaver generate --model` runs it (the sampler's unified constraints)."""
    run = tmp_path / "uni"
    args = [a if a not in ("tiny", str(STEPS)) else {"tiny": "tiny_unified"}.get(a, "2")
            for a in ARGS]
    res = CliRunner().invoke(main, ["train", str(dataset), "-o", str(run), *args])
    assert res.exit_code == 0, res.output
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["model"]["tokenizer_mode"] == "unified" and cfg["model"]["bins"] == 128
    assert cfg["tokenizer"]["mode"] == "unified" and cfg["tokenizer"]["vocab_size"] == 132
    assert cfg["tokenizer"]["converted_from"] == "axis"
    assert load_file(str(run / "model.safetensors"))["decoder.tok.weight"].shape[0] == 132
    out = tmp_path / "gen.city.json"
    res = CliRunner().invoke(main, ["generate", str(SAMPLES / "osaka_51357382.city.json"),
                                    "--model", str(run), "--method", "mesh", "--max-rounds",
                                    "1", "--candidates", "2", "--max-faces", "12", "-q", "-o",
                                    str(out)], catch_exceptions=False)
    assert res.exit_code in (0, 1), res.output
    doc = json.loads(out.read_text())
    assert len(doc["CityObjects"]) >= 4
    assert doc["metadata"]["cw_model"]["sha256"]


def test_precision_fp32_and_bf16_train_to_nearly_the_same_loss(dataset, tmp_path):
    """--precision changes the arithmetic, not the run: two steps in fp32 and in bf16 autocast
    give the same first loss to bf16's ~3 significant digits, and the choice is recorded."""
    args = [a if a != str(STEPS) else "2" for a in ARGS]
    first = {}
    for prec in ("fp32", "bf16"):
        run = tmp_path / prec
        res = CliRunner().invoke(main, ["train", str(dataset), "-o", str(run), *args,
                                        "--precision", prec])
        assert res.exit_code == 0, res.output
        assert f"on cpu ({prec})" in res.output
        assert json.loads((run / "config.json").read_text())["training"]["precision"] == prec
        first[prec] = next(r["ce"] for r in metrics(run) if "ce" in r)
    assert first["fp32"] != first["bf16"]
    assert abs(first["fp32"] - first["bf16"]) < 0.02 * first["fp32"]


def test_init_starts_from_a_trained_models_weights(dataset, tmp_path):
    """--init: step 0 of the new run evaluates exactly as the trained model did at its end (same
    weights, same validation samples), with a fresh schedule; another architecture is a
    one-line error."""
    first, run = tmp_path / "first", tmp_path / "second"
    res = CliRunner().invoke(main, ["train", str(dataset), "-o", str(first), *ARGS,
                                    "--steps", "6"])  # the last --steps counts
    assert res.exit_code == 0, res.output
    args = [*ARGS, "--steps", "2"]
    res = CliRunner().invoke(main, ["train", str(dataset), "-o", str(run), *args,
                                    "--init", str(first)])
    assert res.exit_code == 0, res.output
    end = [r for r in metrics(first) if "val_loss" in r][-1]
    start = next(r for r in metrics(run) if "val_loss" in r)
    assert end["step"] == 6 and start["step"] == 0
    assert start["val_loss"] == pytest.approx(end["val_loss"], rel=1e-5)
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["training"]["init"] == str(first) and cfg["step"] == 2
    other = CliRunner().invoke(main, ["train", str(dataset), "-o", str(tmp_path / "o"),
                                      *[a if a != "tiny" else "small" for a in args],
                                      "--init", str(first)])
    assert other.exit_code == 2 and "another architecture" in other.output


@pytest.mark.parametrize(("change", "words"), [
    ({"bins": 0}, "bins must be a positive integer"),
    ({"d_model": 197}, "must split into 4 heads"),
    ({"tokenizer_mode": "axes"}, "tokenizer_mode must be one of"),
    ({"dropout": 1.5}, "dropout must be in"),
])
def test_a_damaged_model_config_is_one_line_naming_it(dataset, tmp_path, change, words):
    """Issue 18 item 12: tokenizer bins 0 was a ValueError traceback, a d_model the heads do not
    divide another one deep in torch."""
    cfg = json.loads((CONFIGS_DIR / "tiny.json").read_text()) | change
    path = tmp_path / "damaged.json"
    path.write_text(json.dumps(cfg))
    res = subprocess.run([sys.executable, "-m", "cityweaver", "train", str(dataset), "-o",
                          str(tmp_path / "run"), "--config", str(path), "--steps", "1"],
                         capture_output=True, text=True, check=False)
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1, res.stderr
    assert str(path) in lines[0] and words in lines[0]
    assert not (tmp_path / "run" / "model.safetensors").exists()


def test_weights_of_another_d_model_are_one_line(full_run, tmp_path):
    """Issue 18 item 12: config.json edited to another d_model printed torch's 87-line list of
    shape mismatches; now the first one, in one line naming the weights file."""
    bad = tmp_path / "model"
    shutil.copytree(full_run, bad)
    meta = json.loads((bad / "config.json").read_text())
    meta["model"]["d_model"] = 256
    (bad / "config.json").write_text(json.dumps(meta))
    res = subprocess.run([sys.executable, "-m", "cityweaver", "generate",
                          str(SAMPLES / "osaka_51357382.city.json"), "--method", "mesh",
                          "--model", str(bad), "-o", str(tmp_path / "out.city.json")],
                         capture_output=True, text=True, check=False)
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1, res.stderr
    assert "model.safetensors" in lines[0] and "do not match config.json" in lines[0]
    assert not (tmp_path / "out.city.json").exists()


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[:200])


@pytest.mark.parametrize(("damage", "named", "words"), [
    (lambda run, ck: (run / "latest.json").write_text("{garbage"), "latest.json", "unreadable"),
    (lambda run, ck: (run / "latest.json").write_text(json.dumps({"step": 3, "dir": "/etc"})),
     "latest.json", "inside the run folder"),
    (lambda run, ck: (run / "latest.json").write_text(json.dumps({"step": 3,
                                                                  "dir": "../../x"})),
     "latest.json", "inside the run folder"),
    (lambda run, ck: (ck / "trainer.json").write_text("[1, 2]"), "trainer.json", "not an object"),
    (lambda run, ck: _truncate(ck / "model.safetensors"), "model.safetensors", "damaged"),
    (lambda run, ck: _truncate(ck / "optimizer.safetensors"), "optimizer.safetensors",
     "damaged"),
])
def test_resume_from_a_damaged_checkpoint_is_one_line(dataset, full_run, tmp_path, damage,
                                                      named, words):
    """Issue 18 item 12 for the mesh trainer: garbage latest.json / trainer.json and truncated
    safetensors were tracebacks, and latest.json pointing outside the run was followed."""
    run = tmp_path / "run"
    shutil.copytree(full_run, run)
    ck = run / json.loads((run / "latest.json").read_text())["dir"]
    damage(run, ck)
    res = subprocess.run([sys.executable, "-m", "cityweaver", "train", str(dataset), "-o",
                          str(run), *ARGS, "--resume"], capture_output=True, text=True,
                         check=False)
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1, res.stderr
    assert named in lines[0] and words in lines[0]
