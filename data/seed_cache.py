"""The seed cache: seeds computed once per pair and setting, stored on disk (:class:`SeedCache`)."""
from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import tempfile
import time
from pathlib import Path
from typing import Iterable, Sequence

import cv2
import numpy as np
import torch

from data.feature_matching import as_numpy, image_size, match_seeds
from data.progress import progress
from data.seed_settings import CACHE_FORMAT, REASON_OK, SeedSettings

log = logging.getLogger(__name__)


class SeedCache:
    """Seeds computed once per pair and setting, stored on disk as compact ``.npz`` files.

    Layout: ``root/<settings digest>/settings.json`` and one file per (pair key, input size,
    output size) under it. The digest covers every :class:`SeedSettings` field, the resolved
    detector, OpenCV's version and the cache format, and each file also records its settings and
    sizes and is checked on load, so a change of detector, resolution or any setting never returns
    stale seeds. Files are written to a temporary name and renamed (safe with DataLoader workers).

    The pair key must identify the images (e.g. "scene/000120-000130"); the cache does not look at
    their content.
    """

    def __init__(self, root: str | os.PathLike, settings: SeedSettings | None = None,
                 out_size: tuple[int, int] | None = None):
        self.settings = settings or SeedSettings()
        self.out_size = tuple(out_size) if out_size is not None else None
        self.dir = Path(root) / self.settings.digest()
        self.dir.mkdir(parents=True, exist_ok=True)
        meta = self.dir / "settings.json"
        if not meta.exists():
            _atomic_write_text(meta, json.dumps(self._meta(), indent=1, sort_keys=True))
        self.hits = 0
        self.misses = 0

    def _meta(self) -> dict:
        return {**dataclasses.asdict(self.settings), "resolved_detector": self.settings.resolved_detector,
                "opencv": cv2.__version__, "format": CACHE_FORMAT}

    def path(self, key, size_in: tuple[int, int]) -> Path:
        """The file of one pair at one input size."""
        size_out = self.out_size or tuple(size_in)
        ident = json.dumps([str(key), list(size_in), list(size_out)])
        return self.dir / f"{hashlib.sha1(ident.encode()).hexdigest()[:24]}.npz"

    def get(self, key, image_tgt, image_src) -> tuple[np.ndarray, np.ndarray, dict]:
        """Seeds of one pair: flow (2, H, W), mask (1, H, W) float32 numpy, and the stage counts."""
        size_in = image_size(image_tgt)
        size_out = self.out_size or size_in
        p = self.path(key, size_in)
        if p.exists():
            try:
                with np.load(p, allow_pickle=False) as z:
                    meta = json.loads(str(z["meta"]))
                    if meta["key"] == str(key) and meta["size_in"] == list(size_in) and meta["size_out"] == list(size_out) \
                            and meta["settings"] == self._meta():
                        self.hits += 1
                        return self._dense(z["yx"], z["flow"], size_out) + (meta["counts"],)
                log.warning("seed cache: %s does not match its key or settings; recomputing", p)
            except (OSError, ValueError, KeyError) as e:
                log.warning("seed cache: unreadable %s (%s); recomputing", p, e)
        self.misses += 1
        flow, mask, info = match_seeds(
            np.asarray(as_numpy(image_tgt)), np.asarray(as_numpy(image_src)), settings=self.settings,
            out_size=self.out_size, return_info=True)
        yy, xx = np.nonzero(mask[0])
        meta = {"key": str(key), "size_in": list(size_in), "size_out": list(size_out), "settings": self._meta(),
                "counts": info.counts()}
        _atomic_save_npz(p, yx=np.stack([yy, xx], 1).astype(np.int32), flow=flow[:, yy, xx].T.copy(),
                         meta=np.array(json.dumps(meta)))
        return flow, mask, info.counts()

    @staticmethod
    def _dense(yx: np.ndarray, f: np.ndarray, size) -> tuple[np.ndarray, np.ndarray]:
        H, W = size
        flow = np.zeros((2, H, W), np.float32)
        mask = np.zeros((1, H, W), np.float32)
        flow[:, yx[:, 0], yx[:, 1]] = f.T
        mask[0, yx[:, 0], yx[:, 1]] = 1.0
        return flow, mask

    def get_batch(self, keys: Sequence, images_tgt, images_src) -> tuple[torch.Tensor, torch.Tensor]:
        """Seeds of a batch.

        Args:
            keys: B pair keys.
            images_tgt, images_src: (B, 3, H, W) float in [0, 1] (torch or numpy) or sequences of images.

        Returns:
            flow (B, 2, H, W) and mask (B, 1, H, W) float32 torch tensors on the images' device (CPU
            for numpy input), at ``out_size`` when set.
        """
        if len(keys) != len(images_tgt) or len(keys) != len(images_src):
            raise ValueError(f"keys, images_tgt, images_src must have one length, "
                             f"got {len(keys)}, {len(images_tgt)}, {len(images_src)}")
        out = [self.get(k, a, b)[:2] for k, a, b in zip(keys, images_tgt, images_src)]
        device = images_tgt.device if isinstance(images_tgt, torch.Tensor) else "cpu"
        flow = torch.from_numpy(np.stack([o[0] for o in out])).to(device)
        mask = torch.from_numpy(np.stack([o[1] for o in out])).to(device)
        return flow, mask

    def precompute(self, pairs: Iterable, total: int | None = None) -> dict:
        """Fill the cache from ``(key, image_tgt, image_src)`` triples, with a progress bar.

        Returns:
            {"pairs", "computed", "cached", "seconds", "pairs_per_s", "too_few"} (``too_few``: pairs
            whose seed map is empty).
        """
        t0 = time.perf_counter()
        h0, m0, n, few = self.hits, self.misses, 0, 0
        for key, a, b in progress(pairs, total=total, desc="seeds"):
            few += self.get(key, a, b)[2]["reason"] != REASON_OK
            n += 1
        dt = time.perf_counter() - t0
        stats = {"pairs": n, "computed": self.misses - m0, "cached": self.hits - h0, "seconds": dt,
                 "pairs_per_s": n / dt if dt > 0 else float("inf"), "too_few": few}
        log.info("seeds: %d pairs (%d computed, %d cached) in %.1f s, %.1f pairs/s, %d with too few matches",
                 n, stats["computed"], stats["cached"], dt, stats["pairs_per_s"], few)
        return stats


def _atomic_write_text(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def _atomic_save_npz(path: Path, **arrays) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp.npz")
    with os.fdopen(fd, "wb") as f:
        np.savez(f, **arrays)
    os.replace(tmp, path)
