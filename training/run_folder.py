"""The run folder: its resolved ``config.yaml`` and ``meta.json`` (git commit, package versions,
device), ``metrics.jsonl``, and the logging set-up of a training process."""
from __future__ import annotations

import json
import logging
import subprocess
import sys
from pathlib import Path

import torch
import yaml

from cli import UserError
from configs import Config, load_run_config, to_dict
from training.checkpoint import arch_signature, atomic_write_text, remove_stale_temporaries
from training.runtime import Runtime

ROOT = Path(__file__).resolve().parent.parent  # the repository: run_meta's git commit


def run_meta(rt: Runtime) -> dict:
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, timeout=10
        ).stdout.strip()
        dirty = bool(
            subprocess.run(["git", "status", "--porcelain"], cwd=ROOT, capture_output=True, text=True, timeout=10).stdout.strip()
        )
    except (OSError, subprocess.SubprocessError):
        commit, dirty = "unknown", False
    import cv2
    import numpy
    import warp

    return {
        "git_commit": commit,
        "git_dirty": dirty,
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "warp": warp.__version__,
        "numpy": numpy.__version__,
        "opencv": cv2.__version__,
        "device": str(rt.device),
        "device_name": torch.cuda.get_device_name(rt.device) if rt.device.type == "cuda" else "cpu",
        "world_size": rt.world_size,
        "argv": sys.argv,
    }


class MetricsLog:
    def __init__(self, path: Path, enabled: bool):
        self.path, self.enabled = path, enabled

    def write(self, record: dict) -> None:
        if self.enabled:
            with open(self.path, "a") as f:
                f.write(json.dumps(record) + "\n")


def setup_logging(rank: int = 0) -> None:
    logging.basicConfig(
        level=logging.INFO if rank == 0 else logging.WARNING,
        format="%(asctime)s %(name)s %(levelname)s: %(message)s",
        datefmt="%H:%M:%S",
    )


def prepare_run(args, cfg: Config, rt: Runtime) -> Path:
    run = Path(args.out)
    resolved = yaml.safe_dump(to_dict(cfg), sort_keys=False)
    if rt.is_main:
        if (run / "config.yaml").exists() and not args.resume:
            raise UserError(f"run folder {run} already holds a run; pass --resume to continue it or pick another --out")
        if args.resume and not (run / "config.yaml").exists():
            raise UserError(f"--resume: {run} holds no run to resume (no config.yaml); leave out --resume to start one")
        if args.resume:
            old = load_run_config(run)
            if arch_signature(to_dict(old)) != arch_signature(to_dict(cfg)):  # every model
                raise UserError(f"--resume with a config whose models differ from the run in {run}; "
                                "give the run's config (its config.yaml) or pick another --out")
        try:
            run.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise UserError(f"--out {run} cannot be made a folder ({e.strerror}); pick another --out") from None
        for name in ("config.yaml", "meta.json"):
            remove_stale_temporaries(run / name)
        # Atomic: a kill while rewriting them on --resume must not leave a truncated config.yaml.
        atomic_write_text(run / "config.yaml", resolved)
        atomic_write_text(run / "meta.json", json.dumps(run_meta(rt), indent=1))
    rt.barrier()
    return run

