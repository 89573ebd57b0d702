"""The training loop shared by stages 1 and 3: :class:`Stage` (its models, optimizer, checkpoint and
loop; resumable, skipping non-finite steps), the loader, and the batch order that makes a resumed
run see the batches an uninterrupted one would have."""
from __future__ import annotations

import json
import math
import logging
import os
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler

from cli import UserError
from configs import Config, ConfigError, to_dict
from training.checkpoint import (CheckpointError, atomic_save, atomic_write_text, load_checkpoint,
                                 remove_stale_temporaries)
from training.datasets import to_device
from training.run_folder import MetricsLog
from training.runtime import Runtime

log = logging.getLogger(__name__)
SYNC_LOG = os.environ.get("MOVINGINDOOR_SYNC_LOG") == "1"


def profile_window() -> tuple[int, int] | None:
    """``MOVINGINDOOR_PROFILE=START:STOP``: each stage profiles its optimizer steps START to STOP (torch.profiler,
    CPU and CUDA) and writes ``RUN/STAGE_profile.txt``: the wall time per step and the ops by self time."""
    v = os.environ.get("MOVINGINDOOR_PROFILE")
    if not v:
        return None
    try:
        start, stop = (int(x) for x in v.split(":"))
    except ValueError:
        start, stop = -1, -1
    if not 0 <= start < stop:
        raise UserError(f"MOVINGINDOOR_PROFILE must be START:STOP, optimizer steps with 0 <= START < STOP; got {v!r}")
    return start, stop


def infinite_batches(loader: DataLoader, start_step: int, seed: int):
    """Batches in an order that depends only on (seed, step), so a resumed run sees exactly the
    batches an uninterrupted one would have. ``loader`` comes from :func:`make_loader`."""
    n = len(loader)
    if n == 0:
        raise UserError(f"the training set has fewer items ({len(loader.dataset)}) than one batch "
                        f"({loader.batch_size} per process); lower data.batch_size or give more frames")
    epoch, offset = divmod(start_step, n)
    while True:
        loader.sampler.set_epoch(epoch)
        # Each epoch's iterator draws its workers' base seed from this generator: a function of
        # (seed, epoch) too, however the run got to this epoch.
        loader.generator.manual_seed(seed + epoch)
        for i, batch in enumerate(loader):
            if epoch == start_step // n and i < offset:
                continue
            yield batch
        epoch += 1


def make_loader(cfg: Config, dataset: Dataset, rt: Runtime, shuffle=True) -> DataLoader:
    """A DistributedSampler for every world size (1 included): global batch k holds the same items
    whether one process or N processes (each taking batch_size / N of it) train.

    The loader has its own generator: without one, every new iterator draws its workers' base seed
    from the global torch RNG, which a resumed run restores from its checkpoint (so an extra draw
    would shift every later random number).
    """
    if cfg.data.batch_size % rt.world_size:
        raise ConfigError(f"data.batch_size {cfg.data.batch_size} must be divisible by the {rt.world_size} processes")
    per_rank = cfg.data.batch_size // rt.world_size
    sampler = DistributedSampler(dataset, rt.world_size, rt.rank, shuffle=shuffle, seed=cfg.seed, drop_last=True)
    return DataLoader(dataset, per_rank, sampler=sampler, num_workers=cfg.data.num_workers, drop_last=True,
                      generator=torch.Generator().manual_seed(cfg.seed))


class Stage:
    """One training stage: its models, optimizer, checkpoint file and loop."""

    def __init__(self, name: str, models: dict, scfg, run: Path, cfg: Config, rt: Runtime,
                 warmup: dict[str, int] | None = None):
        """``warmup``: model name -> steps over which that model's learning rate rises linearly from
        lr / steps to lr (the others start at lr); those models get their own parameter groups."""
        self.name, self.models, self.scfg, self.run, self.cfg, self.rt = name, models, scfg, run, cfg, rt
        warmup = {k: int(v) for k, v in (warmup or {}).items() if v > 0}
        unknown = sorted(set(warmup) - set(models))
        if unknown:
            raise ValueError(f"warmup names {unknown}, which are not among the stage's models {sorted(models)}")
        # One group for the models without a warmup (one group in all without any: the checkpoints of
        # runs without a warmup keep their optimizer's layout), one for each warmed-up model.
        plain = [p for k, m in models.items() if k not in warmup for p in m.parameters()]
        groups = ([plain] if plain else []) + [list(models[k].parameters()) for k in warmup]
        self.optimizer = torch.optim.Adam([{"params": g} for g in groups], lr=scfg.lr, weight_decay=scfg.weight_decay)
        n = max(1, scfg.steps)

        def schedule(step: int) -> float:  # the lr factor after ``step`` optimizer steps
            if scfg.schedule == "cosine":
                return 0.5 * (1 + math.cos(math.pi * min(step, n) / n))
            return 0.5 if step >= int(scfg.steps * 0.75) else 1.0

        self._warmed = list(warmup)  # the last groups' models
        self._factors = ([schedule] if plain else []) + [
            (lambda step, w=w: schedule(step) * min(1.0, (step + 1) / w)) for w in warmup.values()]
        self.step = 0
        self.done = False
        self.set_lr()
        self.path = run / f"{name}.pt"
        # stage.ema > 0: a running average of every model's state (BatchNorm's statistics too), which
        # replaces the weights when the stage ends.
        self.ema = {k: {n: v.detach().clone() for n, v in unwrap(m).state_dict().items()}
                    for k, m in models.items()} if scfg.ema > 0 else None

    def set_lr(self) -> None:
        """Each parameter group's learning rate for the next step: a function of ``self.step`` alone
        (the schedule, then any warmup), so a resumed run continues the schedule exactly."""
        for g, f in zip(self.optimizer.param_groups, self._factors):
            g["lr"] = self.scfg.lr * f(self.step)

    @torch.no_grad()
    def _update_ema(self) -> None:
        """One step of the average, after optimizer step ``self.step`` (counted from 1). The decay
        ramps up as min(ema, (1 + step) / (10 + step)), so the first weights fade out in short stages.
        One fused update for the floating-point entries, one copy for the counters."""
        decay = min(self.scfg.ema, (1 + self.step) / (10 + self.step))
        pairs = [(self.ema[k][n], v) for k, m in self.models.items() for n, v in unwrap(m).state_dict().items()]
        floats = [(a, v) for a, v in pairs if a.is_floating_point()]
        counts = [(a, v) for a, v in pairs if not a.is_floating_point()]
        if floats:
            torch._foreach_lerp_([a for a, _ in floats], [v for _, v in floats], 1 - decay)
        if counts:
            torch._foreach_copy_([a for a, _ in counts], [v for _, v in counts])

    def state(self) -> dict:
        return {
            "models": {k: unwrap(m).state_dict() for k, m in self.models.items()},
            "optimizer": self.optimizer.state_dict(),
            "step": self.step,
            "done": self.done,
            "stage": self.name,
            "config": to_dict(self.cfg),
            "rng": torch.get_rng_state(),
            **({"ema": self.ema} if self.ema is not None and not self.done else {}),
        }

    def _log_param_sums(self) -> None:
        """Debug (``MOVINGINDOOR_SYNC_LOG=1``): per-rank parameter checksums after every step, to
        check that the ranks of a distributed run hold identical weights."""
        sums = [float(p.detach().double().sum()) for m in self.models.values() for p in m.parameters()]
        with open(self.run / f"param_sums.rank{self.rt.rank}.jsonl", "a") as f:
            f.write(json.dumps({"stage": self.name, "step": self.step, "sums": sums}) + "\n")

    def save(self) -> None:
        if self.rt.is_main:
            atomic_save(self.state(), self.path)
        self.rt.barrier()

    def try_resume(self) -> bool:
        """Load the stage's checkpoint if there is one (and clear temporaries of killed writes)."""
        if self.rt.is_main:
            remove_stale_temporaries(self.path)
        if not self.path.exists():
            return False
        ckpt = load_checkpoint(self.path, self.cfg)
        for k, m in self.models.items():
            unwrap(m).load_state_dict(ckpt["models"][k])
        self.step, self.done = int(ckpt["step"]), bool(ckpt["done"])
        if "optimizer" in ckpt:  # a finished stage never steps again: its weights alone may travel
            self.optimizer.load_state_dict(ckpt["optimizer"])
        elif not self.done:
            raise CheckpointError(f"checkpoint {self.path} holds no optimizer state, which only a finished stage may "
                                  f"omit, and {self.name} stopped at step {self.step} of {self.scfg.steps}; "
                                  "use an intact copy or start a new --out folder")
        self.set_lr()
        torch.set_rng_state(ckpt["rng"])
        if self.ema is not None and not self.done:
            if "ema" not in ckpt:
                raise UserError(f"{self.path}: {self.name}.ema is {self.scfg.ema} but the checkpoint holds no "
                                f"average (it was written with {self.name}.ema 0); resume with --set "
                                f"{self.name}.ema=0 or start a new --out folder")
            # On the models' device (the checkpoint loads to the CPU).
            self.ema = {k: {n: v.to(self.ema[k][n].device) for n, v in state.items()} for k, state in ckpt["ema"].items()}
        log.info("%s: resumed at step %d%s", self.name, self.step, " (done)" if self.done else "")
        return True

    def train(self, loader: DataLoader, step_fn, metrics: MetricsLog, vis_fn=None) -> None:
        from data.progress import progress

        if self.done:
            return
        for m in self.models.values():
            m.train()
        batches = infinite_batches(loader, self.step, self.cfg.seed)
        bar = progress(range(self.step, self.scfg.steps), desc=self.name, total=self.scfg.steps - self.step,
                       disable=not self.rt.is_main)
        t0, seen, nan_run = time.time(), 0, 0
        params = [p for m in self.models.values() for p in m.parameters()]

        def skip(what: str, value: torch.Tensor) -> None:
            # A NaN/Inf loss or gradient never reaches the weights (nor Adam's moments): skip the
            # step, and stop if it persists.
            nonlocal nan_run
            nan_run += 1
            log.warning("%s step %d: non-finite %s (%s); step skipped", self.name, self.step, what,
                        float(value.detach()))
            self.optimizer.zero_grad(set_to_none=True)
            if nan_run >= 20:
                raise FloatingPointError(
                    f"{self.name}: 20 consecutive non-finite losses or gradients at step {self.step}")
            self.step += 1
            self.set_lr()

        batch = None
        window, self._prof = profile_window(), None
        for _ in bar:
            self._profile(window)
            batch = to_device(next(batches), self.rt.device)
            out = step_fn(batch)
            loss = out["loss"]
            # Both checks are collectives under torchrun: every rank skips the same steps.
            if not self.rt.all_true(bool(torch.isfinite(loss))):
                skip("loss", loss)
                continue
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            # A finite loss can still have a NaN gradient (sqrt at 0, a 0/0 in a backward).
            norm = torch.nn.utils.clip_grad_norm_(params, self.scfg.grad_clip)
            if not self.rt.all_true(bool(torch.isfinite(norm))):
                skip("gradient norm", norm)
                continue
            nan_run = 0
            self.optimizer.step()
            self.step += 1
            self.set_lr()
            if self.ema is not None:
                self._update_ema()
            if SYNC_LOG:
                self._log_param_sums()
            seen += batch["image_tgt"].shape[0] * self.rt.world_size
            if self.step % self.scfg.log_every == 0 or self.step == self.scfg.steps:
                out = self.rt.mean(out)  # the global batch's losses under torchrun
                rate = seen / max(time.time() - t0, 1e-9)
                record = {"stage": self.name, "step": self.step, "examples_per_s": rate, "lr": self.optimizer.param_groups[0]["lr"]}
                groups = self.optimizer.param_groups[len(self.optimizer.param_groups) - len(self._warmed):]
                record.update({f"lr/{k}": g["lr"] for k, g in zip(self._warmed, groups)})
                record.update({f"train/{k}": float(v.detach()) for k, v in out.items()})
                metrics.write(record)
                bar.set_postfix(loss=f"{float(loss.detach()):.4f}", ex_s=f"{rate:.1f}")
            if vis_fn is not None and self.rt.is_main and self.step % self.scfg.vis_every == 0:
                vis_fn(batch, self.step)
            if self.step % self.scfg.ckpt_every == 0 and self.step < self.scfg.steps:
                self.save()
        self._profile(window, last=True)
        if self.ema is not None:  # the stage's result (and its checkpoint's models) is the average
            for k, m in self.models.items():
                unwrap(m).load_state_dict(self.ema[k])
            if vis_fn is not None and batch is not None and self.rt.is_main and self.step % self.scfg.vis_every == 0:
                vis_fn(batch, self.step)  # the last picture shows the average, not the last step's weights
        self.done = True
        self.save()

    def _profile(self, window, last: bool = False) -> None:
        """Start the profiler at the window's first step; stop it at its last (or the stage's, ``last``) and
        write the report. Its state, (profiler, first step, start time), is ``self._prof``."""
        if window is None or not self.rt.is_main:
            return
        cuda = self.rt.device.type == "cuda"
        if self._prof is None and not last and window[0] <= self.step < window[1]:
            acts = [torch.profiler.ProfilerActivity.CPU] + ([torch.profiler.ProfilerActivity.CUDA] if cuda else [])
            self._prof = (torch.profiler.profile(activities=acts), self.step, time.time())
            self._prof[0].__enter__()
        elif self._prof is not None and (last or self.step >= window[1]):
            prof, first, t0 = self._prof
            self._prof = None
            if cuda:
                torch.cuda.synchronize(self.rt.device)
            n, wall = self.step - first, time.time() - t0
            prof.__exit__(None, None, None)
            head = (f"{self.name}: optimizer steps {first}-{self.step} ({n}), {1000 * wall / max(n, 1):.1f} ms wall "
                    f"per step on {self.rt.device}, the profiler's own cost included\n\n")
            ops = prof.key_averages()
            table = ops.table(sort_by="self_cuda_time_total" if cuda else "self_cpu_time_total", row_limit=60)
            # Where a step is bound by launches and dispatch, not by the device: the ops called most often.
            calls = sum(e.count for e in ops if e.key.startswith("aten::")) / max(n, 1)
            counts = ops.table(sort_by="count", row_limit=30)
            path = self.path.with_name(f"{self.name}_profile.txt")
            atomic_write_text(path, head + table + f"\n\nBy calls ({calls:.0f} aten op calls per step, nested ones "
                              f"counted too):\n\n" + counts + "\n")
            log.info("%s: profile of steps %d-%d in %s", self.name, first, self.step, path)


def unwrap(m: torch.nn.Module) -> torch.nn.Module:
    """The model inside a DistributedDataParallel wrapper, or ``m`` itself."""
    return m.module if hasattr(m, "module") else m

