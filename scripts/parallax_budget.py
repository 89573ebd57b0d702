"""How large the depth's signal is against a flow's error, for each frame offset of a set with depth and pose.

A pair's flow is its rotation's (the flow the same pose gives at infinite depth: it carries no depth) plus the
parallax, the part the depth makes. The depth is learned from the parallax only, so what limits it is the
parallax against the flow's error. For each offset k (the source k frames after the target), over the validation
pairs: the mean true flow, the mean parallax, OpenCV DIS's mean EPE against the true flow and the ratio of the two
(RESULTS.md, "The ablation on the GPU"). Needs the set's depth and poses (the synthetic set, TUM, 7-Scenes, ...).

    python scripts/parallax_budget.py --config configs/full.yaml --set data.preset=medium --offsets 1 2 3 4
    python scripts/parallax_budget.py --config configs/tum.yaml --offsets 1 2 3
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def pair_budget(depth: torch.Tensor, K: torch.Tensor, T: torch.Tensor, flow: torch.Tensor | None = None) -> dict:
    """depth (1, H, W), K (3, 3), T_src_tgt (4, 4), a flow_tgt_src (2, H, W) to score or None -> the means over the
    pixels with depth of the true flow, the parallax (true flow minus the rotation's) and, given ``flow``, its EPE."""
    from kernels.reference import rigid_flow_ref

    d, K, T = depth[None].double(), K[None].double(), T[None].double()
    rot = T.clone()
    rot[:, :3, 3] = 0
    true = rigid_flow_ref(d, K, T)[0][0]
    parallax = true - rigid_flow_ref(d, K, rot)[0][0]
    ok = depth[0] > 0
    out = {"flow_px": float(true.norm(dim=0)[ok].mean()), "parallax_px": float(parallax.norm(dim=0)[ok].mean())}
    if flow is not None:
        out["epe_px"] = float((flow.double() - true).norm(dim=0)[ok].mean())
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", nargs="+", required=True, help="config files")
    ap.add_argument("--set", nargs="*", default=[], help="key=value overrides")
    ap.add_argument("--offsets", type=int, nargs="+", default=[1, 2, 3, 4], help="frame offsets k >= 1, one row each")
    ap.add_argument("--pairs", type=int, default=80, help="validation targets per offset (evenly spread)")
    a = ap.parse_args(argv)

    from configs import load_config
    from evaluation.metrics import dis_flow
    from training.datasets import build_dataset, dataset_root
    from training.runtime import Runtime

    if min(a.offsets) < 1:
        ap.error(f"--offsets must be >= 1, got {a.offsets}")
    print("| offset | pairs | true flow (px) | parallax (px) | DIS EPE (px) | parallax / EPE |")
    print("|---|---|---|---|---|---|")
    for k in a.offsets:
        cfg = load_config(a.config, [*a.set, f"data.offsets=[{k}]"])
        ds = build_dataset(cfg, dataset_root(cfg, Runtime("cpu")), "val")
        if "depth_tgt" not in ds[0] or "T_src_tgt" not in ds[0]:
            raise SystemExit(f"{cfg.data.dataset}: the set has no depth or poses to measure the parallax with")
        rows = []
        for i in np.unique(np.linspace(0, len(ds) - 1, min(a.pairs, len(ds))).astype(int)):
            it = ds[int(i)]
            flow = torch.from_numpy(dis_flow(it["image_tgt"].numpy(), it["images_src"][0].numpy()))
            rows.append(pair_budget(it["depth_tgt"], it["K"], it["T_src_tgt"][0], flow))
        m = {key: float(np.mean([r[key] for r in rows])) for key in rows[0]}
        print(f"| +{k} | {len(rows)} | {m['flow_px']:.2f} | {m['parallax_px']:.2f} | {m['epe_px']:.2f} | "
              f"{m['parallax_px'] / m['epe_px']:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
