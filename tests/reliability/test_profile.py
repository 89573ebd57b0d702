"""MOVINGINDOOR_PROFILE=START:STOP: a stage profiles those optimizer steps and writes RUN/STAGE_profile.txt
(the steps it covered, the wall time per step, the ops by self time and by calls); a window past the stage's end stops at
its last step; a malformed window is refused by name."""
from __future__ import annotations

import re

import pytest
import torch

import train
from cli import UserError
from configs import Config, StageConfig
from reliability_support import TinyItems


def _train(run, steps):
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(12, 5), torch.nn.Tanh(), torch.nn.Linear(5, 1))
    cfg, rt = Config(), train.Runtime("cpu")
    scfg = StageConfig(steps=steps, lr=0.05, log_every=1, ckpt_every=1000, vis_every=1000)
    stage = train.Stage("stageX", {"m": model}, scfg, run, cfg, rt)
    calls = []

    def step_fn(batch):
        calls.append(stage.step)
        return {"loss": model(batch["image_tgt"].flatten(1)).pow(2).mean()}

    stage.train(train.make_loader(cfg, TinyItems(), rt), step_fn, train.MetricsLog(run / "m.jsonl", True))
    return calls


@pytest.mark.parametrize("window, steps, covered", [("2:5", 9, (2, 5)), ("6:100", 9, (6, 9))])
def test_the_window_is_profiled(tmp_path, monkeypatch, window, steps, covered):
    monkeypatch.setenv("MOVINGINDOOR_PROFILE", window)
    calls = _train(tmp_path, steps)
    assert calls == list(range(steps))  # profiling changes nothing about the steps run
    text = (tmp_path / "stageX_profile.txt").read_text()
    first, last = covered
    m = re.match(r"stageX: optimizer steps (\d+)-(\d+) \((\d+)\), ([\d.]+) ms wall per step on cpu", text)
    assert m and (int(m[1]), int(m[2]), int(m[3])) == (first, last, last - first) and float(m[4]) > 0
    # the model's own ops were recorded: its two Linear layers' forward, once per profiled step
    by_time = text.split("By calls (")[0]
    row = next(line for line in by_time.splitlines() if line.strip().startswith("aten::addmm "))
    assert int(row.split()[-1]) == 2 * (last - first)
    # the table by calls: in falling order of calls; its header's count per step at least the addmm's
    by_calls = text.split("By calls (")[1]
    per_step = float(by_calls.split(" aten op calls per step")[0])
    counts = [int(line.split()[-1]) for line in by_calls.splitlines() if line.split() and line.split()[-1].isdigit()]
    assert counts == sorted(counts, reverse=True) and len(counts) > 2 and per_step >= 2


def test_without_the_variable_nothing_is_written(tmp_path, monkeypatch):
    monkeypatch.delenv("MOVINGINDOOR_PROFILE", raising=False)
    _train(tmp_path, 3)
    assert not (tmp_path / "stageX_profile.txt").exists()


@pytest.mark.parametrize("bad", ["5:2", "3", "a:b", "-1:4"])
def test_a_malformed_window_is_refused(tmp_path, monkeypatch, bad):
    monkeypatch.setenv("MOVINGINDOOR_PROFILE", bad)
    with pytest.raises(UserError, match=re.escape(f"MOVINGINDOOR_PROFILE must be START:STOP") + ".*" + re.escape(repr(bad))):
        _train(tmp_path, 3)
