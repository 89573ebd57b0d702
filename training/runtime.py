"""The device and process group of this process: one process, or one rank under ``torchrun``."""
from __future__ import annotations

import os

import torch
import torch.distributed as dist

from configs import ConfigError


class Runtime:
    """Device and process-group facts of this process (single process or one rank of torchrun)."""

    def __init__(self, device: str, single: bool = False):
        env = {} if single else os.environ
        self.world_size = int(env.get("WORLD_SIZE", "1"))
        self.rank = int(env.get("RANK", "0"))
        self.local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        self.distributed = self.world_size > 1
        if device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        if device == "cuda":
            device = f"cuda:{self.local_rank}"
        try:
            self.device = torch.device(device)
        except RuntimeError:  # torch: "Expected one of cpu, cuda, ... device type at start of device string"
            raise ConfigError(f"device: {device!r} is not a device; use auto, cpu, cuda or cuda:N") from None
        if self.device.type == "cuda":
            # torch's own error for a missing GPU comes from deep inside set_device and names no cause.
            if not torch.cuda.is_available():
                raise ConfigError(f"device: {device!r} asked for, but CUDA is not available on this machine "
                                  f"(torch {torch.__version__}); use device=cpu or device=auto")
            if self.device.index >= torch.cuda.device_count():
                raise ConfigError(f"device: {device!r} asked for, but this machine has "
                                  f"{torch.cuda.device_count()} CUDA device(s)")
            torch.cuda.set_device(self.device)
        if self.distributed and not dist.is_initialized():
            dist.init_process_group("nccl" if self.device.type == "cuda" else "gloo")

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.distributed:
            dist.barrier()

    def all_true(self, flag: bool) -> bool:
        """``flag`` on every rank (a collective: every rank must call it at the same point)."""
        if not self.distributed:
            return flag
        t = torch.tensor([1.0 if flag else 0.0], device=self.device)
        dist.all_reduce(t, op=dist.ReduceOp.MIN)
        return bool(t.item() > 0)

    def mean(self, values: dict) -> dict:
        """Average scalar tensors over the ranks (a collective)."""
        if not self.distributed:
            return values
        keys = sorted(values)
        t = torch.stack([values[k].detach().float().reshape(()) for k in keys]).to(self.device)
        dist.all_reduce(t)
        return {k: v / self.world_size for k, v in zip(keys, t)}

    def wrap(self, model: torch.nn.Module) -> torch.nn.Module:
        if not self.distributed:
            return model
        ids = [self.device.index] if self.device.type == "cuda" else None
        return torch.nn.parallel.DistributedDataParallel(model, device_ids=ids)
