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
import contextlib
import json
import logging
import os
import re
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch
import torch.distributed as dist
import yaml
from torch.utils.data import DataLoader, Dataset, DistributedSampler

import kernels
from cli import ArgumentParser, UserError, blame_user, entry_point
from configs import Config, ConfigError, load_config, load_run_config, saved_config, to_dict
from models.augment import color_jitter, flip_batch
from models.losses import depth_pose_loss, depth_variation, pose_distance, sfnet_loss

log = logging.getLogger("train")
ROOT = Path(__file__).resolve().parent
SYNC_LOG = os.environ.get("MOVINGINDOOR_SYNC_LOG") == "1"


# ----------------------------------------------------------------------------------------------
# run folder, checkpoints, runtime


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


def _tmp_path(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp{os.getpid()}")


def atomic_write(path: Path, write) -> None:
    """``write(f)`` into a temporary file beside ``path`` (``.<name>.tmp<pid>``), fsync, then rename
    it over ``path``: a reader (or a resume after a kill) sees the old file or the new one, never
    part of one."""
    path = Path(path)
    tmp = _tmp_path(path)
    with open(tmp, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def atomic_save(obj, path: Path) -> None:
    """torch.save through :func:`atomic_write`."""
    atomic_write(path, lambda f: torch.save(obj, f))


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write(path, lambda f: f.write(text.encode()))


def remove_stale_temporaries(path: Path) -> None:
    """Delete what killed :func:`atomic_write` calls for ``path`` left behind: files named
    ``.<name>.tmp<pid>`` beside it, nothing else (a checkpoint's temporary is as large as it)."""
    path = Path(path)
    pattern = re.compile(re.escape(f".{path.name}.tmp") + r"\d+")
    if not path.parent.is_dir():
        return
    for p in path.parent.iterdir():
        if pattern.fullmatch(p.name):
            log.info("removing %s, left by a write that was killed", p)
            p.unlink(missing_ok=True)


class CheckpointError(UserError, RuntimeError):
    """A checkpoint file that is missing, damaged, foreign, or made for other models."""


def load_checkpoint(path: Path, cfg: Config | None = None) -> dict:
    """Load a checkpoint safely (``weights_only=True``); check that its models were built with the
    same architecture settings as ``cfg`` (only the models it holds are compared, so an SF-Net
    checkpoint can be shared by runs that differ in PoseNet or supervision).

    Raises:
        CheckpointError: naming the file and what is wrong with it (torch's own message is left
            out: for a file with code in it, it advises an unsafe load).
    """
    import pickle

    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"checkpoint {path} does not exist") from None
    except OSError as e:
        raise CheckpointError(f"checkpoint {path} cannot be read ({e.strerror})") from None
    except pickle.UnpicklingError:
        raise CheckpointError(f"checkpoint {path} cannot be read safely: it holds objects other than tensors and "
                              "plain containers, so it was not written by train.py") from None
    except Exception as e:  # torch's reader on a truncated or damaged file: RuntimeError, EOFError, KeyError...
        raise CheckpointError(f"checkpoint {path} cannot be read: it is truncated or not a torch file "
                              f"({type(e).__name__}); use an intact copy or train again") from e
    if not isinstance(ckpt, dict) or "models" not in ckpt or "step" not in ckpt:
        raise CheckpointError(f"checkpoint {path} is not a movingindoor checkpoint (no 'models'/'step'); "
                              "give a stage1.pt or stage3.pt written by train.py")
    if cfg is not None and "config" in ckpt:
        models = tuple(ckpt["models"])
        # The checkpoint's config read as a saved one: keys added since it was written take the
        # values its models were built with.
        theirs = _arch_signature(to_dict(saved_config(ckpt["config"])), models)
        mine = _arch_signature(to_dict(cfg), models)
        if mine != theirs:
            diff = {k: (theirs.get(k), mine.get(k)) for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k)}
            raise CheckpointError(f"checkpoint {path} was made with another model config: {diff} (checkpoint, now); "
                                  "use the config it was trained with")
    return ckpt


def _arch_signature(cfgd: dict, models=("sfnet", "depth", "pose")) -> dict:
    """The config entries that change the parameter shapes of the named models, or what they compute
    from those parameters (DepthNet's logit centring, F-PoseNet's flow scale)."""
    sig = {}
    if "sfnet" in models:
        sig["sfnet"] = dict(cfgd.get("sfnet", {}), propagation=cfgd.get("supervision") != "flow_noprop")
    if "depth" in models:
        keys = ("num_layers", "encoder_width", "decoder_channels", "center_logits", "coords", "scales", "prior", "norm")
        sig["depth"] = {k: cfgd.get("depth", {}).get(k) for k in keys}
    if "pose" in models:
        sig["pose"] = cfgd.get("pose")
    return sig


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


# ----------------------------------------------------------------------------------------------
# data


def default_cache_dir(cfg: Config) -> Path:
    return Path(cfg.data.cache_dir or os.environ.get("MOVINGINDOOR_CACHE", Path.home() / ".cache" / "movingindoor"))


def dataset_root(cfg: Config, rt: Runtime) -> Path:
    """The dataset folder; for ``synthetic`` without a root, generate the preset once (rank 0)."""
    if cfg.data.root:
        return Path(cfg.data.root)
    if cfg.data.dataset != "synthetic":
        raise ConfigError(f"data.root must name the {cfg.data.dataset} dataset folder")
    from data import synthetic

    out = default_cache_dir(cfg) / "synthetic" / f"{cfg.data.preset}_seed{cfg.data.generate_seed}"
    if rt.is_main and not (out / "meta.json").exists():
        device = cfg.data.device
        if device == "auto":
            device = "cuda" if rt.device.type == "cuda" else "cpu"
        log.info("generating the synthetic '%s' set into %s", cfg.data.preset, out)
        synthetic.generate(cfg.data.preset, cfg.data.generate_seed, out, device=device, progress=True)
    rt.barrier()
    return out


def build_dataset(cfg: Config, root: Path, split: str, keep=None) -> Dataset:
    """The configured dataset at training resolution, its ``split`` part: the synthetic set's sequences
    from its splits.txt, the first / last frames of each real sequence (``data.val_fraction``,
    ``data.val_gap``), all of nyu_labeled (a test set); see :func:`data.registry.dataset_kwargs`."""
    from data.registry import build_dataset as build
    from data.registry import dataset_kwargs

    with blame_user(FileNotFoundError, ValueError):  # the loaders' checks of the user's folder
        return build(cfg.data.dataset, root, size=(cfg.data.height, cfg.data.width), offsets=tuple(cfg.data.offsets),
                     keep=keep, **dataset_kwargs(cfg.data, split))


def check_ground_truth(cfg: Config, dataset: Dataset) -> None:
    """Refuse, before any training, a diagnostic that needs ground-truth depth and poses on a
    dataset without them (``supervision: flow_gt``, ``pose.source: gt``)."""
    wants = [k for k, on in (("supervision: flow_gt", cfg.supervision == "flow_gt"),
                             ("pose.source: gt", cfg.pose.source == "gt")) if on]
    lacks = [k for k in ("depth", "poses") if not getattr(dataset, f"has_{k}", False)]
    if wants and lacks:
        raise UserError(f"{wants[0]} needs a dataset with ground-truth depth and poses; {cfg.data.dataset} at "
                        f"{cfg.data.root or 'the generated set'} has no {' and no '.join(lacks)}: choose another "
                        "supervision or dataset")


class WithSeeds(Dataset):
    """Adds the cached sparse seeds of each (target, source) pair to a dataset's items."""

    def __init__(self, base: Dataset, seeds: dict | None):
        self.base, self.seeds = base, seeds

    def __len__(self):
        return len(self.base)

    def __getitem__(self, i):
        item = dict(self.base[i])
        if self.seeds is not None:
            item["seeds"], item["seed_mask"] = self.seeds[item["key"]]
        return item


def compute_seeds(cfg: Config, dataset: Dataset, root: Path, rt: Runtime) -> dict:
    """Sparse seeds (S, 2, H, W) and masks (S, 1, H, W) for every item of ``dataset``, by key.

    Seeds go through the on-disk cache (keyed by the dataset folder, the pair and every seed
    setting), so a run computes them once; rank 0 fills the cache and the other ranks then read it.
    """
    import dataclasses

    import numpy as np

    from data.progress import progress
    from data.seeds import SeedCache, SeedSettings

    settings = SeedSettings(**dataclasses.asdict(cfg.seeds))
    cache = SeedCache(default_cache_dir(cfg) / "seeds", settings)

    def one(i):
        item = dataset[i]
        flows, masks = [], []
        for s, off in enumerate(cfg.data.offsets):
            f, m, _ = cache.get(f"{Path(root).resolve()}/{item['key']}@{off:+d}", item["image_tgt"], item["images_src"][s])
            flows.append(f)
            masks.append(m)
        return item["key"], (torch.from_numpy(np.stack(flows)), torch.from_numpy(np.stack(masks)))

    def collect() -> dict:
        # OpenCV's matching releases the GIL: threads (data.num_workers of them) overlap pairs.
        from concurrent.futures import ThreadPoolExecutor

        t0 = time.time()
        with ThreadPoolExecutor(max(1, cfg.data.num_workers)) as pool:
            out = dict(progress(pool.map(one, range(len(dataset))), desc="seeds", total=len(dataset),
                                disable=not rt.is_main))
        n = len(dataset) * len(cfg.data.offsets)
        log.info("seeds: %d pairs (%d computed, %d cached) in %.1f s", n, cache.misses, cache.hits, time.time() - t0)
        return out

    out = collect() if rt.is_main else None
    rt.barrier()
    return out if out is not None else collect()  # other ranks: every pair is now a cache hit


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


def to_device(batch: dict, device: torch.device) -> dict:
    return {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in batch.items()}


# ----------------------------------------------------------------------------------------------
# models


def build_sfnet(cfg: Config):
    from models.sfnet import SFNet

    return SFNet(
        base_channels=cfg.sfnet.base_channels,
        propagation=cfg.supervision != "flow_noprop",
        cspn_steps=cfg.sfnet.cspn_steps,
        seed_fill=cfg.sfnet.seed_fill,
        ops=cfg.ops,
    )


def build_depth_pose(cfg: Config):
    from models.depthnet import DepthNet
    from models.posenet import PoseNet

    depth = DepthNet(
        num_layers=cfg.depth.num_layers,
        min_depth=cfg.depth.min_depth,
        max_depth=cfg.depth.max_depth,
        normalize=cfg.depth.normalize,
        pretrained_path=cfg.depth.pretrained_path or None,
        encoder_width=cfg.depth.encoder_width,
        decoder_channels=cfg.depth.decoder_channels,
        center_logits=cfg.depth.center_logits,
        coords=cfg.depth.coords,
        scales=cfg.depth.scales,
        prior=tuple(cfg.depth.prior) or None,
        norm=cfg.depth.norm,
    )
    pose = PoseNet(input=cfg.pose.input, base_channels=cfg.pose.base_channels, flow_scale=cfg.pose.flow_scale)
    return depth, pose


def _stack_sources(batch: dict, name: str) -> torch.Tensor | None:
    """(B, S, ...) -> (S*B, ...), source-major."""
    if name not in batch:
        return None
    x = batch[name]
    return x.transpose(0, 1).reshape(-1, *x.shape[2:])


def sfnet_flows(sfnet, batch: dict) -> list[torch.Tensor]:
    """SF-Net's flow_tgt_src for each source of the batch, from one forward over all sources
    (one forward per step also keeps DistributedDataParallel's reducer simple)."""
    S = batch["images_src"].shape[1]
    tgt = batch["image_tgt"].repeat(S, 1, 1, 1)
    flow = sfnet(tgt, _stack_sources(batch, "images_src"), _stack_sources(batch, "seeds"),
                 _stack_sources(batch, "seed_mask"))["flow"]
    return list(flow.chunk(S))


def teacher_flows(cfg, ops, sfnet, batch: dict) -> tuple[list[torch.Tensor] | None, list[torch.Tensor] | None]:
    """The flow_tgt_src per source that supervises stage 3 and feeds F-PoseNet, and where it is
    defined: SF-Net's (no gradient; defined everywhere, masks None), or with ``supervision: flow_gt``
    (a diagnostic) the rigid flow of the ground-truth depth and pose, defined where the depth is
    (> 0; a hole would backproject to the camera centre), zero elsewhere. (None, None) when there
    is neither."""
    if cfg.supervision == "flow_gt":
        missing = [k for k in ("depth_tgt", "T_src_tgt") if k not in batch]
        if missing:
            raise ValueError(f"supervision: flow_gt needs a dataset with ground-truth depth and poses; the "
                             f"batch has no {', '.join(missing)}")
        valid = (batch["depth_tgt"] > 0).to(batch["depth_tgt"].dtype)
        S = batch["images_src"].shape[1]
        flows = [ops.rigid_flow(batch["depth_tgt"], batch["K"], batch["T_src_tgt"][:, s])[0].detach() * valid
                 for s in range(S)]
        return flows, [valid] * S
    if sfnet is None:
        return None, None
    with torch.no_grad():
        return [f.detach() for f in sfnet_flows(sfnet, batch)], None


class TeacherCache:
    """SF-Net's flows of each training sample, kept after their first computation (SF-Net is frozen
    in stage 3 and the flow of a sample depends on its frames and seeds alone): from the second
    epoch on, a step runs no SF-Net. Per sample (S, 2, H, W) on the training device."""

    def __init__(self):
        self.flows: dict[str, torch.Tensor] = {}

    def __call__(self, cfg, ops, sfnet, batch: dict):
        keys = batch.get("key")
        if cfg.supervision == "flow_gt" or sfnet is None or keys is None or not all(k in self.flows for k in keys):
            flows, valid = teacher_flows(cfg, ops, sfnet, batch)
            if flows is not None and cfg.supervision != "flow_gt" and keys is not None:
                stacked = torch.stack(flows, 1)
                for b, k in enumerate(keys):
                    self.flows[k] = stacked[b].clone()
            return flows, valid
        stacked = torch.stack([self.flows[k] for k in keys])
        return list(stacked.unbind(1)), None


def source_poses(posenet, batch: dict, flows: list[torch.Tensor] | None) -> list[torch.Tensor]:
    """PoseNet's T_src_tgt (B, 4, 4) for each source, from one forward over all sources."""
    S = batch["images_src"].shape[1]
    tgt = batch["image_tgt"].repeat(S, 1, 1, 1)
    flow = torch.cat(flows) if flows is not None else None
    return list(posenet(tgt, _stack_sources(batch, "images_src"), flow)["T_src_tgt"].chunk(S))


def true_poses(batch: dict, normalize: str) -> list[torch.Tensor]:
    """The ground-truth T_src_tgt per source with its translation in the units of DepthNet's
    normalised depth (a diagnostic, ``pose.source: gt``): a depth proportional to the truth z is
    normalised to z * mean(1/z) (``mean_disp``) or z / mean(z) (``mean``), so the translation is
    scaled by the same factor, taken over the pixels with depth, and the rigid flow is the true one."""
    for k in ("depth_tgt", "T_src_tgt"):
        if k not in batch:
            raise ValueError(f"pose.source: gt needs a dataset with ground-truth depth and poses; the batch has no {k}")
    depth = batch["depth_tgt"]
    valid = (depth > 0).to(depth.dtype)
    n = valid.sum(dim=(1, 2, 3)).clamp(min=1)
    if normalize == "mean_disp":
        scale = (valid / depth.clamp(min=1e-6)).sum(dim=(1, 2, 3)) / n
    elif normalize == "mean":
        scale = n / (depth * valid).sum(dim=(1, 2, 3)).clamp(min=1e-6)
    else:
        scale = torch.ones_like(n)
    out = []
    for s in range(batch["T_src_tgt"].shape[1]):
        T = batch["T_src_tgt"][:, s].clone()
        T[:, :3, 3] = T[:, :3, 3] * scale[:, None]
        out.append(T)
    return out


def stage3_poses(cfg, posenet, batch: dict, flows: list[torch.Tensor] | None,
                 depth: torch.Tensor | None = None) -> tuple[list[torch.Tensor], list[torch.Tensor] | None]:
    """The T_src_tgt per source that stage 3 trains with, and PoseNet's own where they differ:
    PoseNet's pose; the truth (``pose.source: gt``, a diagnostic); or with ``pose.refine`` > 0
    PoseNet's pose refined by Gauss-Newton to fit the teacher flow given ``depth``
    (models/pose_solver.py; a constant for the losses; PoseNet then learns it by distillation).
    Returns (poses, PoseNet's poses or None)."""
    if cfg.pose.source == "gt":
        return true_poses(batch, cfg.depth.normalize), None
    poses = source_poses(posenet, batch, flows)
    if cfg.pose.refine <= 0:
        return poses, None
    if flows is None or depth is None:
        raise ValueError("pose.refine needs a teacher flow and the depth (a flow-supervised run)")
    from models.pose_solver import solve_pose

    refined = [solve_pose(depth.detach(), f, batch["K"], T.detach(), iters=cfg.pose.refine) for f, T in zip(flows, poses)]
    return refined, poses


def full_res_depths(out: dict, size) -> list[torch.Tensor]:
    return [
        d if tuple(d.shape[-2:]) == tuple(size) else torch.nn.functional.interpolate(d, size, mode="bilinear", align_corners=False)
        for d in out["depth"]
    ]


# ----------------------------------------------------------------------------------------------
# the training loop shared by stages 1 and 3


class Stage:
    """One training stage: its models, optimizer, checkpoint file and loop."""

    def __init__(self, name: str, models: dict, scfg, run: Path, cfg: Config, rt: Runtime):
        self.name, self.models, self.scfg, self.run, self.cfg, self.rt = name, models, scfg, run, cfg, rt
        params = [p for m in models.values() for p in m.parameters()]
        self.optimizer = torch.optim.Adam(params, lr=scfg.lr, weight_decay=scfg.weight_decay)
        if scfg.schedule == "cosine":
            self.sched = torch.optim.lr_scheduler.CosineAnnealingLR(self.optimizer, max(1, scfg.steps))
        else:
            self.sched = torch.optim.lr_scheduler.MultiStepLR(self.optimizer, [int(scfg.steps * 0.75)], 0.5)
        self.step = 0
        self.done = False
        self.path = run / f"{name}.pt"

    def state(self) -> dict:
        return {
            "models": {k: _unwrap(m).state_dict() for k, m in self.models.items()},
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.sched.state_dict(),
            "step": self.step,
            "done": self.done,
            "stage": self.name,
            "config": to_dict(self.cfg),
            "rng": torch.get_rng_state(),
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
            _unwrap(m).load_state_dict(ckpt["models"][k])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.sched.load_state_dict(ckpt["scheduler"])
        self.step, self.done = int(ckpt["step"]), bool(ckpt["done"])
        torch.set_rng_state(ckpt["rng"])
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

        for _ in bar:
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
            self.sched.step()
            self.step += 1
            if SYNC_LOG:
                self._log_param_sums()
            seen += batch["image_tgt"].shape[0] * self.rt.world_size
            if self.step % self.scfg.log_every == 0 or self.step == self.scfg.steps:
                out = self.rt.mean(out)  # the global batch's losses under torchrun
                rate = seen / max(time.time() - t0, 1e-9)
                record = {"stage": self.name, "step": self.step, "examples_per_s": rate, "lr": self.sched.get_last_lr()[0]}
                record.update({f"train/{k}": float(v.detach()) for k, v in out.items()})
                metrics.write(record)
                bar.set_postfix(loss=f"{float(loss.detach()):.4f}", ex_s=f"{rate:.1f}")
            if vis_fn is not None and self.rt.is_main and self.step % self.scfg.vis_every == 0:
                vis_fn(batch, self.step)
            if self.step % self.scfg.ckpt_every == 0 and self.step < self.scfg.steps:
                self.save()
        self.done = True
        self.save()


def _unwrap(m: torch.nn.Module) -> torch.nn.Module:
    return m.module if hasattr(m, "module") else m


# ----------------------------------------------------------------------------------------------
# the three stages


def stage1_sfnet(cfg, rt, run, train_set, metrics):
    ops = kernels.ops(cfg.ops)
    # The initialisation depends on the seed and the stage only, not on what drew before.
    torch.manual_seed(cfg.seed + 1)
    sfnet = rt.wrap(build_sfnet(cfg).to(rt.device))
    stage = Stage("stage1", {"sfnet": sfnet}, cfg.stage1, run, cfg, rt)
    stage.try_resume()

    def step(batch):
        src = [batch["images_src"][:, s] for s in range(batch["images_src"].shape[1])]
        return sfnet_loss(ops, batch["image_tgt"], src, sfnet_flows(sfnet, batch), cfg.loss.ssim_alpha, cfg.loss.sf_smooth)

    stage.train(make_loader(cfg, train_set, rt), step, metrics, vis_fn=lambda b, s: _vis_flow(run, sfnet, b, s))
    sfnet = _unwrap(sfnet).eval()
    for p in sfnet.parameters():
        p.requires_grad_(False)
    return sfnet


def _homography_tests(cfg, rt, train_set, sfnet) -> dict[str, tuple[bool, list[float]]]:
    """The paper's test on each sample's pairs: a RANSAC homography on SF-Net's flow (data/rotation.py);
    a sample is a pure rotation when any of its pairs is. Returns {key: (decision, outlier ratios)}."""
    from data.progress import progress
    from data.rotation import is_pure_rotation

    out = {}
    loader = DataLoader(train_set, batch_size=cfg.data.batch_size, shuffle=False,
                        generator=torch.Generator().manual_seed(cfg.seed))  # keep the global RNG
    with torch.no_grad():
        for batch in progress(loader, desc="filter"):
            batch = to_device(batch, rt.device)
            flows = sfnet_flows(sfnet, batch)
            for b, key in enumerate(batch["key"]):
                K = batch["K"][b].double().cpu().numpy() if cfg.filter.use_intrinsics else None
                r = [is_pure_rotation(f[b].float().cpu().numpy(), cfg.filter.threshold, K=K,
                                      rotation_tol=cfg.filter.rotation_tol) for f in flows]
                out[key] = (any(x[0] for x in r), [float(x[1]) for x in r])
    return out


def _parallax_tests(cfg, train_set) -> dict[str, tuple[bool, float]]:
    """The parallax test on each sample (data/rotation.py): refined matches between its two outermost
    frames, the median residual of the best rotation. Returns {key: (decision, parallax px)}; a sample
    with too few matches is kept (no decision)."""
    import dataclasses
    import math
    from concurrent.futures import ThreadPoolExecutor

    from data.progress import progress
    from data.rotation import parallax_px
    from data.seeds import SeedSettings, match_points

    settings = SeedSettings(**dataclasses.asdict(cfg.seeds))
    offsets = (0, *cfg.data.offsets)
    lo, hi = offsets.index(min(offsets)), offsets.index(max(offsets))

    def one(i):
        item = train_set[i]
        frames = [item["image_tgt"], *item["images_src"]]
        info = match_points(frames[lo], frames[hi], settings)
        v = parallax_px(info.pts_tgt, info.pts_src, item["K"].double().numpy())
        return item["key"], (bool(v < cfg.filter.parallax_px), v if math.isfinite(v) else None)

    # OpenCV's matching releases the GIL: threads overlap samples.
    with ThreadPoolExecutor(max(2, cfg.data.num_workers)) as pool:
        return dict(progress(pool.map(one, range(len(train_set))), desc="filter", total=len(train_set)))


def stage2_filter(cfg, rt, run, train_set, sfnet) -> list[str] | None:
    """Drop training samples that are pure rotations (``filter.method``: the parallax of refined
    matches, or the paper's RANSAC homography on SF-Net's flow). Writes ``filter.json``."""
    path = run / "filter.json"
    if not cfg.filter.enabled:
        return None
    if path.exists():
        return json.loads(path.read_text())["kept"]
    if rt.is_main:
        if cfg.filter.method == "homography":
            tests = _homography_tests(cfg, rt, train_set, sfnet)
        else:
            tests = _parallax_tests(cfg, train_set)
        kept = [k for k, (rotation, _) in tests.items() if not rotation]
        total = len(tests)
        fallback = not kept
        if fallback:
            # Every sample looks like a pure rotation: an untrained or collapsed SF-Net (near-zero flow)
            # or a data set without translation. Training on nothing helps no one: keep all, loudly.
            log.error("filter: every one of %d samples looks like a pure rotation; keeping all of them "
                      "(is SF-Net trained? does the data have translation?)", total)
            kept = list(tests)
        record = {
            "method": cfg.filter.method,
            "threshold": cfg.filter.threshold if cfg.filter.method == "homography" else cfg.filter.parallax_px,
            "total": total,
            "kept_count": len(kept),
            "dropped_fraction": 0.0 if fallback else 1 - len(kept) / max(total, 1),
            "fallback_kept_all": fallback,
            "kept": kept,
            ("outlier_ratios" if cfg.filter.method == "homography" else "parallax_px"): {k: v for k, (_, v) in tests.items()},
        }
        atomic_write_text(path, json.dumps(record, indent=1))
        log.info("filter (%s): dropped %.1f%% of %d samples as pure rotations", cfg.filter.method,
                 100 * record["dropped_fraction"], total)
    rt.barrier()
    return json.loads(path.read_text())["kept"]


def stage3_depth_pose(cfg, rt, run, train_set, sfnet, metrics):
    ops = kernels.ops(cfg.ops)
    torch.manual_seed(cfg.seed + 3)  # as in stage 1: whether stage 1 and the filter ran or resumed
    depthnet, posenet = build_depth_pose(cfg)
    depthnet, posenet = rt.wrap(depthnet.to(rt.device)), rt.wrap(posenet.to(rt.device))
    stage = Stage("stage3", {"depth": depthnet, "pose": posenet}, cfg.stage3, run, cfg, rt)
    stage.try_resume()
    use_flow = cfg.supervision != "photometric"
    teacher = TeacherCache() if cfg.stage3.cache_teacher else (lambda *a: teacher_flows(*a))

    def step(batch):
        flows, valid = teacher(cfg, ops, sfnet, batch)
        if cfg.augment.flip:
            batch, flows, valid = flip_batch(batch, flows, valid)
        tgt = batch["image_tgt"]
        src = [batch["images_src"][:, s] for s in range(batch["images_src"].shape[1])]
        out = depthnet(color_jitter(tgt, cfg.augment.color))
        depths = full_res_depths(out, tgt.shape[-2:])
        poses, net_poses = stage3_poses(cfg, posenet, batch, flows, depths[0])
        losses = depth_pose_loss(ops, tgt, src, depths, poses, batch["K"], flows if use_flow else None, cfg.loss,
                                 valid if use_flow else None)
        if net_poses is not None:  # PoseNet learns the refined pose
            distill = sum(pose_distance(a, b) for a, b in zip(net_poses, poses)) / len(poses)
            losses["loss"] = losses["loss"] + cfg.loss.pose_distill * distill
            losses["pose_distill"] = distill.detach()
        losses["depth_cv"] = depth_variation(depths[0].detach())
        # The shares of sigmoid disparities at the far end (< 0.01) and at the near end (> 0.99), where
        # their gradient vanishes: a depth that collapses there cannot come back (RESULTS.md section 0).
        disp = out["disp"][0].detach()
        losses["disp_low"] = (disp < 0.01).float().mean()
        losses["disp_high"] = (disp > 0.99).float().mean()
        return losses

    stage.train(make_loader(cfg, train_set, rt), step, metrics, vis_fn=lambda b, s: _vis_depth(run, depthnet, b, s))
    return _unwrap(depthnet).eval(), _unwrap(posenet).eval()


@contextlib.contextmanager
def _picture_mode(model: torch.nn.Module):
    """``model`` unwrapped, in eval mode and without autograd, then back in its previous mode: a
    picture must not update BatchNorm's running statistics (nor need more than one image for them)."""
    model = _unwrap(model)
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            yield model
    finally:
        model.train(was_training)


def _vis_flow(run: Path, sfnet, batch, step):
    from data.visualize import flow_to_rgb, save_grid

    with _picture_mode(sfnet) as net:
        one = {k: v[:1] for k, v in batch.items() if k in ("image_tgt", "images_src", "seeds", "seed_mask")}
        flow = sfnet_flows(net, one)[0][0].float().cpu().numpy()
    img = batch["image_tgt"][0].float().cpu().permute(1, 2, 0).numpy()
    (run / "vis").mkdir(exist_ok=True)
    save_grid([[img, flow_to_rgb(flow)]], run / "vis" / f"stage1_{step:06d}.png")


def _vis_depth(run: Path, depthnet, batch, step):
    from data.visualize import depth_to_rgb, save_grid

    with _picture_mode(depthnet) as net:
        d = net(batch["image_tgt"][:1])["depth"][0][0, 0].float().cpu().numpy()
    img = batch["image_tgt"][0].float().cpu().permute(1, 2, 0).numpy()
    row = [img, depth_to_rgb(d)]
    if "depth_tgt" in batch:
        row.append(depth_to_rgb(batch["depth_tgt"][0, 0].float().cpu().numpy()))
    (run / "vis").mkdir(exist_ok=True)
    save_grid([row], run / "vis" / f"stage3_{step:06d}.png")


# ----------------------------------------------------------------------------------------------


def parse_args(argv=None):
    p = ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", required=True, action="append",
                   help="YAML config (configs/*.yaml); repeat to merge, later files override earlier ones")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config value")
    p.add_argument("--no-eval", action="store_true", help="skip the evaluation after training")
    return p.parse_args(argv)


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
            if _arch_signature(to_dict(old)) != _arch_signature(to_dict(cfg)):  # every model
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
    if kept is not None:
        train_seeded = WithSeeds(build_dataset(cfg, root, "train", keep=set(kept)), seeds)
    stage3_depth_pose(cfg, rt, run, train_seeded, sfnet, metrics)

    if rt.is_main and not args.no_eval:
        import eval as evaluate

        result = evaluate.evaluate_run(run)
        print(evaluate.markdown_table(result))
    if rt.distributed:
        dist.destroy_process_group()
    return 0


if __name__ == "__main__":
    sys.exit(main())
