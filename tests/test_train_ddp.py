"""Training across processes (issue 19): ``torchrun`` with 2 CPU processes (gloo) runs the
mesh trainer under DistributedDataParallel, and its weights are those of one process that
accumulates the same two micro-batches per step (DDP averages the ranks' gradients)."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import load_file

ROOT = Path(__file__).resolve().parent.parent
ARGS = ["--config", "tiny", "--steps", "3", "--batch-size", "2", "--lr", "2e-3", "--warmup", "1",
        "--eval-every", "3", "--save-every", "3", "--log-every", "1", "--max-eval", "4",
        "--threads", "1", "--seed", "5", "--device", "cpu"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_torchrun_two_gloo_processes_equal_one_process_with_accumulation(sample_dataset,
                                                                         tmp_path):
    torchrun = shutil.which("torchrun") or str(Path(sys.executable).with_name("torchrun"))
    if not Path(torchrun).exists():
        pytest.skip("torchrun not installed")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    ddp = subprocess.run([torchrun, "--nnodes", "1", "--nproc_per_node", "2",
                          "--master_addr", "127.0.0.1", "--master_port", str(free_port()),
                          "-m", "cityweaver", "train", str(sample_dataset),
                          "-o", str(tmp_path / "ddp"), *ARGS],
                         capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    assert ddp.returncode == 0, ddp.stderr[-3000:]
    assert "×1×2" in ddp.stderr  # batch 2 × accumulation 1 × world 2
    one = subprocess.run([sys.executable, "-m", "cityweaver", "train", str(sample_dataset),
                          "-o", str(tmp_path / "one"), *ARGS, "--grad-accum", "2"],
                         capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    assert one.returncode == 0, one.stderr[-3000:]
    a = load_file(str(tmp_path / "ddp" / "model.safetensors"))
    b = load_file(str(tmp_path / "one" / "model.safetensors"))
    assert a.keys() == b.keys() and a
    for k in a:
        np.testing.assert_allclose(a[k], b[k], rtol=1e-4, atol=1e-5, err_msg=k)
