"""The configured dataset at training resolution, its cached sparse seeds, and batches on the device."""
from __future__ import annotations

import hashlib
import logging
import os
import shutil
import time
from pathlib import Path

import torch
from torch.utils.data import Dataset

from cli import UserError, blame_user
from configs import Config, ConfigError
from training.runtime import Runtime

log = logging.getLogger(__name__)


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
    if rt.is_main and out.exists() and not synthetic.holds(out, cfg.data.preset, cfg.data.generate_seed):
        # the cache of an older size of the preset (or an interrupted copy): the project's own folder
        log.warning("%s holds another version of the synthetic '%s' set; regenerating it", out, cfg.data.preset)
        shutil.rmtree(out)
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
    dataset without them (``supervision: flow_gt``, ``pose.source: gt`` or ``gt_rotation``)."""
    wants = [k for k, on in (("supervision: flow_gt", cfg.supervision == "flow_gt"),
                             ("pose.source: gt", cfg.pose.source == "gt"),
                             ("pose.source: gt_rotation", cfg.pose.source == "gt_rotation")) if on]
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
    # A generated set's meta.json names its version: a set regenerated in the same folder (a preset
    # resized) gets new keys, never the old set's seeds.
    meta = Path(root) / "meta.json"
    prefix = str(Path(root).resolve()) + (f"#{hashlib.sha1(meta.read_bytes()).hexdigest()[:12]}" if meta.is_file() else "")

    def one(i):
        item = dataset[i]
        flows, masks = [], []
        for s, off in enumerate(cfg.data.offsets):
            f, m, _ = cache.get(f"{prefix}/{item['key']}@{off:+d}", item["image_tgt"], item["images_src"][s])
            flows.append(f)
            masks.append(m)
        return item["key"], (torch.from_numpy(np.stack(flows)), torch.from_numpy(np.stack(masks)))

    def collect() -> dict:
        # OpenCV's matching runs outside the GIL: threads (data.num_workers of them) overlap pairs.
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


def to_device(batch: dict, device: torch.device) -> dict:
    return {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in batch.items()}

