"""SF-Net's flow and PoseNet's pose on the pairs stage 3 trains on (the training split), by seed count.

    python scripts/teacher_by_pair.py RUN [RUN...] [--json OUT.json]

eval.py scores the validation rooms; stage 3 learns from the training rooms, where a room the camera
sees as plain walls gives SIFT next to nothing to match. For each target-source pair of the training
split (synthetic sets: ground-truth depth and pose) this prints SF-Net's end-point error against the
true rigid flow, binned by the pair's seed count, and PoseNet's pose errors on the pairs the filter
kept, all of them and those with at least ``loss.min_seeds`` seeds (or 32 when the run has none), with
the spread of its translation's length: log(|t| / |t_true|), the true translation in the units of
DepthNet's normalised depth (``pose.source: gt``'s), over the pairs that move more than 1 cm (and that
have a translation: ``loss.teacher_in_view`` gives a thrown-off pair none); and the
pairs whose flow SF-Net's fill threw off (``loss.teacher_in_view``'s test, training/networks.py), with the
largest |log length ratio| of the pose stage 3 trains with.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

BINS = (0, 1, 8, 16, 32, 48, 64, 10**9)


@torch.no_grad()
def pairs(run: Path) -> dict:
    import kernels
    from configs import load_run_config
    from evaluation.evaluate import gt_flow_pair, load_models
    from evaluation.metrics import flow_epe, pose_errors
    from training.datasets import WithSeeds, build_dataset, compute_seeds, dataset_root, to_device
    from training.networks import full_res_depths, stage3_poses, teacher_flows, teacher_in_view, true_poses
    from training.runtime import Runtime

    cfg = load_run_config(run)
    rt = Runtime(cfg.device, single=True)
    root = dataset_root(cfg, rt)
    ds = build_dataset(cfg, root, "train")
    ds.with_source_depth = True
    kept = set(json.loads((run / "filter.json").read_text())["kept"]) if (run / "filter.json").exists() else None
    depthnet, posenet, sfnet = load_models(cfg, run, rt.device)
    ops = kernels.ops(cfg.ops)
    ds = WithSeeds(ds, compute_seeds(cfg, ds, root, rt))
    rows, T_pred, T_true = [], [], []
    for i in range(len(ds)):
        item = ds[i]
        batch = to_device({k: (v.unsqueeze(0) if torch.is_tensor(v) else [v]) for k, v in item.items()}, rt.device)
        flows, _ = teacher_flows(cfg, ops, sfnet, batch)
        depth = full_res_depths(depthnet(batch["image_tgt"]), batch["image_tgt"].shape[-2:])[0]
        poses, _ = stage3_poses(cfg, posenet, batch, flows, depth)
        truth = true_poses(batch, cfg.depth.normalize)
        for s, flow in enumerate(flows):
            gt, valid = gt_flow_pair(item["depth_tgt"][0], item["depths_src"][s, 0], item["K"], item["T_src_tgt"][s])
            rows.append({"key": item["key"], "source": s, "kept": kept is None or item["key"] in kept,
                         "seeds": int((item["seed_mask"][s] > 0.5).sum()),
                         "epe": flow_epe(flow.double().cpu(), gt, valid),
                         "thrown": bool(teacher_in_view(flow).max() == 0),
                         "flow_px": float(gt[0].norm(dim=0)[valid[0, 0] > 0.5].mean()),
                         "log_length": (float(torch.log(poses[s][0, :3, 3].norm() / truth[s][0, :3, 3].norm()))
                                        if float(item["T_src_tgt"][s][:3, 3].norm()) > 0.01
                                        and float(poses[s][0, :3, 3].norm()) > 0 else None)})  # a dropped pair: none
            T_pred.append(poses[s].cpu())
            T_true.append(batch["T_src_tgt"][:, s].cpu())
    n = cfg.loss.min_seeds or 32
    T_pred, T_true = torch.cat(T_pred), torch.cat(T_true)
    kept_m = torch.tensor([r["kept"] for r in rows])
    seeded = torch.tensor([r["seeds"] >= n for r in rows])
    none = {"pairs": 0, "rot_deg": float("nan")}
    out = {"run": str(run), "min_seeds": n, "pairs": rows}
    for name, m in (("pose_kept", kept_m), ("pose_kept_seeded", kept_m & seeded)):
        out[name] = pose_errors(T_pred[m], T_true[m]) if m.any() else dict(none)
        lengths = [r["log_length"] for r, x in zip(rows, m.tolist()) if x and r["log_length"] is not None]
        out[name]["log_length_mean"] = float(np.mean(lengths)) if lengths else float("nan")
        out[name]["log_length_std"] = float(np.std(lengths)) if lengths else float("nan")
    return out


def report(res: dict) -> str:
    rows = res["pairs"]
    seeds, epe = np.array([r["seeds"] for r in rows]), np.array([r["epe"] for r in rows])
    out = [f"## {res['run']}: {len(rows)} training pairs, SF-Net's EPE {epe.mean():.2f} px (median "
           f"{np.median(epe):.2f}), {int((epe > 2).sum())} pairs over 2 px", "",
           "| seeds | pairs | kept | EPE mean | EPE median | EPE max | pairs > 2 px |", "|---|---|---|---|---|---|---|"]
    for lo, hi in zip(BINS[:-1], BINS[1:]):
        m = (seeds >= lo) & (seeds < hi)
        if m.any():
            k = sum(r["kept"] for r, x in zip(rows, m) if x)
            out.append(f"| {lo}-{hi - 1 if hi < 10**9 else ''} | {int(m.sum())} | {k} | {epe[m].mean():.2f} | "
                       f"{np.median(epe[m]):.2f} | {epe[m].max():.1f} | {int((epe[m] > 2).sum())} |")
    thrown = [r for r in rows if r["thrown"]]
    worst = max((abs(r["log_length"]) for r in thrown if r["log_length"] is not None), default=float("nan"))
    out.append(f"\nThrown off (over 1 % of the flow beyond a quarter of the image's side of the source image): "
               f"{len(thrown)} pairs, {sum(r['kept'] for r in thrown)} kept by the filter; their largest |log length "
               f"ratio| {worst:.2f} (all pairs: {max((abs(r['log_length']) for r in rows if r['log_length'] is not None), default=float('nan')):.2f})")
    for name in ("pose_kept", "pose_kept_seeded"):
        p = res[name]
        label = "kept pairs" if name == "pose_kept" else f"kept pairs with >= {res['min_seeds']} seeds"
        out.append(f"\nPoseNet on the {label} ({p['pairs']}): rotation {p['rot_deg']:.2f} deg, rot_gain "
                   f"{p.get('rot_gain', float('nan')):.2f}, translation {p.get('trans_deg', float('nan')):.1f} deg "
                   f"(fixed-axis reference {p.get('trans_deg_axis', float('nan')):.1f}), log length ratio "
                   f"{p['log_length_mean']:+.2f} +- {p['log_length_std']:.2f}")
    return "\n".join(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--json", type=Path, default=None)
    a = p.parse_args(argv)
    results = [pairs(r) for r in a.runs]
    for res in results:
        print(report(res) + "\n")
    if a.json:
        a.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
