"""What the flow and the images each fix of a pair's pose (RESULTS.md, "The pose from the images").

On the translating training pairs of a synthetic set: the pose models/flow_pose.py fits to a flow (OpenCV's
DIS, or a run's SF-Net with ``--run``; the length given the true depth), the direction that flow fixes given
the true rotation, and models/photo_pose.py's alignment of the images from the flow's pose given the true
depth, that depth blurred by 6 px, one constant per image (its median) and, with ``--run`` of a run that has
a stage3.pt, its DepthNet's depth (the length then fitted given it): the aligned pose, and its rotation with
the flow's direction given it (``pose.photo_keep`` direction and rotation). Errors: rotation / translation
direction in degrees, the mean over pairs as eval.py scores them and the median.

    python scripts/photo_pose_limits.py --config configs/full.yaml --set data.preset=medium [--every 12]
    python scripts/photo_pose_limits.py --run RUN [--every 2] [--iters 3 10]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", nargs="*", default=[], help="config files (without --run)")
    ap.add_argument("--set", nargs="*", default=[], help="key=value overrides (without --run)")
    ap.add_argument("--run", default=None, help="a run folder: its config, and its SF-Net's flow in place of DIS's")
    ap.add_argument("--every", type=int, default=12, help="use every n-th training sample")
    ap.add_argument("--iters", type=int, nargs="+", default=[3], help="photo_refine's steps per blur level (pose.photo_refine), one row each")
    a = ap.parse_args(argv)

    from configs import load_config, load_run_config
    from evaluation.metrics import dis_flow, pose_errors
    from models.flow_pose import flow_length, flow_pose
    from models.losses import depth_variation
    from models.photo_pose import _blur, photo_refine
    from training.datasets import WithSeeds, build_dataset, compute_seeds, dataset_root
    from training.runtime import Runtime

    if (a.run is None) == (not a.config):
        raise SystemExit("error: give --run RUN or --config FILE... (not both)")
    cfg = load_run_config(Path(a.run) / "config.yaml") if a.run else load_config(a.config, a.set)
    rt = Runtime("cpu", single=True)
    root = dataset_root(cfg, rt)
    ds = build_dataset(cfg, root, "train")
    if a.run:
        ds = WithSeeds(ds, compute_seeds(cfg, ds, root, rt))
    items = [ds[i] for i in range(0, len(ds), a.every)]
    keys = ["image_tgt", "images_src", "K", "depth_tgt", "T_src_tgt"] + (["seeds", "seed_mask"] if a.run else [])
    batch = {k: torch.stack([it[k] for it in items]) for k in keys}
    learned = None  # DepthNet's depth of the target frames, with --run of a run that has one
    if a.run:
        from training.checkpoint import load_checkpoint
        from training.networks import build_depth_pose, build_sfnet, full_res_depths, sfnet_flows

        sfnet = build_sfnet(cfg)
        sfnet.load_state_dict(load_checkpoint(Path(a.run) / "stage1.pt", cfg)["models"]["sfnet"])
        sfnet.eval()
        with torch.no_grad():
            flows = sfnet_flows(sfnet, batch)
        if (Path(a.run) / "stage3.pt").is_file():
            depthnet, _ = build_depth_pose(cfg)
            depthnet.load_state_dict(load_checkpoint(Path(a.run) / "stage3.pt", cfg)["models"]["depth"])
            with torch.no_grad():
                tgt = batch["image_tgt"]
                learned = full_res_depths(depthnet.eval()(tgt), tgt.shape[-2:])[0]
    else:
        flows = [torch.stack([torch.from_numpy(dis_flow(i, j)) for i, j in zip(batch["image_tgt"], batch["images_src"][:, s])])
                 for s in range(batch["images_src"].shape[1])]
    S = batch["images_src"].shape[1]
    cat = lambda f: torch.cat([f(s) for s in range(S)]).double()
    F, K, D, T = cat(lambda s: flows[s]), cat(lambda s: batch["K"]), cat(lambda s: batch["depth_tgt"]), cat(lambda s: batch["T_src_tgt"][:, s])
    I, J = cat(lambda s: batch["image_tgt"]), cat(lambda s: batch["images_src"][:, s])
    L = cat(lambda s: learned) if learned is not None else torch.zeros_like(D)
    moving = T[:, :3, 3].norm(dim=1) > 1e-3
    F, K, D, T, I, J, L = (x[moving] for x in (F, K, D, T, I, J, L))

    def errors(Te):
        e = pose_errors(Te, T)
        R = Te[:, :3, :3].transpose(1, 2) @ T[:, :3, :3]
        rot = torch.rad2deg(torch.acos(((R.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1)))
        tr = torch.rad2deg(torch.acos(torch.nn.functional.cosine_similarity(Te[:, :3, 3], T[:, :3, 3], dim=1).clamp(-1, 1)))
        return f"{e['rot_deg']:.2f} / {e['trans_deg']:.1f} | {rot.median():.2f} / {tr.median():.1f}"

    Dp = D.clamp_min(1e-3)
    T0 = flow_pose(F, K, Dp)
    src = "SF-Net's" if a.run else "DIS's"
    print(f"{len(T)} translating training pairs of {cfg.data.dataset}/{cfg.data.preset} at {tuple(D.shape[-2:])}; "
          f"fixed-axis direction reference {pose_errors(T0, T)['trans_deg_axis']:.1f} deg\n")
    print("| pose | mean rot. / transl. (deg) | median |\n|---|---|---|")
    print(f"| {src} flow | {errors(T0)} |")
    print(f"| {src} flow's direction given the true rotation | {errors(flow_pose(F, K, Dp, rotation=T[:, :3, :3]))} |")
    const = torch.stack([d[d > 0].median() for d in D]).view(-1, 1, 1, 1) * torch.ones_like(D)
    depths = [("the true depth", Dp), ("the true depth blurred by 6 px", _blur(Dp, 6.0)), ("a constant depth", const)]
    if learned is not None:
        # The true depth's relief (log depth about its per-image mean) shrunk to DepthNet's spread: whether
        # DepthNet's depth fails the alignment by being flat or by its layout.
        k = depth_variation(L) / depth_variation(Dp)
        log_d = Dp.log()
        mean = log_d.mean(dim=(1, 2, 3), keepdim=True)
        depths += [(f"the true depth's relief x {k:.2f} (DepthNet's depth CV)", (mean + k * (log_d - mean)).exp()),
                   ("DepthNet's depth", L)]
    for name, depth in depths:
        start = flow_length(F, K, depth, T0)  # the length in that depth's units (DepthNet's is normalised)
        for iters in a.iters:
            aligned = photo_refine(start, depth, K, I, J, iters=iters)
            kept = flow_length(F, K, depth, flow_pose(F, K, rotation=aligned[:, :3, :3]))
            at = f", {iters} steps" if len(a.iters) > 1 else ""
            print(f"| aligned given {name}{at} (photo_keep direction) | {errors(aligned)} |")
            print(f"| its rotation, the flow's direction given it (photo_keep rotation) | {errors(kept)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
