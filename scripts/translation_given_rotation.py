"""How much of the translation-direction error is the rotation's (RESULTS.md, "The main result").

On a trained synthetic run's validation pairs that translate: the translation direction of the pose
stage 3 used (PoseNet's), and the direction the run's teacher flow implies given a rotation
(models/flow_pose.py with ``rotation``: the epipolar constraint, linear in t given R, trimmed; no
depth), once with the true rotation and once with PoseNet's. Each direction takes PoseNet's sign
(PoseNet gets the sign; the question is the axis). The mean and median angle to the truth, and
eval.py's fixed-axis reference (``trans_deg_axis``).

    python scripts/translation_given_rotation.py RUN [RUN ...]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def _angles(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.rad2deg(torch.acos(torch.nn.functional.cosine_similarity(a, b, dim=-1).clamp(-1, 1)))


def one(run: Path) -> dict:
    import kernels
    from configs import load_run_config
    from evaluation.evaluate import load_models
    from evaluation.metrics import pose_errors
    from models.flow_pose import flow_pose
    from training.datasets import WithSeeds, build_dataset, compute_seeds, dataset_root, to_device
    from training.networks import full_res_depths, stage3_poses, teacher_flows
    from training.runtime import Runtime

    cfg = load_run_config(run)
    rt = Runtime(cfg.device, single=True)  # the run's device: on a GPU machine Warp has no CPU compiler
    root = dataset_root(cfg, rt)
    val = build_dataset(cfg, root, "val")
    depthnet, posenet, sfnet = load_models(cfg, run, rt.device)
    if sfnet is None:
        raise SystemExit(f"error: {run} has no teacher flow (supervision {cfg.supervision})")
    val = WithSeeds(val, compute_seeds(cfg, val, root, rt))
    ops = kernels.ops(cfg.ops)
    net, true_r, net_r, T_all, gt_all = [], [], [], [], []
    with torch.no_grad():
        for i in range(len(val)):
            item = val[i]
            batch = to_device({k: (v.unsqueeze(0) if torch.is_tensor(v) else [v]) for k, v in item.items()}, rt.device)
            depth = full_res_depths(depthnet(batch["image_tgt"]), batch["image_tgt"].shape[-2:])[0]
            flows, _ = teacher_flows(cfg, ops, sfnet, batch)
            poses, _ = stage3_poses(cfg, posenet, batch, flows, depth)
            for s, (T, F) in enumerate(zip(poses, flows)):
                gt = batch["T_src_tgt"][:, s].double()
                T_all.append(T.double())
                gt_all.append(gt)
                if gt[0, :3, 3].norm() < 1e-3:
                    continue
                F, K, tn = F.double(), batch["K"].double(), T[0, :3, 3].double()
                sign = lambda t: t * torch.sign(t @ tn)
                net.append(tn)
                true_r.append(sign(flow_pose(F, K, rotation=gt[:, :3, :3])[0, :3, 3]))
                net_r.append(sign(flow_pose(F, K, rotation=T.double()[:, :3, :3])[0, :3, 3]))
    moving = torch.stack([g[0, :3, 3] for g in gt_all if g[0, :3, 3].norm() >= 1e-3])
    ref = pose_errors(torch.cat(T_all), torch.cat(gt_all))
    out = {"run": str(run), "pairs": len(net), "rot_deg": ref["rot_deg"], "axis_ref": ref["trans_deg_axis"]}
    for name, ts in (("posenet", net), ("flow_given_true_R", true_r), ("flow_given_posenet_R", net_r)):
        a = _angles(torch.stack(ts), moving)
        out[name] = (float(a.mean()), float(a.median()))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", type=Path, nargs="+")
    a = ap.parse_args(argv)
    print("| run | pairs | rot. (deg) | PoseNet's transl. mean / median | from the flow given the true R | "
          "given PoseNet's R | fixed-axis reference |")
    print("|---|---|---|---|---|---|---|")
    for run in a.runs:
        r = one(run)
        f = lambda k: f"{r[k][0]:.1f} / {r[k][1]:.1f}"
        print(f"| {run.name} | {r['pairs']} | {r['rot_deg']:.2f} | {f('posenet')} | {f('flow_given_true_R')} | "
              f"{f('flow_given_posenet_R')} | {r['axis_ref']:.1f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
