"""Evaluate a trained run on its dataset's validation split (depth, flow, pose, collapse, the filter),
and make a lone stage-3 checkpoint into a run to evaluate."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import torch

import kernels
from cli import UserError
from evaluation.metrics import (depth_metrics, dis_flow, filter_scores, flow_epe, markdown_table, mean_metrics,
                                pose_errors, pure_rotation_labels, textureless_mask)
from training.checkpoint import load_checkpoint, load_stage3_checkpoint
from training.datasets import WithSeeds, build_dataset, compute_seeds, dataset_root, to_device
from training.networks import build_depth_pose, build_sfnet, full_res_depths, stage3_poses, teacher_flows
from training.runtime import Runtime


def gt_flow_pair(depth_tgt, depth_src, K, T_src_tgt):
    """Ground-truth flow_tgt_src (1, 2, H, W) and validity (1, 1, H, W) of one pair from depth and
    the true pose, with the occlusion test of :func:`data.synthetic.gt_flow` (the one home of it)."""
    from data.synthetic import gt_flow

    T_wc_src = np.linalg.inv(np.asarray(T_src_tgt, np.float64))  # camera-to-world with the target as world
    flow, valid = gt_flow(np.asarray(depth_tgt), np.asarray(depth_src), np.asarray(K, np.float64), np.eye(4), T_wc_src)
    return torch.from_numpy(flow)[None].double(), torch.from_numpy(valid)[None].double()


def collapse_verdict(depth: dict, constant: dict, cv: float, collapse_cv: float) -> tuple[bool, str]:
    """Whether a depth has collapsed, and the test that says so. With ground truth (``depth`` and
    ``constant``, the mean metrics of the run and of one constant depth per image on the same images):
    when its AbsRel is not below the constant's, i.e. it tells nothing a constant does not; a depth
    flatter than the truth that beats the constant has not collapsed. Without: when its mean
    coefficient of variation ``cv`` is under ``collapse_cv`` (a constant depth's is 0)."""
    if "abs_rel" in depth and "abs_rel" in constant:
        return bool(depth["abs_rel"] >= constant["abs_rel"]), "AbsRel is not below a constant depth's"
    return bool(cv < collapse_cv), f"depth CV < {collapse_cv}"


def load_models(cfg, run: Path, device):
    depthnet, posenet = build_depth_pose(cfg)
    ckpt = load_stage3_checkpoint(run / "stage3.pt", cfg)
    depthnet.load_state_dict(ckpt["models"]["depth"])
    posenet.load_state_dict(ckpt["models"]["pose"])
    sfnet = None
    if (run / "stage1.pt").exists():
        sfnet = build_sfnet(cfg)
        sfnet.load_state_dict(load_checkpoint(run / "stage1.pt", cfg)["models"]["sfnet"])
        sfnet = sfnet.to(device).eval()
    return depthnet.to(device).eval(), posenet.to(device).eval(), sfnet


@torch.no_grad()
def evaluate_run(run, out: str | Path | None = None, save_vis: bool = False, overrides=()) -> dict:
    """Evaluate a trained run on its dataset's validation split; writes metrics.json and metrics.md (``out``
    instead). ``overrides``: ``key=value`` on top of the run's config (another validation split, more images)."""
    from configs import load_run_config
    from models.losses import depth_variation

    run = Path(run)
    cfg = train_cfg = load_run_config(run, overrides)  # train_cfg: the training items, whose filter decisions are scored
    if cfg.eval.offsets:
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, offsets=tuple(cfg.eval.offsets)))
    rt = Runtime(cfg.device, single=True)
    root = dataset_root(cfg, rt)
    val = build_dataset(cfg, root, "val")
    val.with_source_depth = True  # for the ground-truth flow's occlusion test
    depthnet, posenet, sfnet = load_models(cfg, run, rt.device)
    ops = kernels.ops(cfg.ops)
    uses_seeds = sfnet is not None and cfg.supervision != "flow_noprop"
    val = WithSeeds(val, compute_seeds(cfg, val, root, rt) if uses_seeds else None)
    ecfg = cfg.eval
    n_max = ecfg.max_images or len(val)
    from data.progress import progress

    rows, const_rows, cvs, T_pred, T_true, T_net = [], [], [], [], [], []
    flow_err = {"sfnet": {"all": [], "textured": [], "textureless": []},
                "dis": {"all": [], "textured": [], "textureless": []}}
    vis_rows = []
    n = min(n_max, len(val))
    # eval.batch_size images at a time through the networks and the pose fits (each image's result is its own:
    # the networks are in eval mode and the fits per sample); the metrics per image.
    loader = torch.utils.data.DataLoader(torch.utils.data.Subset(val, range(n)), batch_size=ecfg.batch_size,
                                         shuffle=False, num_workers=0)
    bar = progress(total=n, desc="eval")

    def to_host(xs):  # a batch's poses or flows, once per batch rather than per pair
        return None if xs is None else [x.cpu() for x in xs]

    for host in loader:  # the per-pair scoring below runs on the host, on the loader's own tensors
        batch = to_device(host, rt.device)
        tgt = batch["image_tgt"]
        depths = full_res_depths(depthnet(tgt), tgt.shape[-2:])[0]
        flows, _ = teacher_flows(cfg, ops, sfnet, batch)
        poses, net_poses = stage3_poses(cfg, posenet, batch, flows, depths) if "T_src_tgt" in batch else (None, None)
        poses, net_poses, host_flows = to_host(poses), to_host(net_poses), to_host(flows)
        for b in range(tgt.shape[0]):
            depth = depths[b:b + 1]
            cvs.append(float(depth_variation(depth)))
            if "depth_tgt" in batch:
                gt = batch["depth_tgt"][b:b + 1]
                pred = depth if depth.shape[-2:] == gt.shape[-2:] else torch.nn.functional.interpolate(
                    depth, gt.shape[-2:], mode="bilinear", align_corners=False)
                rows.append(depth_metrics(pred[0, 0], gt[0, 0], ecfg.min_depth, ecfg.max_depth, ecfg.crop,
                                          ecfg.median_scaling))
                # What a collapsed model (one constant depth, median-scaled) scores on the same image.
                const_rows.append(depth_metrics(torch.ones_like(gt[0, 0]), gt[0, 0], ecfg.min_depth, ecfg.max_depth,
                                                ecfg.crop, True))
            for s in range(host["images_src"].shape[1]):
                if poses is not None:
                    T_pred.append(poses[s][b:b + 1])
                    T_true.append(host["T_src_tgt"][b:b + 1, s])
                    if net_poses is not None:
                        T_net.append(net_poses[s][b:b + 1])
                if "T_src_tgt" in host and "depths_src" in host:
                    gt_flow, valid = gt_flow_pair(host["depth_tgt"][b, 0], host["depths_src"][b, s, 0], host["K"][b],
                                                  host["T_src_tgt"][b, s])
                    tl = torch.from_numpy(textureless_mask(host["image_tgt"][b])).view(1, 1, *tgt.shape[-2:])
                    cands = {"dis": torch.from_numpy(dis_flow(host["image_tgt"][b], host["images_src"][b, s]))[None]}
                    if flows is not None and cfg.supervision != "flow_gt":
                        cands["sfnet"] = host_flows[s][b:b + 1].double()
                    for name, f in cands.items():
                        flow_err[name]["all"].append(flow_epe(f, gt_flow, valid))
                        flow_err[name]["textured"].append(flow_epe(f, gt_flow, valid, ~tl))
                        flow_err[name]["textureless"].append(flow_epe(f, gt_flow, valid, tl))
            if save_vis and len(vis_rows) < 6:
                vis_rows.append((host["image_tgt"][b], depth[0, 0].cpu(),
                                 host["depth_tgt"][b:b + 1] if "depth_tgt" in host else None))
        bar.update(tgt.shape[0])
    bar.close()
    result = {"name": cfg.name, "run": str(run), "images": len(cvs)}
    result["depth"] = mean_metrics(rows)
    result["depth_constant"] = mean_metrics(const_rows)
    result["depth_cv"] = float(np.mean(cvs)) if cvs else float("nan")
    result["collapsed"], test = collapse_verdict(result["depth"], result["depth_constant"], result["depth_cv"],
                                                 ecfg.collapse_cv)
    result["flat"] = bool(result["depth_cv"] < ecfg.collapse_cv)
    images = f"{len(rows)} images" + (f" (their sources at {list(ecfg.offsets)})" if ecfg.offsets else "")
    result["protocol"] = (f"median scaling {'on' if ecfg.median_scaling else 'off'}, depth caps "
                          f"[{ecfg.min_depth}, {ecfg.max_depth}] m, crop {ecfg.crop}, "
                          f"{cfg.data.height}x{cfg.data.width}, {images}, collapsed when {test}, "
                          f"flat when depth CV < {ecfg.collapse_cv}"
                          + (f", the run's config with {' '.join(overrides)}" if overrides else ""))
    result["flow"] = {
        name: {k: float(np.nanmean(v)) if v else float("nan") for k, v in errs.items()}
        for name, errs in flow_err.items() if errs["all"]
    }
    if T_pred:
        result["pose"] = pose_errors(torch.cat(T_pred), torch.cat(T_true))
        if T_net:  # pose.refine: the refined pose above, PoseNet's own here
            result["pose_posenet"] = pose_errors(torch.cat(T_net), torch.cat(T_true))
    if (run / "filter.json").exists():
        labels = pure_rotation_labels(build_dataset(train_cfg, root, "train"))
        if labels is not None:
            result["filter"] = filter_scores(json.loads((run / "filter.json").read_text())["kept"], labels)
    out = Path(out) if out else run / "metrics.json"
    out.write_text(json.dumps(result, indent=1))
    out.with_suffix(".md").write_text(markdown_table(result) + "\n")
    if save_vis and vis_rows:
        _save_depth_vis(run / "vis" / "eval_depth.png", vis_rows)
    return result


def _save_depth_vis(path: Path, rows):
    from data.visualize import depth_to_rgb, save_grid

    grid = []
    for img, pred, gt in rows:
        row = [img.permute(1, 2, 0).numpy(), depth_to_rgb(pred.numpy())]
        if gt is not None:
            row.append(depth_to_rgb(gt[0, 0].cpu().numpy()))
        grid.append(row)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_grid(grid, path)


def run_from_checkpoint(checkpoint: Path, data: Path | None, dataset: str | None) -> Path:
    """A temporary run folder around a lone checkpoint, pointed at the given dataset."""
    import shutil
    import tempfile

    import yaml

    from configs import apply_overrides, saved_config, to_dict

    if data is None or dataset is None:
        raise UserError("--checkpoint needs --data DIR and --dataset KIND")
    if not data.exists():
        raise UserError(f"--data {data} does not exist; give the dataset's folder")
    ckpt = load_stage3_checkpoint(checkpoint)
    cfgd = apply_overrides(ckpt["config"], [f"data.root={data}", f"data.dataset={dataset}"])
    cfg = saved_config(cfgd)
    sib = checkpoint.parent / "stage1.pt"
    if sib.exists():
        load_checkpoint(sib, cfg)  # refused here, with the user's file named, rather than its copy's
    run = Path(tempfile.mkdtemp(prefix="movingindoor_eval_"))
    (run / "config.yaml").write_text(yaml.safe_dump(to_dict(cfg)))
    shutil.copy(checkpoint, run / "stage3.pt")
    if sib.exists():
        shutil.copy(sib, run / "stage1.pt")
    return run

