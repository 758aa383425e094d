"""`python -m fast.train` under torchrun: 2 CPU processes (gloo) stay in lockstep.

Each process saves its final state dict; parameters AND BatchNorm buffers must be identical across
the ranks and equal to the checkpoint rank 0 wrote, and only rank 0 writes the run folder.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from test_train import tiny, write_ft3d

ROOT = Path(__file__).resolve().parents[1]

WORKER = """
import os, sys
import torch
from fast.train import main

out = sys.argv[1]
result = main(sys.argv[2:])
torch.save(result.model.state_dict(), os.path.join(out, f"rank{os.environ['RANK']}.pt"))
"""


@pytest.mark.skipif(not torch.distributed.is_available() or not torch.distributed.is_gloo_available(),
                    reason="torch.distributed with gloo is not available in this torch build")
def test_two_processes_keep_identical_weights(tmp_path):
    data = tmp_path / "ft3d"
    write_ft3d(data / "train", 8, seed=3)
    write_ft3d(data / "test", 3, seed=4)
    (tmp_path / "worker.py").write_text(WORKER)
    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path / "cache"), "OMP_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    args = tiny(data, tmp_path / "runs", "--name", "ddp", "--epochs", "2", "--input", "rgb",
                "--loss", "l2+pp+cos", "--threads", "1")
    proc = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
         str(tmp_path / "worker.py"), str(tmp_path), *args],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "2 process(es)" in proc.stdout and proc.stdout.count("epoch 2/2:") == 1  # rank 0 alone reports
    r0 = torch.load(tmp_path / "rank0.pt", weights_only=True)
    r1 = torch.load(tmp_path / "rank1.pt", weights_only=True)
    assert r0.keys() == r1.keys()
    assert any("running_mean" in k for k in r0) and any(k.endswith("weight") for k in r0)
    assert r0["_extra_state"] == r1["_extra_state"]  # the configuration
    r0, r1 = ({k: v for k, v in r.items() if k != "_extra_state"} for r in (r0, r1))
    for k in r0:  # parameters and buffers (BatchNorm running statistics, batch counters)
        assert torch.equal(r0[k], r1[k]), k
    ckpt = torch.load(tmp_path / "runs" / "ddp" / "last.pt", weights_only=True)
    assert ckpt["epoch"] == 2 and ckpt["step"] == 4  # 8 pairs, global batch 4: 2 steps an epoch
    for k in r0:
        assert torch.equal(ckpt["model"][k], r0[k]), k
    assert len(ckpt["rng"]) == 2  # each rank's RNG state
    assert len(list((tmp_path / "runs").iterdir())) == 1
