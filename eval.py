"""Evaluate a Moving Indoor run: depth (NYUv2 metrics), flow end-point error, pose error, collapse.

    python eval.py --run RUN_DIR [--out metrics.json] [--save-vis]
    python eval.py --checkpoint stage3.pt --data DIR --dataset KIND [--out metrics.json]
    python eval.py predict --checkpoint stage3.pt --input DIR|VIDEO --out DIR [--scale S]

The metric functions are importable: ``from eval import depth_metrics, flow_epe``.

Depth metrics follow the protocol of Eigen et al. as used on NYUv2: per image, pixels with ground
truth inside [min_depth, max_depth] (and inside the crop) are kept; with median scaling (default
for monocular models) the prediction is multiplied by median(gt) / median(pred); predictions are
clamped to [min_depth, max_depth]; then

    d1, d2, d3  fraction of max(pred/gt, gt/pred) < 1.25, 1.25^2, 1.25^3
    abs_rel     mean |pred - gt| / gt            sq_rel  mean (pred - gt)^2 / gt
    rms         sqrt(mean (pred - gt)^2)         rms_log sqrt(mean (log pred - log gt)^2)
    log10       mean |log10 pred - log10 gt|

and the per-image values are averaged over images. The output states the caps, the crop and the
scaling that were used.
"""
from __future__ import annotations

import json
import logging
import math
import sys
from pathlib import Path

import numpy as np
import torch

from cli import ArgumentParser, UserError, entry_point

log = logging.getLogger("eval")

DEPTH_KEYS = ("d1", "d2", "d3", "abs_rel", "sq_rel", "rms", "rms_log", "log10")


# ----------------------------------------------------------------------------------------------
# metrics


def crop_mask(h: int, w: int, crop: str) -> np.ndarray:
    """Boolean (h, w) evaluation crop.

    ``nyu``: rows 44:471, columns 40:601 of 640x480 (the crop most indoor papers use), scaled to
    (h, w); ``garg``: KITTI's Garg crop (rows 0.4081-0.9919, columns 0.0359-0.9641 of the image);
    ``none``: everything.
    """
    m = np.zeros((h, w), bool)
    if crop == "none":
        m[:] = True
    elif crop == "nyu":
        m[round(44 * h / 480) : round(471 * h / 480), round(40 * w / 640) : round(601 * w / 640)] = True
    elif crop == "garg":
        m[int(0.40810811 * h) : int(0.99189189 * h), int(0.03594771 * w) : int(0.96405229 * w)] = True
    else:
        raise ValueError(f"crop must be 'none', 'nyu' or 'garg', got {crop!r}")
    return m


def depth_metrics(
    pred,
    gt,
    min_depth: float = 0.1,
    max_depth: float = 10.0,
    crop: str = "none",
    median_scaling: bool = True,
) -> dict[str, float]:
    """NYUv2 depth metrics of one image (see the module docstring for the definitions).

    Args:
        pred: (H, W) predicted depth (numpy or torch), resized to the ground truth's size.
        gt: (H, W) ground-truth depth in metres; 0 or non-finite = invalid.

    Returns:
        dict with d1, d2, d3, abs_rel, sq_rel, rms, rms_log, log10, and ``scale`` (the median
        scale applied, 1.0 without scaling) and ``n`` (pixels used). Values are NaN when no pixel
        is valid.
    """
    pred = np.asarray(torch.as_tensor(pred).detach().cpu().double()).squeeze()
    gt = np.asarray(torch.as_tensor(gt).detach().cpu().double()).squeeze()
    if pred.shape != gt.shape:
        raise ValueError(f"pred shape {pred.shape} must equal gt shape {gt.shape}; resize the prediction first")
    valid = np.isfinite(gt) & (gt > min_depth) & (gt < max_depth) & crop_mask(*gt.shape, crop)
    valid &= np.isfinite(pred) & (pred > 0)
    n = int(valid.sum())
    if n == 0:
        return {**{k: float("nan") for k in DEPTH_KEYS}, "scale": float("nan"), "n": 0}
    p, g = pred[valid], gt[valid]
    scale = float(np.median(g) / np.median(p)) if median_scaling else 1.0
    p = np.clip(p * scale, min_depth, max_depth)
    ratio = np.maximum(p / g, g / p)
    return {
        "d1": float((ratio < 1.25).mean()),
        "d2": float((ratio < 1.25**2).mean()),
        "d3": float((ratio < 1.25**3).mean()),
        "abs_rel": float((np.abs(p - g) / g).mean()),
        "sq_rel": float(((p - g) ** 2 / g).mean()),
        "rms": float(np.sqrt(((p - g) ** 2).mean())),
        "rms_log": float(np.sqrt(((np.log(p) - np.log(g)) ** 2).mean())),
        "log10": float(np.abs(np.log10(p) - np.log10(g)).mean()),
        "scale": scale,
        "n": n,
    }


def mean_metrics(rows: list[dict]) -> dict[str, float]:
    """Average per-image metric dicts over the images that had valid pixels."""
    rows = [r for r in rows if r.get("n", 1) > 0]
    if not rows:
        return {}
    keys = [k for k in rows[0] if k != "n"]
    return {k: float(np.mean([r[k] for r in rows])) for k in keys} | {"images": len(rows)}


def flow_epe(flow, gt, valid=None, region=None) -> float:
    """Mean end-point error ||flow - gt||_2 over valid pixels (and, if given, a region mask).

    Args:
        flow, gt: (2, H, W) or (B, 2, H, W).
        valid, region: broadcastable (1, H, W) / (B, 1, H, W) masks (nonzero = use).
    Returns:
        the mean EPE in pixels; NaN when no pixel is selected.
    """
    flow = torch.as_tensor(flow).double()
    gt = torch.as_tensor(gt).double()
    if flow.shape != gt.shape or flow.shape[-3] != 2:
        raise ValueError(f"flow {tuple(flow.shape)} and gt {tuple(gt.shape)} must both be (..., 2, H, W)")
    epe = (flow - gt).norm(dim=-3)
    sel = torch.ones_like(epe, dtype=torch.bool)
    for m in (valid, region):
        if m is not None:
            sel = sel & (torch.as_tensor(m).squeeze(-3) != 0)
    return float(epe[sel].mean()) if sel.any() else float("nan")


def textureless_mask(image) -> np.ndarray:
    """Textureless pixels of an RGB image (3, H, W) in [0, 1]: the gradient magnitude (forward
    differences) of the 3x3 box-filtered grey image is under 0.01."""
    import cv2

    img = np.asarray(torch.as_tensor(image).float().cpu())
    grey = img.mean(0) if img.ndim == 3 else img
    blur = cv2.blur(grey.astype(np.float32), (3, 3), borderType=cv2.BORDER_REFLECT)
    gx = np.zeros_like(blur)
    gy = np.zeros_like(blur)
    gx[:, :-1] = blur[:, 1:] - blur[:, :-1]
    gy[:-1] = blur[1:] - blur[:-1]
    return np.sqrt(gx**2 + gy**2) < 0.01


def dis_flow(image_tgt, image_src, preset: str = "medium") -> np.ndarray:
    """OpenCV DIS optical flow_tgt_src (2, H, W) of two RGB images (3, H, W) in [0, 1]."""
    import cv2

    presets = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
               "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}
    dis = cv2.DISOpticalFlow_create(presets[preset])

    def grey(im):
        a = np.asarray(torch.as_tensor(im).float().cpu()).transpose(1, 2, 0)
        return cv2.cvtColor((np.clip(a, 0, 1) * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)

    flow = dis.calc(grey(image_tgt), grey(image_src), None)
    return flow.transpose(2, 0, 1).astype(np.float32)


def pose_errors(T_pred: torch.Tensor, T_gt: torch.Tensor) -> dict[str, float]:
    """Relative pose errors of (N, 4, 4) T_src_tgt predictions against the truth.

    rot_deg: angle of R_pred^T R_gt; trans_deg: angle between the translation directions;
    trans_rel: |s t_pred - t_gt| / |t_gt| with the least-squares scale s (monocular scale is
    unknown). Pure-rotation pairs (|t_gt| < 1 mm) are left out of the translation errors.
    """
    T_pred, T_gt = T_pred.double(), T_gt.double()
    R = T_pred[:, :3, :3].transpose(1, 2) @ T_gt[:, :3, :3]
    cos = ((R.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1)
    rot = torch.rad2deg(torch.acos(cos))
    tp, tg = T_pred[:, :3, 3], T_gt[:, :3, 3]
    moving = tg.norm(dim=1) > 1e-3
    out = {"rot_deg": float(rot.mean()), "pairs": int(len(rot))}
    if moving.any():
        tp, tg = tp[moving], tg[moving]
        cos_t = (tp * tg).sum(1) / (tp.norm(dim=1) * tg.norm(dim=1)).clamp(min=1e-12)
        s = (tp * tg).sum() / (tp * tp).sum().clamp(min=1e-12)
        out["trans_deg"] = float(torch.rad2deg(torch.acos(cos_t.clamp(-1, 1))).mean())
        out["trans_rel"] = float(((s * tp - tg).norm(dim=1) / tg.norm(dim=1)).mean())
    return out


def pure_rotation_labels(dataset) -> dict[str, bool] | None:
    """Per item key of a synthetic dataset: whether the camera centre stays put over all the item's
    frames (target and sources lie in one ``pure_rotation`` segment); None for a dataset without
    segments (the real formats)."""
    segments = getattr(dataset, "segments", None)
    if not segments:
        return None
    labels = {}
    for key in dataset.keys:
        name, fid = key.rsplit("/", 1)
        frames = [int(fid) + o for o in (0, *dataset.offsets)]
        labels[key] = any(kind == "pure_rotation" and all(a <= f <= b for f in frames)
                          for a, b, kind in segments[name])
    return labels


def filter_scores(kept: list[str], labels: dict[str, bool]) -> dict:
    """Precision and recall of the pure-rotation filter's dropped samples against the labels of
    :func:`pure_rotation_labels` (over the samples the filter saw)."""
    kept = set(kept)
    dropped = {k for k in labels if k not in kept}
    pure = {k for k, v in labels.items() if v}
    tp = len(dropped & pure)
    return {"samples": len(labels), "pure_rotation": len(pure), "dropped": len(dropped),
            "precision": tp / len(dropped) if dropped else float("nan"),
            "recall": tp / len(pure) if pure else float("nan")}


def markdown_table(result: dict) -> str:
    """The depth (and flow / pose) results of ``evaluate_run`` as a markdown table."""
    lines = []
    d = result.get("depth", {})
    if d:
        lines.append("| run | collapsed | " + " | ".join(DEPTH_KEYS) + " |")
        lines.append("|" + "---|" * (len(DEPTH_KEYS) + 2))
        vals = " | ".join(f"{d.get(k, float('nan')):.3f}" for k in DEPTH_KEYS)
        lines.append(f"| {result.get('name', '')} | {result.get('collapsed', '')} | {vals} |")
        c = result.get("depth_constant", {})
        if c:
            vals = " | ".join(f"{c.get(k, float('nan')):.3f}" for k in DEPTH_KEYS)
            lines.append(f"| (a constant depth, for reference) | - | {vals} |")
        lines.append("")
        lines.append(f"protocol: {result.get('protocol', '')}")
    f = result.get("flow", {})
    if f:
        lines.append("")
        lines.append("| flow EPE (px) | all | textured | textureless |")
        lines.append("|---|---|---|---|")
        for name, v in f.items():
            if isinstance(v, dict):
                lines.append(f"| {name} | {v.get('all', float('nan')):.3f} | {v.get('textured', float('nan')):.3f} | "
                             f"{v.get('textureless', float('nan')):.3f} |")
    flt = result.get("filter", {})
    if flt:
        lines.append("")
        lines.append(f"pure-rotation filter: dropped {flt['dropped']} of {flt['samples']} training samples; "
                     f"{flt['pure_rotation']} are pure rotations by the set's poses: precision "
                     f"{flt['precision']:.2f}, recall {flt['recall']:.2f}")
    for key, label in (("pose", "pose"), ("pose_posenet", "PoseNet's own pose (before refinement)")):
        p = result.get(key, {})
        if p:
            lines.append("")
            lines.append(f"{label}: " + ", ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}" for k, v in p.items()))
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# evaluating a run


def gt_flow_pair(depth_tgt, depth_src, K, T_src_tgt):
    """Ground-truth flow_tgt_src (1, 2, H, W) and validity (1, 1, H, W) of one pair from depth and
    the true pose, with the occlusion test of :func:`data.synthetic.gt_flow` (the one home of it)."""
    from data.synthetic import gt_flow

    T_wc_src = np.linalg.inv(np.asarray(T_src_tgt, np.float64))  # camera-to-world with the target as world
    flow, valid = gt_flow(np.asarray(depth_tgt), np.asarray(depth_src), np.asarray(K, np.float64), np.eye(4), T_wc_src)
    return torch.from_numpy(flow)[None].double(), torch.from_numpy(valid)[None].double()


def load_stage3_checkpoint(path: Path, cfg=None) -> dict:
    """:func:`train.load_checkpoint`, refusing (with the file named) a checkpoint that lacks the
    DepthNet and PoseNet, such as a stage-1 (SF-Net) one."""
    import train as T

    ckpt = T.load_checkpoint(path, cfg)
    models = ckpt["models"]
    if not isinstance(models, dict) or not {"depth", "pose"} <= set(models) or "config" not in ckpt:
        held = sorted(models) if isinstance(models, dict) else type(models).__name__
        raise T.CheckpointError(f"checkpoint {path} holds models {held} of stage {ckpt.get('stage', '?')!r}: "
                                "this needs a stage-3 checkpoint (stage3.pt: models 'depth' and 'pose', and its config)")
    return ckpt


def _load_models(cfg, run: Path, device):
    import train as T

    depthnet, posenet = T.build_depth_pose(cfg)
    ckpt = load_stage3_checkpoint(run / "stage3.pt", cfg)
    depthnet.load_state_dict(ckpt["models"]["depth"])
    posenet.load_state_dict(ckpt["models"]["pose"])
    sfnet = None
    if (run / "stage1.pt").exists():
        sfnet = T.build_sfnet(cfg)
        sfnet.load_state_dict(T.load_checkpoint(run / "stage1.pt", cfg)["models"]["sfnet"])
        sfnet = sfnet.to(device).eval()
    return depthnet.to(device).eval(), posenet.to(device).eval(), sfnet


@torch.no_grad()
def evaluate_run(run, out: str | Path | None = None, save_vis: bool = False) -> dict:
    """Evaluate a trained run on its dataset's validation split; writes metrics.json and metrics.md."""
    import train as T
    from configs import load_run_config
    from models.losses import depth_variation

    run = Path(run)
    cfg = load_run_config(run)
    rt = T.Runtime(cfg.device, single=True)
    root = T.dataset_root(cfg, rt)
    val = T.build_dataset(cfg, root, "val")
    val.with_source_depth = True  # for the ground-truth flow's occlusion test
    depthnet, posenet, sfnet = _load_models(cfg, run, rt.device)
    ops = T.kernels.ops(cfg.ops)
    uses_seeds = sfnet is not None and cfg.supervision != "flow_noprop"
    val = T.WithSeeds(val, T.compute_seeds(cfg, val, root, rt) if uses_seeds else None)
    ecfg = cfg.eval
    n_max = ecfg.max_images or len(val)
    from data.progress import progress

    rows, const_rows, cvs, T_pred, T_true, T_net = [], [], [], [], [], []
    flow_err = {"sfnet": {"all": [], "textured": [], "textureless": []},
                "dis": {"all": [], "textured": [], "textureless": []}}
    vis_rows = []
    for i in progress(range(min(n_max, len(val))), desc="eval"):
        item = val[i]
        batch = T.to_device({k: (v.unsqueeze(0) if torch.is_tensor(v) else [v]) for k, v in item.items()}, rt.device)
        tgt = batch["image_tgt"]
        depth = T.full_res_depths(depthnet(tgt), tgt.shape[-2:])[0]
        cvs.append(float(depth_variation(depth)))
        if "depth_tgt" in batch:
            gt = batch["depth_tgt"]
            pred = depth if depth.shape[-2:] == gt.shape[-2:] else torch.nn.functional.interpolate(
                depth, gt.shape[-2:], mode="bilinear", align_corners=False)
            rows.append(depth_metrics(pred[0, 0], gt[0, 0], ecfg.min_depth, ecfg.max_depth, ecfg.crop,
                                      ecfg.median_scaling))
            # What a collapsed model (one constant depth, median-scaled) scores on the same image.
            const_rows.append(depth_metrics(torch.ones_like(gt[0, 0]), gt[0, 0], ecfg.min_depth, ecfg.max_depth,
                                            ecfg.crop, True))
        flows, _ = T.teacher_flows(cfg, ops, sfnet, batch)
        poses, net_poses = T.stage3_poses(cfg, posenet, batch, flows, depth) if "T_src_tgt" in batch else (None, None)
        for s in range(batch["images_src"].shape[1]):
            src = batch["images_src"][:, s]
            if poses is not None:
                T_pred.append(poses[s].cpu())
                T_true.append(batch["T_src_tgt"][:, s].cpu())
                if net_poses is not None:
                    T_net.append(net_poses[s].cpu())
            if "T_src_tgt" in batch and "depths_src" in batch:
                gt_flow, valid = gt_flow_pair(batch["depth_tgt"][0, 0].cpu(), batch["depths_src"][0, s, 0].cpu(),
                                              batch["K"][0].cpu(), batch["T_src_tgt"][0, s].cpu())
                tl = torch.from_numpy(textureless_mask(tgt[0].cpu())).view(1, 1, *tgt.shape[-2:])
                cands = {"dis": torch.from_numpy(dis_flow(tgt[0], src[0]))[None]}
                if flows is not None and cfg.supervision != "flow_gt":
                    cands["sfnet"] = flows[s].double().cpu()
                for name, f in cands.items():
                    flow_err[name]["all"].append(flow_epe(f, gt_flow, valid))
                    flow_err[name]["textured"].append(flow_epe(f, gt_flow, valid, ~tl))
                    flow_err[name]["textureless"].append(flow_epe(f, gt_flow, valid, tl))
        if save_vis and len(vis_rows) < 6:
            vis_rows.append((tgt[0].cpu(), depth[0, 0].cpu(), batch.get("depth_tgt")))
    result = {"name": cfg.name, "run": str(run), "images": len(cvs)}
    result["depth"] = mean_metrics(rows)
    result["depth_constant"] = mean_metrics(const_rows)
    result["depth_cv"] = float(np.mean(cvs)) if cvs else float("nan")
    result["collapsed"] = bool(result["depth_cv"] < ecfg.collapse_cv)
    result["protocol"] = (f"median scaling {'on' if ecfg.median_scaling else 'off'}, depth caps "
                          f"[{ecfg.min_depth}, {ecfg.max_depth}] m, crop {ecfg.crop}, "
                          f"{cfg.data.height}x{cfg.data.width}, {len(rows)} images, collapse when depth CV < "
                          f"{ecfg.collapse_cv}")
    result["flow"] = {
        name: {k: float(np.nanmean(v)) if v else float("nan") for k, v in errs.items()}
        for name, errs in flow_err.items() if errs["all"]
    }
    if T_pred:
        result["pose"] = pose_errors(torch.cat(T_pred), torch.cat(T_true))
        if T_net:  # pose.refine: the refined pose above, PoseNet's own here
            result["pose_posenet"] = pose_errors(torch.cat(T_net), torch.cat(T_true))
    if (run / "filter.json").exists():
        labels = pure_rotation_labels(T.build_dataset(cfg, root, "train"))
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


# ----------------------------------------------------------------------------------------------
# inference on a user's footage


def _frames(source: Path):
    """(name, RGB uint8 HxWx3) for each image in a folder (sorted) or each frame of a video."""
    import cv2

    if source.is_dir():
        files = sorted(p for p in source.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".ppm", ".bmp"))
        if not files:
            raise UserError(f"--input {source} holds no .png/.jpg/.ppm/.bmp images")
        for p in files:
            img = cv2.imread(str(p), cv2.IMREAD_COLOR)
            if img is None:
                log.warning("skipping unreadable image %s", p)
                continue
            yield p.stem, cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        return
    if not source.is_file():
        raise UserError(f"--input {source} is neither a folder of images nor a video file")
    cap = cv2.VideoCapture(str(source))
    if not cap.isOpened():
        raise UserError(f"--input {source}: OpenCV cannot open it as a video; give a folder of images or a video file")
    i = 0
    while True:
        ok, img = cap.read()
        if not ok:
            break
        yield f"{i:06d}", cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        i += 1


@torch.no_grad()
def predict(checkpoint: Path, source: Path, out: Path, scale: float | None = None, device: str = "auto") -> int:
    """Write depth for every frame: 16-bit PNG in millimetres and a colour-mapped PNG, and
    ``contact_sheet.png``, input | depth of a few evenly spaced frames."""
    import cv2

    import train as T
    from configs import saved_config
    from data.progress import progress
    from data.visualize import ContactSheet, depth_to_rgb

    ckpt = load_stage3_checkpoint(checkpoint)
    cfg = saved_config(ckpt["config"])
    dev = T.Runtime(device, single=True).device
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"--out {out} cannot be made a folder ({e.strerror}); pick another --out") from None
    depthnet, _ = T.build_depth_pose(cfg)
    depthnet.load_state_dict(ckpt["models"]["depth"])
    depthnet = depthnet.to(dev).eval()
    count = 0
    sheet = ContactSheet()
    for name, rgb in progress(_frames(source), desc="predict"):
        h, w = rgb.shape[:2]
        small = cv2.resize(rgb, (cfg.data.width, cfg.data.height), interpolation=cv2.INTER_AREA)
        x = torch.from_numpy(small).permute(2, 0, 1).float().div(255).unsqueeze(0).to(dev)
        d = depthnet(x)["depth"][0]
        d = torch.nn.functional.interpolate(d, (h, w), mode="bilinear", align_corners=False)[0, 0].cpu().numpy()
        d = d * (scale if scale else 1.0)
        mm = np.clip(np.round(d * 1000), 0, 65535).astype(np.uint16)
        cv2.imwrite(str(out / f"{name}_depth.png"), mm)
        cv2.imwrite(str(out / f"{name}_depth_color.png"), cv2.cvtColor(depth_to_rgb(d), cv2.COLOR_RGB2BGR))
        sheet.add(name, rgb, d)
        count += 1
    unit = {"mean": "the image's mean depth", "mean_disp": "the inverse of the image's mean inverse depth"}
    note = (f"depth in millimetres scaled by the user's factor {scale}" if scale else
            "depth up to an unknown scale (monocular model, scale-normalised): values are relative, "
            f"1000 = {unit[cfg.depth.normalize]}" if cfg.depth.normalize in unit else
            "depth in millimetres as the model predicts it (no normalisation; monocular: the scale is the training's)")
    if not count:
        raise UserError(f"--input {source}: no frame could be read (the warnings above say why)")
    sheet.save(out / "contact_sheet.png")
    sheet_note = f"contact_sheet.png: input | depth of frames {', '.join(sheet.names())}\n"
    (out / "README.txt").write_text(f"{count} frames from {source}\n{note}\n{sheet_note}")
    print(f"wrote {count} depth maps and contact_sheet.png to {out}: {note}")
    return 0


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
    a = p.parse_args(argv)
    if a.run is None and a.checkpoint is None:
        p.error("give --run RUN_DIR, or --checkpoint FILE --data DIR --dataset KIND")
    if a.out is not None and not a.out.parent.is_dir():
        raise UserError(f"--out {a.out}: its folder {a.out.parent} does not exist")
    run = a.run
    if run is None:
        run = _run_from_checkpoint(a.checkpoint, a.data, a.dataset)
    if not (run / "config.yaml").exists():
        raise UserError(f"--run {run} is not a run folder (no config.yaml); give the --out folder of train.py")
    result = evaluate_run(run, a.out, a.save_vis)
    print(markdown_table(result))
    return 0


def _run_from_checkpoint(checkpoint: Path, data: Path | None, dataset: str | None) -> Path:
    """A temporary run folder around a lone checkpoint, pointed at the given dataset."""
    import shutil
    import tempfile

    import yaml

    import train as T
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
        T.load_checkpoint(sib, cfg)  # refused here, with the user's file named, rather than its copy's
    run = Path(tempfile.mkdtemp(prefix="movingindoor_eval_"))
    (run / "config.yaml").write_text(yaml.safe_dump(to_dict(cfg)))
    shutil.copy(checkpoint, run / "stage3.pt")
    if sib.exists():
        shutil.copy(sib, run / "stage1.pt")
    return run


if __name__ == "__main__":
    sys.exit(main())
