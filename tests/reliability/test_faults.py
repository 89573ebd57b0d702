"""Faults during training: SIGKILL at random moments, non-finite losses, unreadable frames.

* Kill and resume: ``train.py`` (the whole pipeline, FULL_SHORT: seeds, stage 1, the filter,
  stage 3, a checkpoint after every step) is SIGKILLed again and again (during checkpoint writes,
  spotted by their temporary file, and after delays drawn from a fixed-seed RNG), then resumed with
  ``--resume`` until it finishes. After every kill each checkpoint file loads with
  ``torch.load(weights_only=True)``, the recorded steps never go back, ``filter.json``,
  ``config.yaml`` and every ``metrics.jsonl`` line parse. At the end both stages are done at their
  step count with every step logged. Exactness: every step logged twice (before a kill and again
  after the resume) logged the same losses, and the final weights and RNG state equal those of an
  uninterrupted run; no temporary file of a killed write is left at the end.
* Non-finite losses: ``train.Stage`` with a small model and a step function that returns NaN or
  Inf on chosen steps: those steps leave the weights and Adam's state untouched, are logged, and 20
  in a row stop the run with a clear error.
* Unreadable frames: a truncated PNG in the training set is skipped and counted (the DataLoader
  keeps its batch size), and ``train.py`` trains through it.
"""
from __future__ import annotations

import json
import logging
import math
import random
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import torch
from reliability_support import (
    FULL_SHORT,
    ROOT,
    SHORT_RUN,
    TinyItems,
    finished_run,
    run_script,
    script_env,
    tiny_dataset,
    train_cmd,
)

STEPS = {"stage1": 3, "stage3": 3}  # FULL_SHORT
KILL_SEED = 20240613
# What each attempt waits for before its SIGKILL: ("write", stage, n), the n-th checkpoint write of
# that stage in this attempt, spotted by its temporary file (the kill lands inside the write), or
# ("delay", seconds after the start, drawn from KILL_SEED: start-up, seeds, a step, the filter...;
# at most 3 s, so that a delay lands before the resumed run is over even on an idle machine).
_rng = random.Random(KILL_SEED)
KILL_PLAN = [("write", "stage1", 2), ("delay", _rng.uniform(0.5, 3)), ("write", "stage3", 1),
             ("delay", _rng.uniform(0.5, 3)), ("write", "stage3", 2), ("delay", _rng.uniform(0.5, 3)),
             ("write", "stage3", 1)]


def _load_ckpt(path: Path) -> dict:
    ck = torch.load(path, map_location="cpu", weights_only=True)
    assert isinstance(ck, dict) and {"models", "step", "done", "optimizer"} <= set(ck), sorted(ck)
    return ck


@dataclass
class Kill:
    trigger: str
    at_s: float
    exit: str
    steps: dict = field(default_factory=dict)
    partial_tmp: int = 0


@dataclass
class Campaign:
    run: Path
    kills: list
    final: subprocess.CompletedProcess
    stale_tmp: list


def _start(args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, *map(str, args)], cwd=ROOT, env=script_env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _identity(path: Path):
    try:
        st = path.stat()
        return st.st_ino, st.st_mtime_ns
    except FileNotFoundError:
        return None


def _wait_and_kill(proc: subprocess.Popen, run: Path, trigger) -> tuple[str, float]:
    """SIGKILL ``proc`` when ``trigger`` fires; (what happened, seconds since the start).

    For ("write", stage, n): the writes this attempt completed are counted by the renames that
    replace ``<stage>.pt`` (its inode changes); once n - 1 are done, the kill comes as soon as the
    temporary file of the next one exists (a write takes 20-60 ms, the poll 2 ms).
    """
    t0 = time.monotonic()
    deadline = t0 + 300
    stale = {p.name for p in run.glob(".*.pt.tmp*")}  # left by earlier kills
    if trigger[0] == "write":
        target, last, done = run / f"{trigger[1]}.pt", _identity(run / f"{trigger[1]}.pt"), 0
    while proc.poll() is None and time.monotonic() < deadline:
        now = time.monotonic() - t0
        if trigger[0] == "delay":
            fire = now >= trigger[1]
        else:
            ident = _identity(target)
            if ident != last:
                done, last = done + 1, ident
            fire = done >= trigger[2] - 1 and any(p.name not in stale for p in run.glob(f".{trigger[1]}.pt.tmp*"))
        if fire:
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            return "killed", now
        time.sleep(0.002)
    if proc.poll() is None:
        proc.kill()
        proc.wait()
        raise AssertionError(f"train.py hung (no {trigger} within 300 s)")
    return f"exited {proc.returncode}", time.monotonic() - t0


def _check_run_folder(run: Path, previous: dict) -> dict:
    """The invariants after a kill; returns the recorded step of each stage."""
    from configs import load_config

    steps = {}
    for stage in STEPS:
        p = run / f"{stage}.pt"
        if p.exists():
            ck = _load_ckpt(p)  # never corrupt: a complete checkpoint or none
            steps[stage] = int(ck["step"])
            assert 0 < ck["step"] <= STEPS[stage] and ck["done"] == (ck["step"] == STEPS[stage])
            assert steps[stage] >= previous.get(stage, 0), f"{stage} went back from {previous[stage]} to {steps[stage]}"
        else:
            assert stage not in previous, f"{stage}.pt disappeared"
    if (run / "config.yaml").exists():
        load_config(run / "config.yaml")
    if (run / "filter.json").exists():
        assert "kept" in json.loads((run / "filter.json").read_text())
    if (run / "metrics.jsonl").exists():
        for line in (run / "metrics.jsonl").read_text().splitlines():
            json.loads(line)
    return steps


@pytest.fixture(scope="module")
def campaign(tmp_path_factory) -> Campaign:
    base = tmp_path_factory.getbasetemp()
    tiny = tiny_dataset(base)
    finished_run(base)  # fills base/cache with the tiny set's seeds (and is the reference below)
    work = tmp_path_factory.mktemp("kill")
    cache = work / "cache"
    shutil.copytree(base / "cache", cache)
    run = work / "run"
    kills, steps = [], {}
    for i, trigger in enumerate(KILL_PLAN):
        before = set(run.glob(".*.pt.tmp*"))
        proc = _start(train_cmd(run, tiny, cache, FULL_SHORT, resume=i > 0))
        what, at = _wait_and_kill(proc, run, trigger)
        if what != "killed":
            assert proc.returncode == 0, f"attempt {i} failed:\n{proc.stderr.read()[-3000:]}"
        partial = 0  # temporaries this attempt left: a kill inside a write
        for tmp in set(run.glob(".*.pt.tmp*")) - before:
            try:
                torch.load(tmp, map_location="cpu", weights_only=True)
            except Exception:
                partial += 1
        steps = _check_run_folder(run, steps)
        label = f"after {trigger[1]:.2f} s" if trigger[0] == "delay" else f"in {trigger[1]} write #{trigger[2]}"
        kills.append(Kill(label, at, what, dict(steps), partial))
        proc.stderr.close()
    final = run_script(train_cmd(run, tiny, cache, FULL_SHORT, resume=True), timeout=600)
    stale = sorted(p.name for p in run.glob(".*.pt.tmp*"))
    summary = [f"{k.trigger}: {k.exit} at {k.at_s:.1f} s, steps {k.steps}, partial tmp {k.partial_tmp}" for k in kills]
    print("\nkill campaign:\n  " + "\n  ".join(summary))
    return Campaign(run, kills, final, stale)


def test_sigkill_at_random_moments_always_resumes(campaign):
    """Robustness: whatever the moment of the kill, the next --resume continues from the last
    complete checkpoint and the run finishes with the right step counts (the per-kill invariants
    are checked in the fixture)."""
    kills = [k for k in campaign.kills if k.exit == "killed"]
    assert len(kills) >= 4, [k.exit for k in campaign.kills]
    assert sum(k.partial_tmp for k in kills) >= 2, "fewer than two kills landed inside a checkpoint write"
    assert campaign.final.returncode == 0, campaign.final.stderr[-3000:]
    for stage, n in STEPS.items():
        ck = _load_ckpt(campaign.run / f"{stage}.pt")
        assert ck["done"] and ck["step"] == n
        assert all(int(s["step"]) == n for s in ck["optimizer"]["state"].values()), "Adam's step count"
    logged = {(json.loads(ln)["stage"], json.loads(ln)["step"])
              for ln in (campaign.run / "metrics.jsonl").read_text().splitlines()}
    assert logged == {(s, k) for s, n in STEPS.items() for k in range(1, n + 1)}, "every step was logged"


def test_resumed_run_equals_the_uninterrupted_run(campaign, tmp_path_factory):
    """Exactness: every step logged twice (before a kill and again after the resume) logged the
    same losses, and the final weights and RNG state are the uninterrupted run's, bit for bit."""
    assert campaign.final.returncode == 0
    by_step: dict = {}
    for line in (campaign.run / "metrics.jsonl").read_text().splitlines():
        r = json.loads(line)
        by_step.setdefault((r["stage"], r["step"]), []).append({k: v for k, v in r.items() if k.startswith("train/")})
    for key, records in by_step.items():
        assert all(rec == records[0] for rec in records), f"{key} logged different losses after a resume: {records}"
    ref = finished_run(tmp_path_factory.getbasetemp())
    for stage in STEPS:
        mine, theirs = _load_ckpt(campaign.run / f"{stage}.pt"), _load_ckpt(ref / f"{stage}.pt")
        for model, state in theirs["models"].items():
            for name, t in state.items():
                assert torch.equal(mine["models"][model][name], t), f"{stage} {model}.{name} differs"
        assert torch.equal(mine["rng"], theirs["rng"]), f"{stage}: RNG state differs from the uninterrupted run"


def test_killed_writes_leave_no_stale_temporaries(campaign):
    assert campaign.final.returncode == 0
    assert not campaign.stale_tmp, campaign.stale_tmp


def test_stale_temporaries_removed_are_only_the_checkpoints_own(tmp_path):
    """A stage start removes ``.<ckpt>.tmp<pid>`` of its own checkpoint and nothing else."""
    import train

    names = [".stageX.pt.tmp123", ".stageX.pt.tmp9", ".stageX.pt.tmp12x", ".stageY.pt.tmp5", "stageX.pt.tmp7",
             ".stageX.pt", ".config.yaml.tmp44", "notes.txt"]
    for n in names:
        (tmp_path / n).write_bytes(b"x")
    stage, _model, _loader, _metrics = _stage(tmp_path, steps=1)
    assert not stage.try_resume()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(names[2:])
    train.remove_stale_temporaries(tmp_path / "config.yaml")
    assert not (tmp_path / ".config.yaml.tmp44").exists() and (tmp_path / ".stageY.pt.tmp5").exists()


class _Killed(Exception):
    pass


def _draws(run: Path, kill_at: int | None, resume: bool) -> list[float]:
    """One process's torch.rand draws per step (a stand-in for dropout or augmentation) of a
    4-step Stage with a checkpoint after every step; ``kill_at``: the call that dies."""
    run.mkdir(exist_ok=True)
    torch.manual_seed(0)  # what train.main does at the start of every process
    stage, model, loader, metrics = _stage(run, steps=4, ckpt_every=1)
    if resume:
        assert stage.try_resume()
    draws = []

    def step_fn(batch):
        if len(draws) == kill_at:
            raise _Killed
        draws.append(float(torch.rand(())))
        return {"loss": model(batch["image_tgt"].flatten(1)).pow(2).mean()}

    try:
        stage.train(loader, step_fn, metrics)
    except _Killed:
        pass
    return draws


def test_resumed_stage_continues_the_random_stream(tmp_path):
    """Killed after step 1 (mid-epoch: 8 items, batch 4) and resumed, a stage must draw the same
    random numbers at steps 2-4 as an uninterrupted one (regression: iterating a DataLoader without
    its own generator drew from the global RNG after the checkpoint's state was restored)."""
    uninterrupted = _draws(tmp_path / "a", None, False)
    first = _draws(tmp_path / "b", 1, False)
    assert first == uninterrupted[:1]
    resumed = _draws(tmp_path / "b", None, True)
    assert first + resumed == uninterrupted


# ----------------------------------------------------------------------------------------------
# non-finite losses


def _stage(tmp_path, steps, lr=0.05, ckpt_every=1000):
    import train
    from configs import Config, StageConfig

    cfg = Config()
    rt = train.Runtime("cpu")
    model = torch.nn.Linear(12, 1)
    scfg = StageConfig(steps=steps, lr=lr, log_every=1, ckpt_every=ckpt_every, vis_every=1000)
    stage = train.Stage("stageX", {"m": model}, scfg, tmp_path, cfg, rt)
    loader = train.make_loader(cfg, TinyItems(), rt)
    metrics = train.MetricsLog(tmp_path / "metrics.jsonl", True)
    return stage, model, loader, metrics


def _snapshot(model):
    return [p.detach().clone() for p in model.parameters()]


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")], ids=["nan", "+inf", "-inf"])
def test_non_finite_loss_skips_the_step(tmp_path, caplog, bad):
    torch.manual_seed(0)
    stage, model, loader, metrics = _stage(tmp_path, steps=8)
    bad_calls = {2, 3, 6}
    before = []

    def step_fn(batch):
        before.append(_snapshot(model))
        loss = model(batch["image_tgt"].flatten(1)).pow(2).mean()
        return {"loss": loss * bad if len(before) - 1 in bad_calls else loss}

    with caplog.at_level(logging.WARNING, logger="training.loop"):
        stage.train(loader, step_fn, metrics)
    after = _snapshot(model)
    states = before[1:] + [after]
    for k in range(8):
        same = all(torch.equal(a, b) for a, b in zip(before[k], states[k]))
        assert same == (k in bad_calls), f"call {k}: weights {'unchanged' if same else 'changed'}"
    assert all(torch.isfinite(p).all() for p in after)
    assert stage.step == 8 and stage.done
    adam = stage.optimizer.state_dict()["state"]
    assert all(int(s["step"]) == 8 - len(bad_calls) for s in adam.values()), "a skipped step advanced Adam"
    warned = [r.getMessage() for r in caplog.records if "non-finite loss" in r.getMessage()]
    assert [f"stageX step {k}: non-finite loss ({float(bad)}); step skipped" for k in sorted(bad_calls)] == warned
    logged = [json.loads(line)["step"] for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert logged == [k + 1 for k in range(8) if k not in bad_calls]
    ck = torch.load(tmp_path / "stageX.pt", weights_only=True)
    assert ck["done"] and all(torch.isfinite(t).all() for t in ck["models"]["m"].values())


def test_persistent_non_finite_loss_stops_the_run(tmp_path):
    stage, model, loader, metrics = _stage(tmp_path, steps=40)
    start = _snapshot(model)

    def step_fn(batch):
        return {"loss": model(batch["image_tgt"].flatten(1)).sum() * math.nan}

    with pytest.raises(FloatingPointError, match=r"stageX: 20 consecutive non-finite losses or gradients at step 19"):
        stage.train(loader, step_fn, metrics)
    assert all(torch.equal(a, b) for a, b in zip(start, _snapshot(model)))


def test_non_finite_gradient_does_not_poison_the_weights(tmp_path, caplog):
    """A finite loss with a NaN gradient (d sqrt(u)/du at u = 0): clip_grad_norm_ returns a NaN
    norm, and the step is skipped like a non-finite loss (weights and Adam untouched, logged)."""
    stage, model, loader, metrics = _stage(tmp_path, steps=4)
    losses, before = [], []

    def step_fn(batch):
        before.append(_snapshot(model))
        loss = model(batch["image_tgt"].flatten(1)).pow(2).mean()
        if len(losses) == 1:
            loss = loss + torch.sqrt(model.weight.sum() * 0)  # value 0, gradient 0 * inf = NaN
        losses.append(float(loss.detach()))
        return {"loss": loss}

    with caplog.at_level(logging.WARNING, logger="training.loop"):
        stage.train(loader, step_fn, metrics)
    assert math.isfinite(losses[1]), "the second step's loss is finite (only its gradient is not)"
    assert all(torch.isfinite(p).all() for p in model.parameters()), f"NaN weights after a NaN gradient; losses {losses}"
    assert all(torch.equal(a, b) for a, b in zip(before[1], before[2])), "the skipped step changed the weights"
    assert not all(torch.equal(a, b) for a, b in zip(before[2], before[3])), "the next step trains again"
    assert all(int(s["step"]) == 3 for s in stage.optimizer.state_dict()["state"].values()), "Adam's step count"
    warned = [r.getMessage() for r in caplog.records if "non-finite" in r.getMessage()]
    assert warned == ["stageX step 1: non-finite gradient norm (nan); step skipped"], warned


# ----------------------------------------------------------------------------------------------
# unreadable frames


@pytest.fixture
def damaged_tiny(tmp_path_factory, tmp_path) -> Path:
    root = tmp_path / "tiny"
    shutil.copytree(tiny_dataset(tmp_path_factory.getbasetemp()), root)
    png = root / "seq_000" / "rgb" / "000004.png"
    png.write_bytes(png.read_bytes()[:300])
    return root


def test_unreadable_frame_in_a_loader_keeps_batches_full(damaged_tiny):
    import train
    from configs import load_config

    cfg = load_config(ROOT / "configs" / "tiny.yaml", [f"data.root={damaged_tiny}", *SHORT_RUN])
    ds = train.build_dataset(cfg, damaged_tiny, "train")
    rt = train.Runtime("cpu")
    batches = list(train.make_loader(cfg, ds, rt))
    assert all(b["image_tgt"].shape[0] == cfg.data.batch_size for b in batches)
    keys = [k for b in batches for k in b["key"]]
    assert not {"seq_000/000003", "seq_000/000004", "seq_000/000005"} & set(keys)
    assert ds.skipped == 3 and len(keys) == len(ds)


def test_train_py_trains_through_an_unreadable_frame(damaged_tiny, tmp_path):
    out = tmp_path / "run"
    # 4 steps of batch 2 touch each of the 8 training items once
    sets = [*SHORT_RUN, "stage3.steps=4", "stage3.ckpt_every=100"]
    proc = run_script(train_cmd(out, damaged_tiny, tmp_path / "cache", sets), timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    warnings = [ln for ln in proc.stderr.splitlines() if "skipping item" in ln]
    assert warnings and all("000004.png" in w and "truncated PNG" in w for w in warnings), warnings
    assert "(3 skipped so far)" in warnings[-1], warnings
    ck = torch.load(out / "stage3.pt", weights_only=True)
    assert ck["done"] and ck["step"] == 4
    assert all(torch.isfinite(t).all() for m in ck["models"].values() for t in m.values() if t.is_floating_point())


# ----------------------------------------------------------------------------------------------
# pictures during training


def test_training_pictures_leave_the_model_alone(tmp_path):
    import train
    from configs import load_config

    cfg = load_config(ROOT / "configs" / "tiny.yaml", SHORT_RUN)
    torch.manual_seed(0)
    depthnet, _ = train.build_depth_pose(cfg)
    depthnet.train()
    before = {k: v.clone() for k, v in depthnet.state_dict().items()}
    batch = {"image_tgt": torch.rand(2, 3, cfg.data.height, cfg.data.width)}
    train._vis_depth(tmp_path, depthnet, batch, 1)
    assert (tmp_path / "vis" / "stage3_000001.png").exists()
    changed = [k for k, v in depthnet.state_dict().items() if not torch.equal(v, before[k])]
    assert not changed, f"drawing a picture changed {changed[:4]}"
    assert all(m.training for m in depthnet.modules()), "the DepthNet is back in train mode"


def test_flow_pictures_leave_the_model_in_train_mode(tmp_path):
    import train
    from configs import load_config

    cfg = load_config(ROOT / "configs" / "tiny.yaml", SHORT_RUN)
    torch.manual_seed(0)
    sfnet = train.build_sfnet(cfg).train()
    before = {k: v.clone() for k, v in sfnet.state_dict().items()}
    B, S, H, W = 2, 2, cfg.data.height, cfg.data.width
    batch = {"image_tgt": torch.rand(B, 3, H, W), "images_src": torch.rand(B, S, 3, H, W),
             "seeds": torch.zeros(B, S, 2, H, W), "seed_mask": torch.zeros(B, S, 1, H, W), "key": ["a", "b"]}
    train._vis_flow(tmp_path, sfnet, batch, 3)
    assert (tmp_path / "vis" / "stage1_000003.png").exists()
    assert all(m.training for m in sfnet.modules())
    assert all(torch.equal(v, before[k]) for k, v in sfnet.state_dict().items())
