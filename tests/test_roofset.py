"""The roof dataset and the roof model's training, on the samples and a real NRW tile."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from cityweaver.cli import main
from cityweaver.data.roofset import RoofBuildOptions, build_roof_dataset, read_roof_shards
from cityweaver.errors import InputError
from cityweaver.geometry.roof_primitives import KINDS
from cityweaver.model.roofnet import SCALARS, load_roofnet


@pytest.fixture(scope="module")
def roof_dataset(samples, tmp_path_factory) -> str:
    out = tmp_path_factory.mktemp("roofset") / "ds"
    inputs = sorted(samples.glob("*.gml"))
    build_roof_dataset(inputs, out, RoofBuildOptions(split=0.6, progress=False))
    return str(out)


def test_samples_are_what_generation_will_see(roof_dataset, samples):
    m = json.loads(Path(roof_dataset, "manifest.json").read_text())
    assert m["kind"] == "roof" and m["counts"]["train"] > 50 and m["counts"]["val"] > 0
    assert set(m["counts"]["kinds"]) <= set(KINDS)
    for split in ("train", "val"):
        d = read_roof_shards(roof_dataset, split)
        n = len(d["kind"])
        assert d["image"].shape == (n, 2, 32, 32, 3) and d["image"].dtype == np.uint8
        assert d["scalars"].shape == (n, len(SCALARS))
        # the target is finite over most of each footprint and relative to the input height
        t = d["target"].astype(np.float32)
        inside = d["mask"] > 0
        cover = ((np.isfinite(t) & inside).sum(axis=(1, 2))
                 / np.maximum(inside.sum(axis=(1, 2)), 1))
        assert np.median(cover) > 0.9
        assert 0.3 < np.nanmedian(np.where(inside, t, np.nan)) < 1.5
        # the two crops of a sample differ (two styles), and differ between samples
        assert np.abs(d["image"][:, 0].astype(int) - d["image"][:, 1]).mean() > 2
    # areas never straddle the split
    tr, va = read_roof_shards(roof_dataset, "train"), read_roof_shards(roof_dataset, "val")
    assert not set(tr["area"]) & set(va["area"])


def test_a_failed_build_leaves_nothing(tmp_path, samples):
    out = tmp_path / "ds"
    with pytest.raises(InputError):
        build_roof_dataset([samples / "no-such-file.gml"], out, RoofBuildOptions(progress=False))
    assert not out.exists() and not list(tmp_path.glob(".ds.*"))


def test_jobs_give_the_same_dataset(samples, tmp_path):
    inputs = sorted(samples.glob("*.gml"))
    a, b = tmp_path / "a", tmp_path / "b"
    build_roof_dataset(inputs, a, RoofBuildOptions(split=0.6, progress=False))
    build_roof_dataset(inputs, b, RoofBuildOptions(split=0.6, progress=False, jobs=2))
    for split in ("train", "val"):
        da, db = read_roof_shards(a, split), read_roof_shards(b, split)
        for k in da:
            assert np.array_equal(da[k], db[k], equal_nan=da[k].dtype.kind == "f"), k


def _train(roof_dataset, run, *extra) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "cityweaver", "train", roof_dataset,
                             "-o", str(run), "--epochs", "6", "--batch-size", "16",
                             "--save-every", "5", "--eval-every", "5", *extra],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def test_training_killed_and_resumed_ends_with_the_same_weights(roof_dataset, tmp_path):
    """A run SIGKILLed after its first checkpoint and --resume'd gives the weights of an
    uninterrupted run (data order, styles, dropout and augmentation follow seed and step)."""
    straight = tmp_path / "straight"
    assert _train(roof_dataset, straight).wait(timeout=600) == 0
    broken = tmp_path / "broken"
    proc = _train(roof_dataset, broken)
    deadline = time.time() + 300
    while not (broken / "ckpt" / "step-5" / "trainer.json").exists():
        assert proc.poll() is None and time.time() < deadline
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (broken / "model.safetensors").exists()
    res = _train(roof_dataset, broken, "--resume")
    assert res.wait(timeout=600) == 0, res.stderr.read()
    a, _ = load_roofnet(straight)
    b, _ = load_roofnet(broken)
    for (k, va), (_, vb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert np.array_equal(va.numpy(), vb.numpy()), k
    cfg = json.loads((straight / "config.json").read_text())
    assert cfg["kind"] == "cityweaver-roofnet" and cfg["final"]["val"]["height_mae"] < 1.0
    assert (straight / "dataset_manifest.json").is_file()


def test_resume_refuses_other_settings_and_damaged_state(roof_dataset, tmp_path):
    run = tmp_path / "run"
    proc = _train(roof_dataset, run)
    while not (run / "ckpt" / "step-5" / "trainer.json").exists():
        assert proc.poll() is None
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    r = CliRunner().invoke(main, ["train", roof_dataset, "-o", str(run), "--epochs", "6",
                                  "--batch-size", "32", "--resume"])
    assert r.exit_code == 2 and "other settings" in r.output and "batch_size" in r.output
    (run / "latest.json").write_text('{"step": "x"')
    r = CliRunner().invoke(main, ["train", roof_dataset, "-o", str(run), "--resume"])
    assert r.exit_code == 2 and "latest.json" in r.output
    (run / "latest.json").write_text('{"step": 5, "final": false}')
    (run / "ckpt" / "step-5" / "model.safetensors").write_bytes(b"\x00" * 10)
    r = CliRunner().invoke(main, ["train", roof_dataset, "-o", str(run), "--epochs", "6",
                                  "--batch-size", "16", "--save-every", "5", "--eval-every",
                                  "5", "--resume"])
    assert r.exit_code == 2 and "model.safetensors" in r.output
    assert len(r.output.strip().splitlines()) == 1


@pytest.mark.parametrize("damage", ["truncated", "empty", "garbage"])
def test_a_damaged_shard_is_a_one_line_error(roof_dataset, tmp_path, damage):
    """Issue 18: a truncated shard was a BadZipFile traceback, a 0-byte one "Aborted!"."""
    import shutil

    ds = tmp_path / "ds"
    shutil.copytree(roof_dataset, ds)
    shard = sorted((ds / "train").iterdir())[0]
    data = shard.read_bytes()
    shard.write_bytes({"truncated": data[: len(data) // 2], "empty": b"",
                       "garbage": b"not a shard" * 10}[damage])
    r = CliRunner().invoke(main, ["train", str(ds), "-o", str(tmp_path / "run"), "--steps", "2"])
    lines = r.output.strip().splitlines()
    assert r.exit_code == 2 and len(lines) == 1, r.output
    assert "unreadable shard" in lines[0] and shard.name in lines[0]
    assert not (tmp_path / "run" / "model.safetensors").exists()
