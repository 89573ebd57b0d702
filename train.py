"""Train Moving Indoor: stage 1 SF-Net -> stage 2 pure-rotation filter -> stage 3 DepthNet + PoseNet.

    python train.py --config configs/quick.yaml --out runs/quick [--resume] [--set key=value ...]

The run folder receives the resolved config (``config.yaml``), ``meta.json`` (git commit, package
versions, device), one checkpoint per stage (``stage1.pt``, ``stage3.pt``: models, optimizer, step,
config, RNG state; written to a temporary file and renamed), the filter's decisions
(``filter.json``), ``metrics.jsonl`` (one line per logged step) and PNG pictures under ``vis/``.
``--resume`` continues a killed run from its last complete checkpoint; finished stages are skipped.
Runs under ``torchrun`` with DistributedDataParallel (one process per GPU, gloo on the CPU).
"""
from __future__ import annotations

import argparse
import logging
import os
import sys

import torch
import torch.distributed as dist

from cli import ArgumentParser, entry_point
from configs import load_config
from evaluation.evaluate import evaluate_run
from evaluation.metrics import markdown_table
from training.datasets import WithSeeds, build_dataset, check_ground_truth, compute_seeds, dataset_root
from training.rotation_filter import stage2_filter
from training.run_folder import MetricsLog, prepare_run, setup_logging
from training.runtime import Runtime
from training.stages import stage1_sfnet, stage3_depth_pose

# Re-exported by name: tests, bench/ and scripts/ use these as ``train.X`` (``train.kernels.ops``
# too). Each lives in training/, whose __init__ says which module holds what; patch them there.
import kernels
from training.checkpoint import (CheckpointError, atomic_save, atomic_write, atomic_write_text, load_checkpoint,
                                 remove_stale_temporaries)
from training.datasets import default_cache_dir, to_device
from training.loop import Stage, infinite_batches, make_loader
from training.caches import TeacherCache
from training.networks import (build_depth_pose, build_sfnet, full_res_depths, sfnet_flows, source_poses, stage3_poses,
                               teacher_flows, true_poses)
from training.run_folder import run_meta
from training.stages import vis_depth as _vis_depth
from training.stages import vis_flow as _vis_flow

log = logging.getLogger("train")


def parse_args(argv=None):
    p = ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", required=True, action="append",
                   help="YAML config (configs/*.yaml); repeat to merge, later files override earlier ones")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config value")
    p.add_argument("--no-eval", action="store_true", help="skip the evaluation after training")
    return p.parse_args(argv)


@entry_point
def main(argv=None) -> int:
    args = parse_args(argv)
    setup_logging(int(os.environ.get("RANK", "0")))
    cfg = load_config(args.config, args.set)
    rt = Runtime(cfg.device)
    torch.manual_seed(cfg.seed + rt.rank)
    if cfg.deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)
    # The dataset first: a folder the loaders refuse must not leave a run folder behind.
    root = dataset_root(cfg, rt)
    train_set = build_dataset(cfg, root, "train")
    check_ground_truth(cfg, train_set)
    run = prepare_run(args, cfg, rt)
    metrics = MetricsLog(run / "metrics.jsonl", rt.is_main)
    log.info("run %s: %s, ops=%s, supervision=%s, pose=%s, filter=%s, device=%s x%d", run, cfg.name, cfg.ops,
             cfg.supervision, cfg.pose.input, cfg.filter.enabled, rt.device, rt.world_size)
    seeds = compute_seeds(cfg, train_set, root, rt) if cfg.needs_sfnet and cfg.supervision != "flow_noprop" else None
    train_seeded = WithSeeds(train_set, seeds)

    sfnet = stage1_sfnet(cfg, rt, run, train_seeded, metrics) if cfg.needs_sfnet else None
    kept = stage2_filter(cfg, rt, run, train_seeded, sfnet) if sfnet is not None or cfg.filter.method == "parallax" else None
    rotations = None  # the dropped samples, which teach PoseNet alone (loss.pure_rotation_pose)
    if kept is not None:
        if cfg.loss.pure_rotation_pose > 0:
            dropped = set(train_set.keys) - set(kept)
            rotations = WithSeeds(build_dataset(cfg, root, "train", keep=dropped), seeds) if dropped else None
        train_seeded = WithSeeds(build_dataset(cfg, root, "train", keep=set(kept)), seeds)
    stage3_depth_pose(cfg, rt, run, train_seeded, sfnet, metrics, rotations)

    if rt.is_main and not args.no_eval:
        result = evaluate_run(run)
        print(markdown_table(result))
    if rt.distributed:
        dist.destroy_process_group()
    return 0


if __name__ == "__main__":
    sys.exit(main())
