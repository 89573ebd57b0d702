"""Evaluate a Moving Indoor run: depth (NYUv2 metrics), flow end-point error, pose error, collapse.

    python eval.py --run RUN_DIR [--out metrics.json] [--save-vis] [--set key=value ... --out FILE]
    python eval.py --checkpoint stage3.pt --data DIR --dataset KIND [--out metrics.json]
    python eval.py predict --checkpoint stage3.pt --input DIR|VIDEO --out DIR [--scale S]

The metric functions are importable: ``from eval import depth_metrics, flow_epe``.

Depth metrics follow the protocol of Eigen et al. as used on NYUv2 (median scaling, depth caps,
crop; the definitions are in evaluation/metrics.py); the output states the caps, the crop and the
scaling that were used.
"""
from __future__ import annotations

import logging
import sys
from pathlib import Path

from cli import ArgumentParser, UserError, entry_point
from evaluation.evaluate import evaluate_run, run_from_checkpoint
from evaluation.metrics import markdown_table
from evaluation.predict import predict

# Re-exported by name: tests and scripts/ use these as ``eval.X`` (``from eval import depth_metrics``);
# they live in evaluation/ and training/checkpoint.py.
from evaluation.evaluate import gt_flow_pair
from evaluation.evaluate import load_models as _load_models
from evaluation.metrics import (DEPTH_KEYS, crop_mask, depth_metrics, dis_flow, filter_scores, flow_epe, mean_metrics,
                                pose_errors, pure_rotation_labels, textureless_mask)
from training.checkpoint import load_stage3_checkpoint


@entry_point
def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s: %(message)s", datefmt="%H:%M:%S")
    if argv and argv[0] == "predict":
        p = ArgumentParser(prog="eval.py predict", description="depth for a folder of images or a video")
        p.add_argument("--checkpoint", required=True, type=Path)
        p.add_argument("--input", required=True, type=Path)
        p.add_argument("--out", required=True, type=Path)
        p.add_argument("--scale", type=float, default=None, help="metres per predicted unit, if known")
        p.add_argument("--device", default="auto")
        a = p.parse_args(argv[1:])
        return predict(a.checkpoint, a.input, a.out, a.scale, a.device)
    p = ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", type=Path, help="run folder written by train.py")
    p.add_argument("--checkpoint", type=Path, help="a stage3.pt checkpoint (with --data, --dataset)")
    p.add_argument("--data", type=Path)
    p.add_argument("--dataset", default=None)
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--save-vis", action="store_true")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override the run's config for this evaluation (needs --out, so the run's metrics.json stays)")
    a = p.parse_args(argv)
    if a.set and a.out is None:
        p.error("--set evaluates the run under other settings: give --out FILE, so that the run's own metrics.json stays")
    if a.run is None and a.checkpoint is None:
        p.error("give --run RUN_DIR, or --checkpoint FILE --data DIR --dataset KIND")
    if a.out is not None and not a.out.parent.is_dir():
        raise UserError(f"--out {a.out}: its folder {a.out.parent} does not exist")
    run = a.run
    if run is None:
        run = run_from_checkpoint(a.checkpoint, a.data, a.dataset)
    if not (run / "config.yaml").exists():
        raise UserError(f"--run {run} is not a run folder (no config.yaml); give the --out folder of train.py")
    result = evaluate_run(run, a.out, a.save_vis, a.set)
    print(markdown_table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
