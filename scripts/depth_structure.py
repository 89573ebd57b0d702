"""How much of a run's depth is structure beyond the room's mean layout: on the validation frames, the
correlation and slope of its per-image log-depth deviations against the truth's, beside those of the
training frames' mean true log depth per pixel (the "template", a fixed layout), and the AbsRel of the
run's depth shrunk towards its own mean over the training frames (no ground truth in that layout).

    python scripts/depth_structure.py RUN [RUN ...]

Prints one line per run: corr / slope of the run, of the template, the template's AbsRel, and the AbsRel
of exp(a * log d + (1 - a) * mean_train log d) for a = 1 (the run as eval.py scores it) down to 0 (its
own layout alone), each scored by evaluation.metrics.depth_metrics with the run's protocol; and the
AbsRel of the run with its own layout swapped for the template (log d - mean_train log d + the template):
how much of its error is a wrong mean layout rather than a wrong deviation from it; and the per-pixel
correlation of its layout with the template.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

SHRINK = (1.0, 0.6, 0.0)


def _centred_log(x: np.ndarray) -> np.ndarray:
    lx = np.log(x)
    return lx - lx.mean()


def one(run: Path) -> str:
    from configs import load_run_config
    from evaluation.evaluate import load_models
    from evaluation.metrics import depth_metrics
    from training.datasets import build_dataset, dataset_root
    from training.networks import full_res_depths
    from training.runtime import Runtime

    cfg = load_run_config(run)
    rt = Runtime(cfg.device, single=True)
    root = dataset_root(cfg, rt)
    train, val = build_dataset(cfg, root, "train"), build_dataset(cfg, root, "val")
    depthnet = load_models(cfg, run, rt.device)[0]
    lo, hi = cfg.eval.min_depth, cfg.eval.max_depth

    def abs_rel(log_pred: np.ndarray, gt: np.ndarray) -> float:  # as eval.py scores it
        return depth_metrics(np.exp(log_pred), gt, lo, hi, cfg.eval.crop, cfg.eval.median_scaling)["abs_rel"]

    def predict(item) -> np.ndarray:
        img = item["image_tgt"][None].to(rt.device)
        return full_res_depths(depthnet(img), img.shape[-2:])[0][0, 0].double().cpu().numpy()

    with torch.no_grad():
        every = range(0, len(train), 2)
        template = np.mean([np.log(np.clip(train[i]["depth_tgt"][0].double().numpy(), lo, hi)) for i in every], 0)
        layout = np.mean([_centred_log(predict(train[i])) for i in every], 0)
        stats = {k: [] for k in ("corr", "slope", "t_corr", "t_slope", "t_abs_rel", "relayout", *SHRINK)}
        for i in range(len(val)):
            item = val[i]
            gt = item["depth_tgt"][0].double().numpy()
            m = (gt > lo) & (gt < hi)
            lp = _centred_log(predict(item))
            lg = np.log(gt[m]) - np.log(gt[m]).mean()
            for name, x in (("", lp[m]), ("t_", template[m])):
                x = x - x.mean()
                stats[name + "corr"].append(np.corrcoef(x, lg)[0, 1])
                stats[name + "slope"].append((x * lg).sum() / (lg * lg).sum())
            stats["t_abs_rel"].append(abs_rel(template, gt))
            stats["relayout"].append(abs_rel(lp - layout + template, gt))
            for a in SHRINK:
                stats[a].append(abs_rel(a * lp + (1 - a) * layout, gt))
    s = {k: float(np.mean(v)) for k, v in stats.items()}
    s["layout_corr"] = float(np.corrcoef(layout.ravel(), template.ravel())[0, 1])
    shrunk = " ".join(f"a={a}: {s[a]:.4f}" for a in SHRINK)
    return (f"{run.name}: corr {s['corr']:.3f} slope {s['slope']:.3f} | template corr {s['t_corr']:.3f} "
            f"slope {s['t_slope']:.3f} AbsRel {s['t_abs_rel']:.4f} | shrunk to its layout, AbsRel {shrunk} | "
            f"its layout swapped for the template, AbsRel {s['relayout']:.4f} | its layout's corr with the "
            f"template {s['layout_corr']:.3f}")


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__.strip())
        return 2
    for run in argv:
        print(one(Path(run)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
