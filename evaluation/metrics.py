"""Evaluation metrics: depth (NYUv2), flow end-point error, pose error, the pure-rotation filter's
precision and recall, and the markdown table of a result.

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

import numpy as np
import torch

from models.transforms import matrix_to_axis_angle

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
    trans_deg_axis: the reference for trans_deg, what the translation direction scores without
    looking at the images: one fixed axis for every pair (the principal axis of the true directions),
    each pair given its true sign along it. A pose whose trans_deg is not below it has learned the
    sign of the motion and little of its direction.
    rot_gain: the least-squares gain of the predicted rotation vectors (axis-angle) on the true ones,
    sum(w_pred . w_gt) / sum(|w_gt|^2): 1 for rotations of the right size, under 1 for a pose that
    turns too little. rot_deg_still: rot_deg over the pure-rotation pairs alone (where the
    translation cannot take the rotation's place); both only where the pairs have them.
    """
    T_pred, T_gt = T_pred.double(), T_gt.double()
    R = T_pred[:, :3, :3].transpose(1, 2) @ T_gt[:, :3, :3]
    cos = ((R.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1)
    rot = torch.rad2deg(torch.acos(cos))
    tp, tg = T_pred[:, :3, 3], T_gt[:, :3, 3]
    moving = tg.norm(dim=1) > 1e-3
    out = {"rot_deg": float(rot.mean()), "pairs": int(len(rot))}
    wp, wg = matrix_to_axis_angle(T_pred[:, :3, :3]), matrix_to_axis_angle(T_gt[:, :3, :3])
    if float((wg * wg).sum()) > 0:
        out["rot_gain"] = float((wp * wg).sum() / (wg * wg).sum())
    if not moving.all():
        out["rot_deg_still"] = float(rot[~moving].mean())
    if moving.any():
        tp, tg = tp[moving], tg[moving]
        cos_t = (tp * tg).sum(1) / (tp.norm(dim=1) * tg.norm(dim=1)).clamp(min=1e-12)
        s = (tp * tg).sum() / (tp * tp).sum().clamp(min=1e-12)
        out["trans_deg"] = float(torch.rad2deg(torch.acos(cos_t.clamp(-1, 1))).mean())
        out["trans_rel"] = float(((s * tp - tg).norm(dim=1) / tg.norm(dim=1)).mean())
        dirs = tg / tg.norm(dim=1, keepdim=True)
        axis = torch.linalg.svd(dirs, full_matrices=False).Vh[0]
        out["trans_deg_axis"] = float(torch.rad2deg(torch.acos((dirs @ axis).abs().clamp(max=1))).mean())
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

