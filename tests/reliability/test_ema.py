"""stage.ema: the stage's result is the exponential moving average of its weights (BatchNorm's
statistics too), checked against the average computed by hand from every step's weights; a killed
run resumes to the same average; the config refuses decays outside [0, 1)."""
from __future__ import annotations

import pytest
import torch

import train
from cli import UserError
from configs import Config, ConfigError, StageConfig, load_config
from reliability_support import TinyItems


def _model():
    torch.manual_seed(0)
    return torch.nn.Sequential(torch.nn.Linear(12, 5), torch.nn.BatchNorm1d(5), torch.nn.Linear(5, 1))


def _run(run, ema, steps=12, ckpt_every=1000, stop_at=None, device="cpu"):
    run.mkdir(exist_ok=True)
    cfg = Config()
    rt = train.Runtime(device)
    model = _model().to(device)
    scfg = StageConfig(steps=steps, lr=0.05, ema=ema, log_every=1, ckpt_every=ckpt_every, vis_every=1000)
    stage = train.Stage("stageX", {"m": model}, scfg, run, cfg, rt)
    stage.try_resume()
    states = [{k: v.clone() for k, v in model.state_dict().items()}]
    calls = [0]

    def step_fn(batch):
        if calls[0] and calls[0] == stop_at:
            raise KeyboardInterrupt  # killed before this step
        calls[0] += 1
        if calls[0] > 1:
            states.append({k: v.clone() for k, v in model.state_dict().items()})
        return {"loss": model(batch["image_tgt"].flatten(1)).pow(2).mean()}

    stage.train(train.make_loader(cfg, TinyItems(), rt), step_fn, train.MetricsLog(run / "m.jsonl", True))
    states.append({k: v.clone() for k, v in model.state_dict().items()})
    return stage, model, states


def test_result_is_the_moving_average_of_every_step(tmp_path):
    decay = 0.8
    # The last step's weights with ema 0, recorded after every step: the reference average from them.
    _, plain, states = _run(tmp_path / "plain", 0.0)
    ref = {k: v.double() for k, v in states[0].items()}
    for t, state in enumerate(states[1:], start=1):
        d = min(decay, (1 + t) / (10 + t))
        for k, v in state.items():
            ref[k] = d * ref[k] + (1 - d) * v.double() if v.is_floating_point() else v.double()
    stage, averaged, _ = _run(tmp_path / "ema", decay)
    got = averaged.state_dict()
    assert set(got) == set(ref)
    for k in ref:
        torch.testing.assert_close(got[k].double(), ref[k], rtol=1e-5, atol=1e-6, msg=k)
    # It differs from the last step's weights (the average is not a no-op), BatchNorm's statistics too.
    assert not torch.allclose(got["0.weight"], plain.state_dict()["0.weight"], atol=1e-4)
    assert not torch.allclose(got["1.running_mean"], plain.state_dict()["1.running_mean"], atol=1e-4)
    assert int(got["1.num_batches_tracked"]) == 12
    # The finished checkpoint holds the average as its models, and no separate average.
    ckpt = torch.load(tmp_path / "ema" / "stageX.pt", weights_only=True)
    assert ckpt["done"] and "ema" not in ckpt
    for k in ref:
        torch.testing.assert_close(ckpt["models"]["m"][k].double(), ref[k], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="needs CUDA"))])
def test_killed_run_resumes_to_the_same_average(tmp_path, device):
    """The checkpoint loads to the CPU: the resumed average must continue on the models' device."""
    _, whole, _ = _run(tmp_path / "whole", 0.9, ckpt_every=4, device=device)
    with pytest.raises(KeyboardInterrupt):
        _run(tmp_path / "cut", 0.9, ckpt_every=4, stop_at=7, device=device)
    ckpt = torch.load(tmp_path / "cut" / "stageX.pt", weights_only=True)
    assert ckpt["step"] == 4 and not ckpt["done"] and "ema" in ckpt
    stage, resumed, _ = _run(tmp_path / "cut", 0.9, ckpt_every=4, device=device)
    assert stage.step == 12
    for k, v in whole.state_dict().items():
        torch.testing.assert_close(resumed.state_dict()[k], v, rtol=0, atol=0, msg=k)


def test_resume_without_an_average_is_refused(tmp_path):
    with pytest.raises(KeyboardInterrupt):
        _run(tmp_path, 0.0, ckpt_every=4, stop_at=6)
    with pytest.raises(UserError, match=r"stageX.ema is 0.9 .*holds no average.*--set stageX.ema=0"):
        _run(tmp_path, 0.9, ckpt_every=4)


@pytest.mark.parametrize("bad", ["1.0", "1.5", "-0.1", "nan"])
def test_config_refuses_decays_outside_0_1(bad):
    with pytest.raises(ConfigError, match="stage3.ema"):
        load_config(None, [f"stage3.ema={bad}"])
    assert load_config(None, ["stage3.ema=0.99"]).stage3.ema == 0.99


def test_last_picture_shows_the_average(tmp_path):
    """The picture of the last step is drawn again once the average replaces the weights."""
    (tmp_path / "r").mkdir()
    cfg, rt, model = Config(), train.Runtime("cpu"), _model()
    scfg = StageConfig(steps=12, lr=0.05, ema=0.8, log_every=1, ckpt_every=1000, vis_every=6)
    stage = train.Stage("stageX", {"m": model}, scfg, tmp_path / "r", cfg, rt)
    drawn = []

    def vis_fn(batch, step):
        drawn.append((step, model[0].weight.detach().clone()))

    stage.train(train.make_loader(cfg, TinyItems(), rt), lambda b: {"loss": model(b["image_tgt"].flatten(1)).pow(2).mean()},
                train.MetricsLog(tmp_path / "r" / "m.jsonl", True), vis_fn=vis_fn)
    assert [s for s, _ in drawn] == [6, 12, 12]
    assert torch.equal(drawn[-1][1], model[0].weight)  # the average
    assert not torch.allclose(drawn[-2][1], drawn[-1][1], atol=1e-4)  # the last step's weights before it
