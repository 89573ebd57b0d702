"""Diagnostic (RESULTS.md section 0b): can F-PoseNet learn the pose from the exact rigid flow when
it is told the pose, and does the scale of its flow input matter?

Supervised regression on the `quick` synthetic set: F-PoseNet (configs/quick.yaml's width) gets the
rigid flow of the ground-truth depth and pose of each training pair and is trained with an L1 loss
on the 3x4 pose [R | t]; then the translation-direction and rotation errors on the validation
pairs. No DepthNet, no SF-Net, no self-supervision: an upper bound on what the pose head learns in
a number of steps.

    PYTHONPATH=. python scripts/pose_probe.py --flow-scale 1 --steps 1500 --seed 0
"""
from __future__ import annotations

import argparse
import time

import torch

import train
from configs import load_config
from kernels.reference import rigid_flow_ref
from models.posenet import PoseNet
from models.transforms import mat_to_pose_vec


class _LocalRuntime:
    """What train.dataset_root needs of a Runtime: one process on the CPU."""

    is_main, world_size, rank, device = True, 1, 0, torch.device("cpu")

    @staticmethod
    def barrier() -> None:
        pass


def _flows_and_poses(batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
    S = batch["images_src"].shape[1]
    flows = [rigid_flow_ref(batch["depth_tgt"], batch["K"], batch["T_src_tgt"][:, s])[0] for s in range(S)]
    return torch.cat(flows), torch.cat([batch["T_src_tgt"][:, s] for s in range(S)])


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--flow-scale", type=float, default=50.0, help="PoseNet flow_scale")
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--lr", type=float, default=3e-4)
    args = p.parse_args(argv)
    torch.manual_seed(args.seed)
    cfg = load_config(["configs/quick.yaml"], [f"seed={args.seed}"])
    root = train.dataset_root(cfg, _LocalRuntime)
    train_set, val_set = train.build_dataset(cfg, root, "train"), train.build_dataset(cfg, root, "val")
    loader = torch.utils.data.DataLoader(train_set, args.batch, shuffle=True, drop_last=True,
                                         generator=torch.Generator().manual_seed(args.seed))
    net = PoseNet(input="flow", base_channels=cfg.pose.base_channels, flow_scale=args.flow_scale)
    opt = torch.optim.Adam(net.parameters(), lr=args.lr)
    t0, batches = time.time(), iter(loader)
    for _ in range(args.steps):
        try:
            batch = next(batches)
        except StopIteration:
            batches = iter(loader)
            batch = next(batches)
        flow, T_gt = _flows_and_poses(batch)
        loss = (net(flow=flow)["T_src_tgt"][:, :3, :4] - T_gt[:, :3, :4]).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()
    with torch.no_grad():
        pairs = [_flows_and_poses(b) for b in torch.utils.data.DataLoader(val_set, 16)]
        T_pred = torch.cat([net(flow=f)["T_src_tgt"] for f, _ in pairs])
        T_gt = torch.cat([T for _, T in pairs])
    r_pred, t_pred = mat_to_pose_vec(T_pred)
    r_gt, t_gt = mat_to_pose_vec(T_gt)
    moving = t_gt.norm(dim=1) > 1e-3
    cos = torch.nn.functional.cosine_similarity(t_pred[moving], t_gt[moving], dim=1).clamp(-1, 1)
    angle = torch.rad2deg(torch.acos(cos))
    result = {
        "flow_scale": args.flow_scale, "steps": args.steps, "seed": args.seed, "pairs": int(moving.sum()),
        "trans_deg_median": float(angle.median()), "trans_deg_mean": float(angle.mean()),
        "rot_err_deg": float(torch.rad2deg((r_pred - r_gt).norm(dim=1)).mean()),
        "rot_gt_deg": float(torch.rad2deg(r_gt.norm(dim=1)).mean()),
    }  # fmt: skip
    print(" ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in result.items()),
          f"({time.time() - t0:.0f} s)")
    return result


if __name__ == "__main__":
    main()
