"""The paper's training objectives, written as named stages over an op set (``kernels.ops(...)``).

Stage 1 (SF-Net):      L = L_ph + lambda_s * L_smooth                                  (paper eq. 10-12)
Stage 3 (Depth+Pose):  L = l1 L_flow + l2 L_ph + l3 L_s_depth + l4 L_s_normal           (paper eq. 13-14)

L_ph is the per-pixel minimum over the source views of alpha * SSIM + (1 - alpha) * L1 (monodepth2's
"per-pixel minimum"); L_flow is the berHu norm of the rigid flow minus SF-Net's flow; the
smoothness terms are edge-aware (weighted by exp(-|grad I|)). Flow smoothness is taken on flow
divided by the image size so that its weight does not depend on the resolution.
"""
from __future__ import annotations

import math
from types import SimpleNamespace

import torch
import torch.nn.functional as F

from .layers import xy_constant
from .pose_solver import solve_pose


def photometric_min(
    ops: SimpleNamespace, image_tgt: torch.Tensor, warped: list[torch.Tensor], alpha: float
) -> torch.Tensor:
    """Per-pixel minimum over sources of the photometric error, (B, 1, H, W)."""
    errors = torch.cat([ops.photometric_error(image_tgt, w, alpha) for w in warped], dim=1)
    return errors.min(dim=1, keepdim=True).values


def sfnet_loss(
    ops: SimpleNamespace,
    image_tgt: torch.Tensor,
    images_src: list[torch.Tensor],
    flows: list[torch.Tensor],
    ssim_alpha: float,
    smooth_weight: float,
) -> dict[str, torch.Tensor]:
    """Stage-1 loss of SF-Net from its flows ``flow_tgt_src`` for each source (B, 2, H, W)."""
    H, W = image_tgt.shape[-2:]
    warped = [ops.bilinear_warp(src, flow, "border")[0] for src, flow in zip(images_src, flows)]
    photo = photometric_min(ops, image_tgt, warped, ssim_alpha).mean()
    scale = xy_constant(W, H, image_tgt)
    smooth = sum(ops.edge_aware_smoothness(f / scale, image_tgt) for f in flows) / len(flows)
    total = photo + smooth_weight * smooth
    return {"loss": total, "photo": photo.detach(), "smooth": smooth.detach()}


def depth_pose_loss(
    ops: SimpleNamespace,
    image_tgt: torch.Tensor,
    images_src: list[torch.Tensor],
    depths: list[torch.Tensor],
    T_src_tgt: list[torch.Tensor],
    K: torch.Tensor,
    teacher_flows: list[torch.Tensor] | None,
    weights,
    teacher_valid: list[torch.Tensor] | None = None,
    depth_valid: list[torch.Tensor] | None = None,
) -> dict[str, torch.Tensor]:
    """Stage-3 loss over the depth scales (each upsampled to full resolution) and sources.

    Args:
        depths: per scale, (B, 1, H, W) depth at full resolution.
        T_src_tgt: per source, (B, 4, 4).
        K: (B, 3, 3) intrinsics at full resolution.
        teacher_flows: per source, SF-Net's flow (B, 2, H, W), or None for photometric-only training.
        weights: a LossConfig (flow, photo, depth_smooth, normal_smooth, ssim_alpha, berhu_threshold).
        teacher_valid: per source, (B, 1, H, W) where the teacher's flow is defined (> 0.5), or None
            (everywhere).
        depth_valid: per source, a mask for the flow term's gradient to the depth, or None (the same
            term moves depth and pose). Given, the term is split: berHu with the depth held fixed over
            ``teacher_valid`` (it moves the pose) plus berHu with the pose held fixed over ``depth_valid``.
            With ``weights.depth_pose_fit`` rotation, length or all the term is split the same way, and the
            depth's half uses each pose refit to the teacher flow given the full-resolution depth
            (models/pose_solver.py, kept for every scale), so an error of the pose bends the depth less.
    """
    K_inv = torch.linalg.inv_ex(K).inverse  # inv_ex: no host sync, so the step can be graph-captured
    identity = None  # automask: the error of the unwarped sources (monodepth2's auto-masking)
    if weights.photo > 0 and weights.automask:
        with torch.no_grad():
            identity = photometric_min(ops, image_tgt, images_src, weights.ssim_alpha)
    terms = {"flow": 0.0, "photo": 0.0, "depth_smooth": 0.0, "normal_smooth": 0.0}
    depth_poses = None  # the poses of the depth's flow term (weights.depth_pose_fit), kept for every scale
    for depth in depths:
        rigid = [ops.rigid_flow(depth, K, T)[0] for T in T_src_tgt]
        if teacher_flows is not None and weights.flow > 0:
            # flow_to_pose false: the flow term moves the depth only, the pose follows the photometric term
            none = [None] * len(rigid)
            if depth_valid is None and weights.depth_pose_fit == "none":
                flow_rigid = rigid if weights.flow_to_pose else [ops.rigid_flow(depth, K, T.detach())[0] for T in T_src_tgt]
                pairs = [(flow_rigid, teacher_valid or none)]
            else:  # the pose's gradient over teacher_valid, the depth's over depth_valid
                depth_masks = depth_valid if depth_valid is not None else (teacher_valid or none)
                if depth_poses is None:  # PoseNet's, or refit to the teacher given the full-resolution depth
                    depth_poses = [T.detach() for T in T_src_tgt] if weights.depth_pose_fit == "none" else [
                        solve_pose(depth.detach(), f, K, T.detach(), valid=v, iters=2,
                                   damping=weights.depth_pose_fit_damping, dof=weights.depth_pose_fit)
                        for T, f, v in zip(T_src_tgt, teacher_flows, depth_masks)]
                pairs = [([ops.rigid_flow(depth, K, T)[0] for T in depth_poses], depth_masks)]
                if weights.flow_to_pose:
                    pairs.append(([ops.rigid_flow(depth.detach(), K, T)[0] for T in T_src_tgt], teacher_valid or none))
            for flow_rigid, masks in pairs:
                terms["flow"] = terms["flow"] + sum(
                    ops.berhu(r, f, v, weights.berhu_threshold) for r, f, v in zip(flow_rigid, teacher_flows, masks)
                ) / len(rigid)
        if weights.photo > 0:
            warped = [ops.bilinear_warp(src, r, "border")[0] for src, r in zip(images_src, rigid)]
            photo = photometric_min(ops, image_tgt, warped, weights.ssim_alpha)
            if identity is not None:  # a pixel counts where the warp explains it better than no motion does
                photo = photo * (photo.detach() < identity).to(photo.dtype)
            terms["photo"] = terms["photo"] + photo.mean()
        norm_depth = depth / depth.mean(dim=(2, 3), keepdim=True)
        terms["depth_smooth"] = terms["depth_smooth"] + ops.edge_aware_smoothness(norm_depth, image_tgt)
        if weights.normal_smooth > 0:
            normals = ops.depth_normals(depth, K_inv)
            terms["normal_smooth"] = terms["normal_smooth"] + ops.edge_aware_smoothness(normals, image_tgt)
    n = len(depths)
    terms = {k: (v / n if torch.is_tensor(v) else torch.zeros((), device=image_tgt.device)) for k, v in terms.items()}
    total = (
        weights.flow * terms["flow"]
        + weights.photo * terms["photo"]
        + weights.depth_smooth * terms["depth_smooth"]
        + weights.normal_smooth * terms["normal_smooth"]
    )
    out = {k: v.detach() for k, v in terms.items()}
    out["loss"] = total
    return out


def near_seeds(seed_mask: torch.Tensor, radius: float) -> torch.Tensor:
    """1 where a seed (``seed_mask`` > 0.5, (B, 1, H, W)) lies within ``radius`` px (Euclidean) of the
    pixel, else 0: where SF-Net's flow is its matches' rather than its fill's (``loss.flow_seed_radius``)."""
    if seed_mask.dim() != 4 or seed_mask.shape[1] != 1:
        raise ValueError(f"seed_mask must be (B, 1, H, W), got {tuple(seed_mask.shape)}")
    if not radius >= 0:
        raise ValueError(f"radius must be >= 0, got {radius}")
    H, W = seed_mask.shape[-2:]
    r = min(int(math.floor(radius)), H + W)  # no pixel is further than H + W from another
    offs = torch.arange(-r, r + 1, device=seed_mask.device, dtype=seed_mask.dtype)
    disk = ((offs[:, None] ** 2 + offs[None, :] ** 2) <= radius * radius).to(seed_mask.dtype)
    hits = F.conv2d((seed_mask > 0.5).to(seed_mask.dtype), disk[None, None], padding=r)
    return (hits > 0.5).to(seed_mask.dtype)


def pose_distance(T_pred: torch.Tensor, T_target: torch.Tensor, rotation_only: bool = False,
                  keep: torch.Tensor | None = None) -> torch.Tensor:
    """100 x the mean L1 distance of the (axis-angle, translation) 6-vectors of two (B, 4, 4) poses
    (x 100: PoseNet's outputs are 0.01 x its head's, so this is the distance in the head's units), or
    with ``rotation_only`` of their axis-angle 3-vectors alone; with ``keep`` (B,) bool, over the kept
    poses only (0 when none is). ``T_target`` is a constant (no gradient)."""
    from .transforms import mat_to_pose_vec

    w_p, t_p = mat_to_pose_vec(T_pred)
    w_t, t_t = mat_to_pose_vec(T_target.detach())
    d = (w_p - w_t).abs() if rotation_only else torch.cat([w_p - w_t, t_p - t_t], -1).abs()
    if keep is None:
        return 100.0 * d.mean()
    if keep.shape != (d.shape[0],) or keep.dtype != torch.bool:
        raise ValueError(f"keep must be a ({d.shape[0]},) bool tensor; got {tuple(keep.shape)} {keep.dtype}")
    return 100.0 * torch.where(keep[:, None], d, 0).sum() / (keep.sum() * d.shape[1]).clamp_min(1)  # no host sync


def depth_variation(depth: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Collapse statistic: per-image coefficient of variation std(d) / mean(d), averaged over the batch.

    A collapsed depth model (paper: "all the predictions of depth converge to a constant value")
    has a variation near 0; real indoor depth maps have 0.2-0.6. The threshold is
    ``eval.collapse_cv`` (0.05 by default).
    """
    d = depth.flatten(1)
    if valid is not None:
        m = valid.flatten(1).to(d.dtype)
        mean = (d * m).sum(1) / m.sum(1).clamp(min=1)
        var = (((d - mean[:, None]) ** 2) * m).sum(1) / m.sum(1).clamp(min=1)
        return (var.sqrt() / mean.clamp(min=1e-12)).mean()
    return (d.std(1) / d.mean(1).clamp(min=1e-12)).mean()
