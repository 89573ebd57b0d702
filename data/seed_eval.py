"""How good the seeds are: accuracy and density against ground-truth flow, overall and per region.

:func:`evaluate_seeds` scores any ``(image_tgt, image_src, flow_gt, valid_gt)`` pairs;
:func:`evaluate_synthetic` and :func:`evaluate_tum` feed it a synthetic set and a TUM sequence, and
:func:`texture_regions` splits the pixels into textured and textureless ones.
"""
from __future__ import annotations

import dataclasses
import time
from typing import Iterable

import cv2
import numpy as np

from data.feature_matching import as_numpy, image_size, match_seeds, to_gray_u8
from data.progress import progress
from data.seed_settings import REASON_OK, SeedSettings


def texture_regions(image, window: int = 7, threshold: float = 0.02) -> dict[str, np.ndarray]:
    """Textured / textureless pixels by the local standard deviation of the grey image.

    textured(p) = std of grey / 255 over the ``window`` x ``window`` box around p > ``threshold``
    (0.02, about 2.5 times the synthetic set's sensor noise of 2/255).

    Returns:
        {"textured": (H, W) bool, "textureless": its complement}.
    """
    g = to_gray_u8(image).astype(np.float64) / 255.0
    m = cv2.blur(g, (window, window))
    sd = np.sqrt(np.maximum(cv2.blur(g * g, (window, window)) - m * m, 0.0))
    tex = sd > threshold
    return {"textured": tex, "textureless": ~tex}


def evaluate_seeds(pairs: Iterable, settings: SeedSettings | None = None, total: int | None = None) -> dict:
    """Accuracy and density of seeds against ground-truth flow.

    Args:
        pairs: ``(image_tgt, image_src, flow_gt, valid_gt)`` or
            ``(image_tgt, image_src, flow_gt, valid_gt, regions)`` tuples; flow_gt (2, H, W) and
            valid_gt (1, H, W) at the seed resolution, ``regions`` a dict name -> (H, W) bool mask
            (e.g. {"textured": ..., "textureless": ...}). When flow_gt is smaller than the images
            the images are matched at their own size and the seeds made at flow_gt's (see
            ``out_size`` of :func:`match_seeds`); :func:`data.flow_gt.dataset_flow_pairs` makes
            such tuples from a dataset with depth and poses.
        settings: seed settings.

    Returns:
        {"pairs", "seconds", "pairs_per_s", "too_few", "all": stats, <region>: stats}, with stats
        {"seeds", "pixels", "density_per_1000px", "within_1px", "within_2px", "median_epe"} over seeds
        at pixels with valid ground truth (fractions are nan when there are no seeds).
    """
    s = settings or SeedSettings()
    acc: dict[str, list] = {}
    n, few, t0 = 0, 0, time.perf_counter()
    for item in progress(pairs, total=total, desc="evaluate seeds"):
        img_t, img_s, flow_gt, valid_gt = (as_numpy(x) for x in item[:4])
        regions = {"all": None, **(item[4] if len(item) > 4 else {})}
        size_gt = tuple(np.shape(flow_gt)[-2:])
        out_size = None if size_gt == image_size(img_t) else size_gt
        flow, mask, info = match_seeds(img_t, img_s, settings=s, out_size=out_size, return_info=True)
        few += info.reason != REASON_OK
        n += 1
        valid = np.asarray(valid_gt).reshape(flow.shape[1:]) > 0.5
        err = np.linalg.norm(flow - np.asarray(flow_gt, np.float32).reshape(flow.shape), axis=0)
        seeded = (mask[0] > 0.5) & valid
        for name, region in regions.items():
            r = valid if region is None else valid & (as_numpy(region).reshape(valid.shape) > 0.5)
            a = acc.setdefault(name, [0, []])
            a[0] += int(r.sum())
            a[1].append(err[seeded & r])
    dt = time.perf_counter() - t0
    out = {"pairs": n, "seconds": dt, "pairs_per_s": n / dt if dt > 0 else float("inf"), "too_few": few,
           "settings": dataclasses.asdict(s)}
    for name, (pixels, errs) in acc.items():
        e = np.concatenate(errs) if errs else np.zeros(0)
        out[name] = {
            "seeds": int(e.size),
            "pixels": pixels,
            "density_per_1000px": 1000.0 * e.size / max(pixels, 1),
            "within_1px": float((e < 1).mean()) if e.size else float("nan"),
            "within_2px": float((e < 2).mean()) if e.size else float("nan"),
            "median_epe": float(np.median(e)) if e.size else float("nan"),
        }
    return out

def evaluate_synthetic(root, settings: SeedSettings | None = None, offset: int = 1) -> dict:
    """:func:`evaluate_seeds` on a synthetic set (``data.synthetic``), split into textured and
    textureless pixels (:func:`texture_regions`)."""
    from data.flow_gt import synthetic_flow_pairs

    pairs = ((it["image_tgt"], it["image_src"], it["flow"], it["valid"], texture_regions(it["image_tgt"]))
             for it in synthetic_flow_pairs(root, offset))
    return evaluate_seeds(pairs, settings)


def evaluate_tum(root, settings: SeedSettings | None = None, offset: int = 1, size=None,
                 out_size: tuple[int, int] | None = (192, 256), step: int = 1) -> dict:
    """:func:`evaluate_seeds` on a TUM RGB-D sequence (``data.tum``), the truth being the rigid flow
    of the ground-truth depth and pose (good to 1-2 px at 640x480: the mocap pose and the images
    disagree by 0.1-0.8 degrees between frames).

    Args:
        root: a TUM sequence folder.
        offset: source frame = target + offset.
        size: resolution the images are loaded (and matched) at; None for 480x640.
        out_size: resolution of the seeds and the truth; None for ``size``.
        step: use every ``step``-th pair.
    """
    from data.flow_gt import dataset_flow_pairs
    from data.tum import TUMDataset

    ds = TUMDataset(root, size=size, offsets=(offset,))
    return evaluate_seeds(dataset_flow_pairs(ds, out_size=out_size, step=step), settings,
                          total=len(range(0, len(ds), step)))
