"""The stages' learning-rate schedule and stage3.depth_warmup: each parameter group's rate at every
step against torch's own schedulers (no warmup) and against the rate computed by hand (warmup); a
killed run with a warmup resumes to the weights of an uninterrupted one; the config refuses what has
no meaning."""
from __future__ import annotations

import pytest
import torch

import train
from configs import Config, ConfigError, StageConfig, load_config
from reliability_support import TinyItems


def _models():
    torch.manual_seed(0)
    return {"a": torch.nn.Linear(12, 3), "b": torch.nn.Sequential(torch.nn.Linear(3, 1))}


def _run(run, steps=12, schedule="step", warmup=None, ckpt_every=1000, stop_at=None):
    """Train two small models (b on a's output) for ``steps``; returns the stage, the models and the
    learning rate of every group used at each step."""
    run.mkdir(exist_ok=True)
    cfg = Config()
    rt = train.Runtime("cpu")
    models = _models()
    scfg = StageConfig(steps=steps, lr=0.05, schedule=schedule, log_every=1, ckpt_every=ckpt_every, vis_every=1000)
    stage = train.Stage("stageX", models, scfg, run, cfg, rt, warmup=warmup)
    stage.try_resume()
    used, calls = [], [0]

    def step_fn(batch):
        if calls[0] and calls[0] == stop_at:
            raise KeyboardInterrupt  # killed before this step
        calls[0] += 1
        used.append([g["lr"] for g in stage.optimizer.param_groups])
        return {"loss": models["b"](models["a"](batch["image_tgt"].flatten(1))).pow(2).mean()}

    stage.train(train.make_loader(cfg, TinyItems(), rt), step_fn, train.MetricsLog(run / "m.jsonl", True))
    return stage, models, used


@pytest.mark.parametrize("schedule", ["step", "cosine"])
def test_schedule_without_warmup_is_torchs(tmp_path, schedule):
    """One parameter group (the layout of the checkpoints written before warmups existed) whose rate
    follows torch's MultiStepLR (halved at 75 % of the steps) or CosineAnnealingLR, step by step."""
    stage, _, used = _run(tmp_path, steps=12, schedule=schedule)
    assert len(stage.optimizer.param_groups) == 1
    ref_opt = torch.optim.SGD([torch.zeros(1, requires_grad=True)], lr=0.05)
    ref = (torch.optim.lr_scheduler.MultiStepLR(ref_opt, [9], 0.5) if schedule == "step"
           else torch.optim.lr_scheduler.CosineAnnealingLR(ref_opt, 12))
    expected = []
    for _ in range(12):
        expected.append(ref_opt.param_groups[0]["lr"])
        ref_opt.step()
        ref.step()
    assert [u[0] for u in used] == pytest.approx(expected, rel=1e-12, abs=1e-15)


@pytest.mark.parametrize("schedule", ["step", "cosine"])
def test_warmup_ramps_one_model_only(tmp_path, schedule):
    """With warmup {"b": 5}, b's rate at step k (0-based) is lr * schedule(k) * min(1, (k + 1) / 5);
    a's is lr * schedule(k), in its own group."""
    import math

    stage, models, used = _run(tmp_path, steps=12, schedule=schedule, warmup={"b": 5})
    groups = stage.optimizer.param_groups
    assert len(groups) == 2
    assert {id(p) for p in groups[0]["params"]} == {id(p) for p in models["a"].parameters()}
    assert {id(p) for p in groups[1]["params"]} == {id(p) for p in models["b"].parameters()}
    for k, (lr_a, lr_b) in enumerate(used):
        s = 0.5 if (schedule == "step" and k >= 9) else 1.0
        if schedule == "cosine":
            s = 0.5 * (1 + math.cos(math.pi * k / 12))
        assert lr_a == pytest.approx(0.05 * s, rel=1e-12)
        assert lr_b == pytest.approx(0.05 * s * min(1.0, (k + 1) / 5), rel=1e-12)
    if schedule == "step":
        assert used[0][1] == pytest.approx(0.01) and used[4][1] == pytest.approx(0.05)
    # The log after step k names each group's rate for the next step, the warmed-up model's by name.
    import json
    rec = [json.loads(line) for line in (tmp_path / "m.jsonl").read_text().splitlines()]
    assert [x for r in rec[:-1] for x in (r["lr"], r["lr/b"])] == pytest.approx([x for u in used[1:] for x in u], rel=1e-12)


def test_killed_run_with_a_warmup_resumes_to_the_same_weights(tmp_path):
    """Killed inside the warmup (checkpoint at step 2, killed before step 4), resumed: the rates of
    every step and the final weights equal those of an uninterrupted run."""
    _, whole, used_whole = _run(tmp_path / "whole", warmup={"b": 6}, ckpt_every=2)
    with pytest.raises(KeyboardInterrupt):
        _run(tmp_path / "cut", warmup={"b": 6}, ckpt_every=2, stop_at=3)
    assert torch.load(tmp_path / "cut" / "stageX.pt", weights_only=True)["step"] == 2
    stage, resumed, used = _run(tmp_path / "cut", warmup={"b": 6}, ckpt_every=2)
    assert stage.step == 12
    assert used == used_whole[2:]
    for k in whole:
        for n, v in whole[k].state_dict().items():
            torch.testing.assert_close(resumed[k].state_dict()[n], v, rtol=0, atol=0, msg=f"{k}.{n}")


def test_finished_stage_resumes_from_its_weights_alone(tmp_path):
    """A finished stage's checkpoint without its optimizer state (what scripts/gpu_sweep.sh brings
    back of an SF-Net) resumes as done to the trained weights; a cut-off one without it is refused
    by name."""
    from training.checkpoint import CheckpointError

    def strip(path):
        ckpt = torch.load(path, weights_only=True)
        assert "optimizer" in ckpt
        del ckpt["optimizer"]
        torch.save(ckpt, path)
        return ckpt

    _, trained, _ = _run(tmp_path / "r", steps=6, ckpt_every=2)
    assert strip(tmp_path / "r" / "stageX.pt")["done"]
    stage, resumed, used = _run(tmp_path / "r", steps=6, ckpt_every=2)
    assert stage.done and stage.step == 6 and used == []
    for k in trained:
        for n, v in trained[k].state_dict().items():
            torch.testing.assert_close(resumed[k].state_dict()[n], v, rtol=0, atol=0, msg=f"{k}.{n}")
    with pytest.raises(KeyboardInterrupt):
        _run(tmp_path / "cut", steps=6, ckpt_every=2, stop_at=3)
    assert not strip(tmp_path / "cut" / "stageX.pt")["done"]
    with pytest.raises(CheckpointError, match=r"stageX\.pt holds no optimizer state.*stopped at step 2 of 6"):
        _run(tmp_path / "cut", steps=6, ckpt_every=2)


def test_warmup_of_an_unknown_model_is_refused(tmp_path):
    with pytest.raises(ValueError, match=r"warmup names \['depth'\].*stage's models \['a', 'b'\]"):
        train.Stage("stageX", _models(), StageConfig(), tmp_path, Config(), train.Runtime("cpu"), warmup={"depth": 5})


def test_config_depth_warmup():
    assert load_config(None, ["stage3.depth_warmup=150"]).stage3.depth_warmup == 150
    with pytest.raises(ConfigError, match="stage3.depth_warmup: must be >= 0"):
        load_config(None, ["stage3.depth_warmup=-1"])
    with pytest.raises(ConfigError, match="stage1.depth_warmup: stage 1 trains SF-Net alone"):
        load_config(None, ["stage1.depth_warmup=10"])
