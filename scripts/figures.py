"""Figures of trained runs (issue 7): depth and flow on validation frames, and the training losses.

    PYTHONPATH=. python scripts/figures.py --baseline RUN_A --ours RUN_B [--noprop RUN_C] \\
        [--runs RUN ...] --out DIR [--frames 4] [--device auto] [--zoom 0]

Writes three PNGs into ``DIR``:

``depth_compare.png``
    one row per frame: RGB | ground-truth depth | baseline depth | our depth. Each prediction is
    multiplied by median(gt) / median(pred) over the valid ground truth (the evaluation's median
    scaling), and the three depth tiles of a row share one colour range (the ground truth's 2nd to
    98th percentile); the labels give each prediction's AbsRel after scaling.
``flow_compare.png``
    one row per frame: RGB | seeds (each seed a 3x3 square on the darkened image) | flow without
    propagation (``--noprop``'s SF-Net; the column is left out without ``--noprop``) | flow with
    propagation (``--ours``' SF-Net) | ground-truth flow (invalid pixels black). One flow colour
    scale per row: white is zero, full colour is the largest 99th-percentile magnitude of the tiles,
    written on the ground-truth tile; the labels give each SF-Net's end-point error.
``losses.png``
    one panel per run (``--baseline``, ``--ours``, ``--noprop``, then ``--runs``): ``train/loss`` of
    stage 1 and stage 3 against the step (log y axis when every loss is positive).

The frames are spread evenly over the validation split of ``--ours``' dataset, built from its
``config.yaml``; the flow is that of the target to its first source frame (``data.offsets[0]``).
Every run must be trained at the resolution of ``--ours``. Tiles are enlarged ``--zoom`` times
(0: the smallest factor that makes a tile at least 256 pixels wide) so that the labels are legible.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from pathlib import Path

import numpy as np
import torch

import eval as evaluate
import train as T
from configs import load_run_config
from data.visualize import depth_to_rgb, draw_seeds, flow_to_rgb, label, plot_curves, save_grid, to_rgb8, zoom

log = logging.getLogger("figures")


def load_run(run: Path, device: torch.device) -> dict:
    """The config and the trained models of a run folder (``sfnet`` is None without ``stage1.pt``)."""
    if not (run / "config.yaml").exists() or not (run / "stage3.pt").exists():
        raise SystemExit(f"error: {run} is not a trained run folder (needs config.yaml and stage3.pt)")
    cfg = load_run_config(run)
    depthnet, _, sfnet = evaluate._load_models(cfg, run, device)
    return {"run": run, "cfg": cfg, "depth": depthnet, "sfnet": sfnet}


def frame_indices(n_items: int, n: int) -> list[int]:
    """``n`` indices spread evenly over ``range(n_items)``, first and last included (fewer if short)."""
    return sorted(set(np.linspace(0, n_items - 1, min(n, n_items)).round().astype(int).tolist()))


def _batch(item: dict, device: torch.device, seeds: bool = True) -> dict:
    """One item as a batch of one on ``device``; without ``seeds`` the seed entries are dropped."""
    drop = () if seeds else ("seeds", "seed_mask")
    return T.to_device({k: (v.unsqueeze(0) if torch.is_tensor(v) else [v]) for k, v in item.items() if k not in drop},
                       device)


def _p99(flow: np.ndarray, mask: np.ndarray | None = None) -> float:
    """99th percentile of |flow| (2, H, W) over ``mask`` (H, W) (all pixels if None); 0 if empty."""
    mag = np.hypot(flow[0], flow[1])
    mag = mag[(mask != 0) if mask is not None else np.ones(mag.shape, bool)]
    mag = mag[np.isfinite(mag)]
    return float(np.percentile(mag, 99)) if mag.size else 0.0


@torch.no_grad()
def depth_row(item: dict, runs: dict, eval_cfg, z: int) -> list[np.ndarray]:
    """RGB | ground truth | baseline | ours, median-scaled, one colour range (see the module docstring)."""
    device = next(runs["ours"]["depth"].parameters()).device
    batch = _batch(item, device)
    tgt = batch["image_tgt"]
    gt = item["depth_tgt"][0].numpy()
    ok = np.isfinite(gt) & (gt > 0)
    vmin, vmax = (np.percentile(gt[ok], [2, 98]) if ok.any() else (None, None))
    row = [label(zoom(tgt[0].cpu(), z), f"RGB {item['key']}"),
           label(zoom(depth_to_rgb(gt, vmin, vmax), z), "GT depth")]
    for role in ("baseline", "ours"):
        pred = T.full_res_depths(runs[role]["depth"](tgt), tgt.shape[-2:])[0][0, 0].double().cpu().numpy()
        m = evaluate.depth_metrics(pred, gt, eval_cfg.min_depth, eval_cfg.max_depth, eval_cfg.crop, median_scaling=True)
        scale = m["scale"] if math.isfinite(m["scale"]) else 1.0
        row.append(label(zoom(depth_to_rgb(pred * scale, vmin, vmax), z), f"{role} AbsRel {m['abs_rel']:.3f}"))
    return row


@torch.no_grad()
def flow_row(item: dict, runs: dict, z: int) -> list[np.ndarray]:
    """RGB | seeds | [no propagation] | propagation | ground truth, one colour scale (module docstring)."""
    device = next(runs["ours"]["depth"].parameters()).device
    H, W = item["image_tgt"].shape[-2:]
    seeds, seed_mask = item["seeds"][0].numpy(), item["seed_mask"][0, 0].numpy()
    gt, valid = None, None
    if {"depth_tgt", "depths_src", "T_src_tgt"} <= set(item):
        gt, valid = evaluate.gt_flow_pair(item["depth_tgt"][0], item["depths_src"][0, 0], item["K"],
                                          item["T_src_tgt"][0])
    preds = {}
    for role, name in (("noprop", "no prop"), ("ours", "prop")):
        if role in runs:
            sfnet = runs[role]["sfnet"]
            preds[name] = T.sfnet_flows(sfnet, _batch(item, device, seeds=sfnet.propagation))[0][0].double().cpu()
    scale = max([_p99(seeds, seed_mask)] + [_p99(f.numpy()) for f in preds.values()] +
                ([_p99(gt[0].numpy(), valid[0, 0].numpy())] if gt is not None else []))
    scale = scale if scale > 0 else 1.0
    dark = (to_rgb8(item["image_tgt"]).mean(-1) * 0.35).astype(np.uint8)
    row = [label(zoom(item["image_tgt"], z), f"RGB {item['key']}"),
           label(zoom(draw_seeds(seeds, seed_mask, scale, radius=1, background=dark), z),
                 f"seeds ({int(seed_mask.sum())})")]
    for name, f in preds.items():
        text = f"{name} EPE {evaluate.flow_epe(f[None], gt, valid):.2f}" if gt is not None else name
        row.append(label(zoom(flow_to_rgb(f.numpy(), max_magnitude=scale), z), text))
    if gt is not None:
        row.append(label(zoom(flow_to_rgb(gt[0].numpy(), valid[0, 0].numpy(), max_magnitude=scale), z),
                         f"GT, full={scale:.2f}px"))
    else:
        row.append(label(np.zeros((H * z, W * z, 3), np.uint8), "no ground truth"))
    return row


def loss_curves(run: Path) -> dict:
    """{stage: (steps, train/loss)} of a run's ``metrics.jsonl`` (empty when it has none)."""
    path = run / "metrics.jsonl"
    if not path.exists():
        log.warning("%s has no metrics.jsonl; its loss panel stays empty", run)
        return {}
    curves: dict[str, tuple[list, list]] = {}
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        r = json.loads(line)
        if "train/loss" in r:
            steps, losses = curves.setdefault(r["stage"], ([], []))
            steps.append(r["step"])
            losses.append(r["train/loss"])
    return dict(sorted(curves.items()))


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--baseline", required=True, type=Path, help="run folder of the baseline (depth column)")
    p.add_argument("--ours", required=True, type=Path, help="run folder of the full method (depth and flow)")
    p.add_argument("--noprop", type=Path, help="run folder whose SF-Net has no propagation (flow column)")
    p.add_argument("--runs", type=Path, nargs="*", default=[], help="more run folders for losses.png")
    p.add_argument("--out", required=True, type=Path, help="folder for the PNGs")
    p.add_argument("--frames", type=int, default=4, help="validation frames (rows)")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda | cuda:N")
    p.add_argument("--zoom", type=int, default=0, help="tile enlargement; 0 = at least 256 pixels wide")
    a = p.parse_args(argv)
    if a.frames < 1:
        p.error(f"--frames must be at least 1, got {a.frames}")
    if a.zoom < 0:
        p.error(f"--zoom must be 0 (auto) or positive, got {a.zoom}")
    return a


def main(argv=None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s: %(message)s",
                        datefmt="%H:%M:%S")
    rt = T.Runtime(args.device, single=True)
    runs = {role: load_run(path, rt.device) for role, path in
            (("baseline", args.baseline), ("ours", args.ours), ("noprop", args.noprop)) if path is not None}
    cfg = runs["ours"]["cfg"]
    size = (cfg.data.height, cfg.data.width)
    for role, r in runs.items():
        if (r["cfg"].data.height, r["cfg"].data.width) != size:
            raise SystemExit(f"error: --{role} {r['run']} was trained at {r['cfg'].data.height}x{r['cfg'].data.width}, "
                             f"--ours at {size[0]}x{size[1]}; the figures compare runs at one resolution")
    for role in ("ours", "noprop"):
        if role in runs and runs[role]["sfnet"] is None:
            raise SystemExit(f"error: --{role} {runs[role]['run']} has no stage1.pt (SF-Net); the flow figure needs it")
    if not runs["ours"]["sfnet"].propagation:
        log.warning("--ours %s: its SF-Net has no propagation", args.ours)
    if "noprop" in runs and runs["noprop"]["sfnet"].propagation:
        log.warning("--noprop %s: its SF-Net uses propagation", args.noprop)

    root = T.dataset_root(cfg, rt)
    val = T.build_dataset(cfg, root, "val")
    val.with_source_depth = True  # the ground-truth flow's occlusion test needs the source depth
    frames = torch.utils.data.Subset(val, frame_indices(len(val), args.frames))
    frames = T.WithSeeds(frames, T.compute_seeds(cfg, frames, root, rt))
    z = args.zoom or max(1, math.ceil(256 / size[1]))
    items = [frames[i] for i in range(len(frames))]
    if "depth_tgt" not in items[0]:
        raise SystemExit(f"error: the dataset of --ours ({cfg.data.dataset} at {root}) has no ground-truth depth")

    args.out.mkdir(parents=True, exist_ok=True)
    written = [save_grid([depth_row(it, runs, cfg.eval, z) for it in items], args.out / "depth_compare.png"),
               save_grid([flow_row(it, runs, z) for it in items], args.out / "flow_compare.png")]

    panels, seen = [], set()
    for role, path in [*((r, runs[r]["run"]) for r in runs), *(("", p) for p in args.runs)]:
        if path.resolve() in seen:
            continue
        seen.add(path.resolve())
        curves = loss_curves(path)
        panels.append((f"{role}: {path.resolve().name}" if role else path.resolve().name, curves))
    values = [v for c in (p[1] for p in panels) for _, ys in c.values() for v in ys]
    log_y = bool(values) and min(values) > 0
    written.append(plot_curves(panels, args.out / "losses.png", log_y=log_y,
                               x_label="step (train/loss" + (", log y axis)" if log_y else ")")))
    for p in written:
        log.info("wrote %s", p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
