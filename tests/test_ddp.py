"""DDP training: two CPU processes (gloo) under torchrun end with identical weights."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch", reason="the training extra is not installed (torch): pip install -e '.[training]'")

REPO = Path(__file__).resolve().parents[1]


def test_two_gloo_ranks_hold_identical_weights(tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE", PYTHONPATH=str(REPO))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "training.train", "--config", "smoke", "--out", str(tmp_path), "--max-steps", "2", "--no-progress",
           "--save-rank-weights", "--set", "plots=false"]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    ranks = [torch.load(tmp_path / f"rank{r}_weights.pt", weights_only=True) for r in (0, 1)]
    assert ranks[0].keys() == ranks[1].keys()
    for key in ranks[0]:
        assert torch.equal(ranks[0][key], ranks[1][key]), key
    ckpt = torch.load(tmp_path / "last.pt", weights_only=False)
    assert ckpt["world_size"] == 2 and ckpt["samples_seen"] == 2 * 2 * 4  # 2 steps x 2 ranks x batch 4
    # each rank drew its own samples (own generator states), all of them kept for an exact resume
    assert len(ckpt["ranks"]) == 2
    assert not torch.equal(ckpt["ranks"][0]["source"]["torch"], ckpt["ranks"][1]["source"]["torch"])
    # rank 0 checkpointed what both ranks hold (batch-norm statistics averaged over the ranks)
    for key, value in ckpt["model"].items():
        assert torch.equal(value, ranks[0][key]), key
