"""torchrun with two CPU processes (gloo) on the tiny set: identical weights on both ranks after
every step, and the same losses as one process with the same global batch."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from data import synthetic

ROOT = Path(__file__).resolve().parents[1]
STEPS = 3


@pytest.fixture(scope="module")
def tiny_set(tmp_path_factory):
    return synthetic.generate("tiny", 0, tmp_path_factory.mktemp("tiny") / "set", progress=False)


def run(tiny_set, out, cache, nproc):
    env = dict(os.environ, PYTHONPATH=str(ROOT), MOVINGINDOOR_SYNC_LOG="1", OMP_NUM_THREADS="1")
    args = ["train.py", "--config", "configs/tiny.yaml", "--out", str(out), "--no-eval",
            "--set", f"data.root={tiny_set}", "--set", f"data.cache_dir={cache}",
            "--set", f"stage1.steps={STEPS}", "--set", f"stage3.steps={STEPS}",
            "--set", "stage1.log_every=1", "--set", "stage3.log_every=1", "--set", "filter.enabled=false"]
    if nproc > 1:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}", *args]
    else:
        cmd = [sys.executable, *args]
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def test_two_ranks_match_one_process(tiny_set, tmp_path):
    cache = tmp_path / "cache"
    single = run(tiny_set, tmp_path / "single", cache, 1)
    double = run(tiny_set, tmp_path / "ddp", cache, 2)
    # identical parameters on both ranks after every step of both stages
    r0 = (tmp_path / "ddp" / "param_sums.rank0.jsonl").read_text().splitlines()
    r1 = (tmp_path / "ddp" / "param_sums.rank1.jsonl").read_text().splitlines()
    assert len(r0) == len(r1) == 2 * STEPS
    for a, b in zip(r0, r1):
        a, b = json.loads(a), json.loads(b)
        assert (a["stage"], a["step"]) == (b["stage"], b["step"])
        assert a["sums"] == b["sums"], f"ranks differ after {a['stage']} step {a['step']}"
    # The same global batches give the same losses. SF-Net has no batch statistics: stage 1 matches
    # tightly. Stage 3 has two: BatchNorm sees half the batch per rank, and berHu's threshold
    # c = 0.2 max|d| is taken over each rank's half; so stage 3 is compared on its photometric and
    # smoothness terms (rank-averaged), to a tolerance.
    assert [(r["stage"], r["step"]) for r in single] == [(r["stage"], r["step"]) for r in double]
    for s, d in zip(single, double):
        keys = ["train/loss"] if s["stage"] == "stage1" else ["train/photo", "train/depth_smooth"]
        tol = 1e-4 if s["stage"] == "stage1" else 0.05
        for k in keys:
            assert d[k] == pytest.approx(s[k], rel=tol), (s["stage"], s["step"], k)
    assert json.loads((tmp_path / "ddp" / "meta.json").read_text())["world_size"] == 2
