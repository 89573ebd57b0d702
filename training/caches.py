"""Stage 3's caches of what the frozen teacher gives each training sample: SF-Net's flows
(:class:`TeacherCache`) and, with ``pose.source: flow``, the pose they imply (:class:`FlowPoseCache`),
filled before the first step where they fit (:func:`prefill_teacher`)."""
from __future__ import annotations

import logging
import math
import os

import torch

from configs import Config
from training.networks import flow_pose_fit, teacher_flows, teacher_masks

log = logging.getLogger(__name__)


class TeacherCache:
    """SF-Net's flows of each training sample, kept after their first computation (SF-Net is frozen
    in stage 3 and the flow of a sample depends on its frames and seeds alone): from the second
    epoch on, a step runs no SF-Net. Per sample (S, 2, H, W) on the training device, and with
    ``loss.teacher_fb`` the forward-backward masks beside them. It holds at most ``room`` bytes (by
    default :func:`cache_room` of the device of the first flows it keeps); past that it warns once, and
    the samples it has no room for run SF-Net at every step."""

    def __init__(self, room: float | None = None):
        self.flows: dict[str, torch.Tensor] = {}
        self.valid: dict[str, torch.Tensor] = {}  # with loss.teacher_fb: the masks, (S, 1, H, W)
        self.room, self.held, self.full = room, 0, False

    @staticmethod
    def sample_bytes(flows: list[torch.Tensor], valid: list[torch.Tensor] | None) -> int:
        """The bytes one sample of the batch's ``flows`` and masks ``valid`` (per source) takes here."""
        return sum(t[0].nelement() * t.element_size() for t in [*flows, *(valid or [])])

    def room_on(self, device: torch.device) -> float:
        """The bytes it may hold: ``room``, or :func:`cache_room` of ``device`` (taken once)."""
        if self.room is None:
            self.room = cache_room(device)
        return self.room

    def __call__(self, cfg, ops, sfnet, batch: dict):
        keys = batch.get("key")
        if cfg.supervision == "flow_gt" or sfnet is None or keys is None or not all(k in self.flows for k in keys):
            flows, valid = teacher_flows(cfg, ops, sfnet, batch)
            if flows is not None and cfg.supervision != "flow_gt" and keys is not None:
                stacked = torch.stack(flows, 1)
                masks = torch.stack(valid, 1) if valid is not None and cfg.loss.teacher_fb else None
                size = self.sample_bytes(flows, valid if masks is not None else None)
                room = self.room_on(stacked.device)
                for b, k in enumerate(keys):
                    if k in self.flows:
                        continue
                    if self.held + size > room:
                        if not self.full:
                            log.warning("stage 3: the teacher cache is full at %d samples (%.1f GiB); the others "
                                        "run SF-Net at every step", len(self.flows), self.held / 2 ** 30)
                        self.full = True
                        break
                    self.flows[k] = stacked[b].clone()
                    if masks is not None:
                        self.valid[k] = masks[b].clone()
                    self.held += size
            return flows, valid
        stacked = torch.stack([self.flows[k] for k in keys])
        flows = list(stacked.unbind(1))
        valid = list(torch.stack([self.valid[k] for k in keys]).unbind(1)) if cfg.loss.teacher_fb else None
        return flows, teacher_masks(cfg, flows, valid)  # with teacher_fb the kept masks hold it already


class FlowPoseCache:
    """The poses the teacher flow implies (``pose.source: flow``: with ``pose.flow_length: parallax``
    whole, with ``depth`` the rotation and a unit translation, whose length is fitted at every step) of
    each training sample, mirrored or not (``batch["flipped"]``, set by
    models.augment.flip_batch): the flows of a sample are the same at every epoch, so its fit runs once
    per orientation instead of at every step. (S, 4, 4) per (key, flipped)."""

    def __init__(self):
        self.poses: dict[tuple[str, bool], torch.Tensor] = {}

    def __call__(self, batch: dict, flows: list[torch.Tensor], fit) -> list[torch.Tensor]:
        """``fit(flow, rows)``: the poses (n, 4, 4) of ``flow`` (n, 2, H, W), the batch's ``rows``."""
        keys = batch.get("key")
        if keys is None:
            every = torch.arange(flows[0].shape[0], device=flows[0].device)
            return [fit(f, every) for f in flows]
        flipped = batch.get("flipped")
        flipped = [False] * len(keys) if flipped is None else [bool(x) for x in flipped.tolist()]
        ids = list(zip(keys, flipped))
        missing = [b for b, i in enumerate(ids) if i not in self.poses]
        if missing:
            sel = torch.tensor(missing, device=flows[0].device)
            fitted = torch.stack([fit(f.index_select(0, sel), sel) for f in flows], 1)
            for j, b in enumerate(missing):
                self.poses[ids[b]] = fitted[j].clone()
        return list(torch.stack([self.poses[i] for i in ids]).unbind(1))


def cache_room(device: torch.device) -> float:
    """Bytes the stage-3 caches may fill at once on ``device``: half its free memory (CUDA), or half the
    machine's physical memory (CPU; unlimited where the platform does not say)."""
    if device.type == "cuda":
        return torch.cuda.mem_get_info(device)[0] / 2
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") / 2
    except (AttributeError, ValueError, OSError):
        return math.inf


def prefill_teacher(cfg: Config, ops, sfnet, dataset, device, teacher: TeacherCache, flow_poses: FlowPoseCache,
                    batch_size: int = 32) -> int:
    """Fill ``teacher`` with SF-Net's flows of every sample of ``dataset`` and ``flow_poses`` with the pose
    they imply, in each orientation that stage 3 draws (mirrored too with ``augment.flip``), in batches of
    ``batch_size``, before stage 3's first step. Filled as the steps come, the cache would still fit one
    or two samples in most batches after five epochs (a sample is first drawn late), each fit of one or
    two launching as many kernels as a batch's; a resumed run would fit them all again. The global RNG is left as
    it was, so the steps draw what they drew without it. Where the flows of all samples would take more
    than the teacher cache's room, it warns and leaves the caches to fill as the steps come. Returns the
    number of samples filled (0 then)."""
    from torch.utils.data import DataLoader

    from models.augment import flip_batch
    from training.datasets import to_device

    n = 0
    with torch.random.fork_rng(devices=[]):  # flip_batch draws from the host RNG even at p 0 and 1
        for batch in DataLoader(dataset, batch_size, shuffle=False, num_workers=cfg.data.num_workers):
            if batch.get("key") is None:
                return 0
            batch = to_device(batch, device)
            flows, valid = teacher(cfg, ops, sfnet, batch)
            if n == 0:
                need = len(dataset) * teacher.sample_bytes(flows, valid if cfg.loss.teacher_fb else None)
                room = teacher.room_on(flows[0].device)
                if need > room:
                    log.warning("stage 3: the teacher's flows of all %d samples would take %.1f GiB, more than the "
                                "%.1f GiB its cache has room for; they are cached as the steps come",
                                len(dataset), need / 2 ** 30, room / 2 ** 30)
                    return 0
            for p in ((0.0, 1.0) if cfg.augment.flip else (0.0,)):
                b, f, _ = flip_batch(batch, flows, None, p)
                flow_poses(b, f, flow_pose_fit(cfg, b["K"]))
            n += len(batch["key"])
    return n
