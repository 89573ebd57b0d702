"""Stage 2: drop the training samples that are pure rotations, by the parallax of refined matches or
by the paper's RANSAC homography on SF-Net's flow; the decisions go to ``filter.json``."""
from __future__ import annotations

import dataclasses
import json
import logging

import torch
from torch.utils.data import DataLoader

from training.checkpoint import atomic_write_text
from training.datasets import to_device
from training.networks import sfnet_flows

log = logging.getLogger(__name__)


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


def _parallax_tests(cfg, train_set) -> dict[str, tuple[bool, list[float | None]]]:
    """The parallax test on each sample (data/rotation.py): refined matches between a pair of its frames,
    the median residual of the best rotation. ``filter.pairs`` widest tests its two outermost frames;
    sources tests each target-source pair, and the sample is a rotation when every pair with a
    decision is. Returns {key: (decision, parallax px per tested pair)}; a sample without a decision
    (too few matches in every pair) is kept."""
    import dataclasses
    import math
    from concurrent.futures import ThreadPoolExecutor

    from data.progress import progress
    from data.rotation import parallax_px
    from data.seeds import SeedSettings, match_points

    settings = SeedSettings(**dataclasses.asdict(cfg.seeds))
    offsets = (0, *cfg.data.offsets)
    if cfg.filter.pairs == "widest":
        pairs = [(offsets.index(min(offsets)), offsets.index(max(offsets)))]
    else:
        pairs = [(0, s) for s in range(1, len(offsets))]

    def one(i):
        item = train_set[i]
        frames = [item["image_tgt"], *item["images_src"]]
        K = item["K"].double().numpy()
        values = []
        for a, b in pairs:
            info = match_points(frames[a], frames[b], settings)
            values.append(parallax_px(info.pts_tgt, info.pts_src, K))
        decided = [v for v in values if math.isfinite(v)]
        rotation = bool(decided) and max(decided) < cfg.filter.parallax_px
        return item["key"], (rotation, [v if math.isfinite(v) else None for v in values])

    # OpenCV's matching runs outside the GIL: threads overlap samples.
    with ThreadPoolExecutor(max(2, cfg.data.num_workers)) as pool:
        return dict(progress(pool.map(one, range(len(train_set))), desc="filter", total=len(train_set)))


def filter_settings(cfg) -> dict:
    """What a run's filter decisions depend on besides its data and SF-Net: the test and its
    thresholds, and for the parallax test the pairs, the frame offsets and the matcher's settings."""
    f = cfg.filter
    if f.method == "homography":
        return {"method": f.method, "threshold": f.threshold, "use_intrinsics": f.use_intrinsics,
                "rotation_tol": f.rotation_tol}
    return {"method": f.method, "parallax_px": f.parallax_px, "pairs": f.pairs, "offsets": list(cfg.data.offsets),
            "seeds": dataclasses.asdict(cfg.seeds)}


def stage2_filter(cfg, rt, run, train_set, sfnet) -> list[str] | None:
    """Drop training samples that are pure rotations (``filter.method``: the parallax of refined
    matches, or the paper's RANSAC homography on SF-Net's flow). Writes ``filter.json``; one already
    there is used when it was written for the same :func:`filter_settings`, else it is recomputed (a
    run folder prefilled or resumed with another filter's settings)."""
    path = run / "filter.json"
    if not cfg.filter.enabled:
        return None
    settings = json.loads(json.dumps(filter_settings(cfg)))  # as it reads back (tuples as lists)
    if path.exists():
        record = json.loads(path.read_text())
        if record.get("settings") == settings:
            return record["kept"]
        if rt.is_main:
            log.warning("filter: %s was written for other settings (%s, now %s); recomputing it", path,
                        record.get("settings", "not recorded"), settings)
    rt.barrier()  # every rank has read the old file before the main rank replaces it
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
            "settings": settings,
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

