"""The networks built from the config and what they compute on a batch: SF-Net's flows, the teacher
flow that supervises stage 3, the poses stage 3 trains with, DepthNet's depths at full resolution.
Training and evaluation both use them."""
from __future__ import annotations

import math

import torch

from configs import Config
from models.losses import near_seeds


def build_sfnet(cfg: Config):
    from models.sfnet import SFNet

    return SFNet(
        base_channels=cfg.sfnet.base_channels,
        propagation=cfg.supervision != "flow_noprop",
        cspn_steps=cfg.sfnet.cspn_steps,
        seed_fill=cfg.sfnet.seed_fill,
        fill_base=cfg.sfnet.fill_base,
        ops=cfg.ops,
    )


def build_depth_pose(cfg: Config):
    from models.depthnet import DepthNet
    from models.posenet import PoseNet

    depth = DepthNet(
        num_layers=cfg.depth.num_layers,
        min_depth=cfg.depth.min_depth,
        max_depth=cfg.depth.max_depth,
        normalize=cfg.depth.normalize,
        pretrained_path=cfg.depth.pretrained_path or None,
        encoder_width=cfg.depth.encoder_width,
        decoder_channels=cfg.depth.decoder_channels,
        center_logits=cfg.depth.center_logits,
        coords=cfg.depth.coords,
        scales=cfg.depth.scales,
        prior=tuple(cfg.depth.prior) or None,
        norm=cfg.depth.norm,
    )
    pose = PoseNet(input=cfg.pose.input, base_channels=cfg.pose.base_channels, flow_scale=cfg.pose.flow_scale,
                   pose_scale=cfg.pose.pose_scale)
    return depth, pose


def _stack_sources(batch: dict, name: str) -> torch.Tensor | None:
    """(B, S, ...) -> (S*B, ...), source-major."""
    if name not in batch:
        return None
    x = batch[name]
    return x.transpose(0, 1).reshape(-1, *x.shape[2:])


def sfnet_flows(sfnet, batch: dict) -> list[torch.Tensor]:
    """SF-Net's flow_tgt_src for each source of the batch, from one forward over all sources
    (one forward per step also keeps DistributedDataParallel's reducer simple)."""
    S = batch["images_src"].shape[1]
    tgt = batch["image_tgt"].repeat(S, 1, 1, 1)
    flow = sfnet(tgt, _stack_sources(batch, "images_src"), _stack_sources(batch, "seeds"),
                 _stack_sources(batch, "seed_mask"))["flow"]
    return list(flow.chunk(S))


def teacher_flows(cfg, ops, sfnet, batch: dict) -> tuple[list[torch.Tensor] | None, list[torch.Tensor] | None]:
    """The flow_tgt_src per source that supervises stage 3 and feeds F-PoseNet, and where it is
    defined: SF-Net's (no gradient; defined everywhere, masks None; with ``loss.teacher_fb`` where it
    passes the forward-backward test), or with ``supervision: flow_gt``
    (a diagnostic) the rigid flow of the ground-truth depth and pose, defined where the depth is
    (> 0; a hole would backproject to the camera centre), zero elsewhere. (None, None) when there
    is neither."""
    if cfg.supervision == "flow_gt":
        missing = [k for k in ("depth_tgt", "T_src_tgt") if k not in batch]
        if missing:
            raise ValueError(f"supervision: flow_gt needs a dataset with ground-truth depth and poses; the "
                             f"batch has no {', '.join(missing)}")
        valid = (batch["depth_tgt"] > 0).to(batch["depth_tgt"].dtype)
        S = batch["images_src"].shape[1]
        flows = [ops.rigid_flow(batch["depth_tgt"], batch["K"], batch["T_src_tgt"][:, s])[0].detach() * valid
                 for s in range(S)]
        return flows, [valid] * S
    if sfnet is None:
        return None, None
    with torch.no_grad():
        flows = [f.detach() for f in sfnet_flows(sfnet, batch)]
        if not cfg.loss.teacher_fb:
            return flows, teacher_masks(cfg, flows, None)
        fb = [forward_backward_mask(ops, f, b) for f, b in zip(flows, sfnet_backward_flows(sfnet, batch))]
        return flows, teacher_masks(cfg, flows, fb)


PAIR_OUT = 0.01  # teacher_in_view: the share of a pair's pixels beyond the margin that drops the pair


def teacher_in_view(flow: torch.Tensor, margin: float | None = None) -> torch.Tensor:
    """(B, 1, H, W) in ``flow``'s dtype: 1 where the flow_tgt_src (B, 2, H, W) is finite and takes the pixel p
    to p + F(p) within ``margin`` px of the source image, [-m, W - 1 + m] x [-m, H - 1 + m], else 0
    (``loss.teacher_in_view``). ``margin`` None: a quarter of the image's larger side, so a border pixel that
    moves out of view keeps its flow; 0 over the whole pair where more than 1 % of its pixels are beyond
    that (``PAIR_OUT``). SF-Net's fill of a pair's few seeds can throw a homography thousands
    of pixels off, and one such pixel sets the berHu threshold (a share of the largest residual) and pulls
    the flow's pose and its length."""
    if flow.dim() != 4 or flow.shape[1] != 2:
        raise ValueError(f"flow must be (B, 2, H, W); got {tuple(flow.shape)}")
    H, W = flow.shape[-2:]
    m = max(H, W) / 4 if margin is None else float(margin)
    if not m >= 0:
        raise ValueError(f"margin must be >= 0 px or None; got {margin}")
    ys, xs = torch.meshgrid(torch.arange(H, device=flow.device, dtype=flow.dtype),
                            torch.arange(W, device=flow.device, dtype=flow.dtype), indexing="ij")
    qx, qy = xs + flow[:, 0], ys + flow[:, 1]  # a NaN compares False: out
    inside = ((qx >= -m) & (qx <= W - 1 + m) & (qy >= -m) & (qy <= H - 1 + m)).unsqueeze(1)
    # a pair with more than PAIR_OUT of its pixels beyond the margin is thrown off as a whole: its flow
    # inside the margin is the same homography's, and its length fit given the depth lands 10-100 x off
    pair_ok = inside.flatten(1).to(flow.dtype).mean(1) >= 1 - PAIR_OUT
    return (inside & pair_ok[:, None, None, None]).to(flow.dtype)


def teacher_masks(cfg, flows: list[torch.Tensor], valid: list[torch.Tensor] | None) -> list[torch.Tensor] | None:
    """Per source, where SF-Net's flow counts: ``valid`` (None = everywhere) and, with ``loss.teacher_in_view``,
    where :func:`teacher_in_view` holds."""
    if not cfg.loss.teacher_in_view:
        return valid
    inside = [teacher_in_view(f) for f in flows]
    return inside if valid is None else [v * m for v, m in zip(valid, inside)]


def distilled_pairs(cfg, T: torch.Tensor) -> torch.Tensor | None:
    """(B,) bool: the pairs whose stage-3 pose ``T`` (B, 4, 4) PoseNet is distilled towards. With
    ``loss.teacher_in_view`` not those the flow's fits dropped (their pose has no translation: the flow said
    nothing right of them, and a zero translation taught PoseNet's direction 26 -> 47-57 deg off on quick);
    None (all) without it."""
    return T[:, :3, 3].abs().amax(1) > 0 if cfg.loss.teacher_in_view else None


def _flow_valid(cfg, flow: torch.Tensor) -> torch.Tensor | None:
    """Where the pose fits from the teacher ``flow`` count: :func:`teacher_in_view` with ``loss.teacher_in_view``,
    else everywhere (None)."""
    return teacher_in_view(flow) if cfg.loss.teacher_in_view else None


def backward_seeds(seeds: torch.Tensor, seed_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The seeds of the reversed pair (flow_src_tgt) from those of a pair (flow_tgt_src, (B, 2, H, W) and
    (B, 1, H, W)): a seed f at target pixel p becomes -f at the source pixel nearest p + f; seeds landing
    outside the image are dropped, and where several land on one pixel the first in row-major order of
    p wins (deterministic)."""
    B, _, H, W = seeds.shape
    b, y, x = (seed_mask[:, 0] > 0.5).nonzero(as_tuple=True)
    f = seeds[b, :, y, x]
    xs, ys = torch.round(x.to(f.dtype) + f[:, 0]), torch.round(y.to(f.dtype) + f[:, 1])
    inside = torch.isfinite(f).all(1) & (xs >= 0) & (xs <= W - 1) & (ys >= 0) & (ys <= H - 1)
    b, y, x, f, xs, ys = b[inside], y[inside], x[inside], f[inside], xs[inside].long(), ys[inside].long()
    dst = (b * H + ys) * W + xs
    src = (b * H + y) * W + x
    first = torch.full((B * H * W,), B * H * W, dtype=torch.long, device=seeds.device)
    first = first.scatter_reduce(0, dst, src, "amin")
    win = first[dst] == src
    out = torch.zeros(B * H * W, 2, dtype=seeds.dtype, device=seeds.device)
    mask = torch.zeros(B * H * W, dtype=seed_mask.dtype, device=seed_mask.device)
    out[dst[win]] = -f[win]
    mask[dst[win]] = 1
    return out.view(B, H, W, 2).permute(0, 3, 1, 2).contiguous(), mask.view(B, 1, H, W)


def sfnet_backward_flows(sfnet, batch: dict) -> list[torch.Tensor]:
    """SF-Net's flow_src_tgt for each source of the batch: the reversed pairs, with the seeds reversed
    (:func:`backward_seeds`)."""
    S = batch["images_src"].shape[1]
    tgt = batch["image_tgt"].repeat(S, 1, 1, 1)
    seeds, mask = _stack_sources(batch, "seeds"), _stack_sources(batch, "seed_mask")
    if seeds is not None:  # (SF-Net without propagation takes none)
        seeds, mask = backward_seeds(seeds, mask)
    return list(sfnet(_stack_sources(batch, "images_src"), tgt, seeds, mask)["flow"].chunk(S))


FB_ALPHA = (0.01, 0.5)  # UnFlow's (Meister et al. 2018) forward-backward test: |f + b|^2 < a1 (|f|^2 + |b|^2) + a2


def forward_backward_mask(ops, fwd: torch.Tensor, bwd: torch.Tensor, alpha=FB_ALPHA) -> torch.Tensor:
    """(B, 1, H, W): 1 where the flow_tgt_src ``fwd`` and the flow_src_tgt ``bwd`` (each (B, 2, H, W))
    agree, the backward flow read at p + fwd(p) by bilinear sampling, and p + fwd(p) is inside the
    image; 0 elsewhere (an occlusion, or a flow the teacher is unsure of)."""
    back, inside = ops.bilinear_warp(bwd, fwd, "border")
    diff = (fwd + back).square().sum(1, keepdim=True)
    mag = fwd.square().sum(1, keepdim=True) + back.square().sum(1, keepdim=True)
    return ((diff < alpha[0] * mag + alpha[1]) & (inside > 0.5)).to(fwd.dtype)


def flow_loss_mask(cfg, batch: dict, valid: list[torch.Tensor] | None) -> list[torch.Tensor] | None:
    """Per source, where the stage-3 berHu term counts: where the teacher is defined (``valid``; None =
    everywhere) and, with ``loss.flow_seed_radius`` > 0, within that many px of one of the pair's seeds."""
    radius = cfg.loss.flow_seed_radius
    if radius <= 0:
        return valid
    if "seed_mask" not in batch:
        raise ValueError("loss.flow_seed_radius > 0 needs the batch's seed_mask (B, S, 1, H, W); it has none")
    near = [near_seeds(batch["seed_mask"][:, s], radius) for s in range(batch["seed_mask"].shape[1])]
    return near if valid is None else [v * n for v, n in zip(valid, near)]


def seeded_pairs(batch: dict, min_seeds: int, masks: list[torch.Tensor] | None) -> list[torch.Tensor]:
    """``masks`` (per source, (B, 1, H, W); None = everywhere) with every pair that has fewer than
    ``min_seeds`` seeds zeroed (``loss.min_seeds``): where SIFT finds next to nothing (a textureless
    room), SF-Net's flow is its fill of a few matches or none, zero or a homography thrown far off, and a
    teacher there teaches a wrong motion. Float masks, (B, 1, H, W) each."""
    if "seed_mask" not in batch:
        raise ValueError("loss.min_seeds > 0 needs the batch's seed_mask (B, S, 1, H, W); it has none")
    seed_mask = batch["seed_mask"]
    out = []
    for s in range(seed_mask.shape[1]):
        m = seed_mask[:, s]
        enough = ((m > 0.5).flatten(1).sum(1) >= min_seeds).to(m.dtype)[:, None, None, None]
        out.append(enough.expand_as(m) if masks is None else masks[s] * enough)
    return out


def source_poses(posenet, batch: dict, flows: list[torch.Tensor] | None) -> list[torch.Tensor]:
    """PoseNet's T_src_tgt (B, 4, 4) for each source, from one forward over all sources."""
    S = batch["images_src"].shape[1]
    tgt = batch["image_tgt"].repeat(S, 1, 1, 1)
    flow = torch.cat(flows) if flows is not None else None
    return list(posenet(tgt, _stack_sources(batch, "images_src"), flow)["T_src_tgt"].chunk(S))


def true_poses(batch: dict, normalize: str, rotation_error_deg: float = 0.0,
               length_error: float = 0.0) -> list[torch.Tensor]:
    """The ground-truth T_src_tgt per source with its translation in the units of DepthNet's
    normalised depth (a diagnostic, ``pose.source: gt``): a depth proportional to the truth z is
    normalised to z * mean(1/z) (``mean_disp``) or z / mean(z) (``mean``), so the translation is
    scaled by the same factor, taken over the pixels with depth, and the rigid flow is the true one.
    ``rotation_error_deg`` / ``length_error``: each pose perturbed as :func:`_perturbed_pose` says."""
    for k in ("depth_tgt", "T_src_tgt"):
        if k not in batch:
            raise ValueError(f"pose.source: gt needs a dataset with ground-truth depth and poses; the batch has no {k}")
    depth = batch["depth_tgt"]
    valid = (depth > 0).to(depth.dtype)
    n = valid.sum(dim=(1, 2, 3)).clamp(min=1)
    if normalize == "mean_disp":
        scale = (valid / depth.clamp(min=1e-6)).sum(dim=(1, 2, 3)) / n
    elif normalize == "mean":
        scale = n / (depth * valid).sum(dim=(1, 2, 3)).clamp(min=1e-6)
    else:
        scale = torch.ones_like(n)
    out = []
    for s in range(batch["T_src_tgt"].shape[1]):
        T = batch["T_src_tgt"][:, s].clone()
        T[:, :3, 3] = T[:, :3, 3] * scale[:, None]
        if rotation_error_deg > 0 or length_error > 0:
            T = _perturbed_pose(batch, s, T, depth * scale[:, None, None, None], valid, rotation_error_deg, length_error)
        out.append(T)
    return out


def _perturbed_pose(batch: dict, s: int, T: torch.Tensor, depth: torch.Tensor, valid: torch.Tensor,
                    rotation_error_deg: float, length_error: float) -> torch.Tensor:
    """The true poses ``T`` (B, 4, 4) of source ``s`` in the units of the normalised true ``depth``, each
    turned by ``rotation_error_deg`` about an axis drawn from its sample's key and source (the same at
    every epoch), its translation then refit to the true rigid flow given the depth (the error a fit of
    the flow with that rotation error makes), and its length times exp(N(0, ``length_error``^2)), drawn
    the same way. A diagnostic (``pose.gt_error_deg``, ``pose.gt_length_error``)."""
    import zlib

    import kernels
    from models.pose_solver import solve_pose
    from models.transforms import axis_angle_to_matrix

    keys = batch.get("key")
    if keys is None:
        raise ValueError("pose.gt_error_deg / pose.gt_length_error draw each error from the sample's key; "
                         "the batch has no 'key'")
    axes, lengths = [], []
    for key in keys:
        g = torch.Generator().manual_seed(zlib.crc32(f"{key}/{s}".encode()))
        v = torch.randn(3, generator=g, dtype=torch.float64)
        axes.append(v / v.norm() * math.radians(rotation_error_deg))
        lengths.append(math.exp(length_error * float(torch.randn((), generator=g, dtype=torch.float64))))
    T_err = T.clone()
    if rotation_error_deg > 0:
        R = axis_angle_to_matrix(torch.stack(axes).to(T.device, T.dtype))
        T_err[:, :3, :3] = R @ T[:, :3, :3]
        flow = kernels.ops("torch").rigid_flow(depth, batch["K"].to(T.dtype), T)[0]
        T_err = solve_pose(depth, flow, batch["K"].to(T.dtype), T_err, valid=valid, iters=3, dof="translation")
    T_err[:, :3, 3] = T_err[:, :3, 3] * torch.tensor(lengths, device=T.device, dtype=T.dtype)[:, None]
    return T_err.detach()


def flow_pose_fit(cfg: Config, K: torch.Tensor):
    """``fit(flow, rows)`` for :class:`training.caches.FlowPoseCache`: the pose the flow of the batch's ``rows`` implies
    (``pose.source: flow``), with a unit translation where its length is fitted given the depth at every
    step (``pose.flow_length: depth``), else with the length the flow's parallax implies."""
    from models.flow_pose import flow_pose

    length = "unit" if cfg.pose.flow_length == "depth" else "parallax"
    return lambda f, rows: flow_pose(f, K.index_select(0, rows), valid=_flow_valid(cfg, f), length=length)


def stage3_poses(cfg, posenet, batch: dict, flows: list[torch.Tensor] | None,
                 depth: torch.Tensor | None = None,
                 flow_pose_cache=None) -> tuple[list[torch.Tensor], list[torch.Tensor] | None]:
    """The T_src_tgt per source that stage 3 trains with, and PoseNet's own where they differ:
    PoseNet's pose; the pose the teacher flow implies by geometry, its translation's length fitted
    given ``depth`` (``pose.source: flow``, models/flow_pose.py; ``flow_pose_cache`` keeps each sample's
    fit); the truth (``pose.source: gt``, a diagnostic); the true rotation with the teacher flow's
    translation given it (``pose.source: gt_rotation``, a diagnostic); with ``pose.refine`` > 0 the
    net's or the flow's pose refined by Gauss-Newton to fit the teacher flow given ``depth``
    (models/pose_solver.py); with ``pose.photo_refine`` > 0 the rotation (``pose.photo_keep``: rotation)
    or the rotation and direction (direction) that align the images given ``depth`` (models/photo_pose.py),
    the rest from the teacher flow, the length given ``depth``. With ``loss.teacher_in_view`` the fits to the
    flow use only where :func:`teacher_in_view` holds (a pair thrown off gets no translation). A pose from
    the flow is a constant for the losses, and PoseNet learns it by distillation (``loss.pose_distill``).
    Returns (poses, PoseNet's poses or None)."""
    if cfg.pose.source == "gt":
        return true_poses(batch, cfg.depth.normalize, cfg.pose.gt_error_deg, cfg.pose.gt_length_error), None
    poses = source_poses(posenet, batch, flows)
    if cfg.pose.source == "gt_rotation":
        # A diagnostic: the true rotation with the translation the teacher flow implies given it
        # (epipolar, in units of the mean inverse depth), both constants; PoseNet learns them by distillation.
        if flows is None or "T_src_tgt" not in batch:
            raise ValueError("pose.source: gt_rotation needs a teacher flow and the true poses (T_src_tgt)")
        true = [batch["T_src_tgt"][:, s].to(P.dtype) for s, P in enumerate(poses)]
        return _with_flow_translation(true, flows, batch["K"]), poses
    if cfg.pose.translation == "flow":
        # PoseNet's rotation (differentiable, so the losses teach it) with the translation the teacher
        # flow implies given that rotation (epipolar, no depth; in units of the mean inverse depth):
        # a constant that PoseNet learns by distillation.
        if flows is None:
            raise ValueError("pose.translation: flow needs a teacher flow (a flow-supervised run)")
        return _with_flow_translation(poses, flows, batch["K"]), poses
    if cfg.pose.source == "net" and cfg.pose.refine <= 0:
        return poses, None
    if flows is None or depth is None:
        raise ValueError(f"pose.source: {cfg.pose.source} with pose.refine {cfg.pose.refine} needs a teacher flow "
                         "and the depth (a flow-supervised run)")
    from models.flow_pose import flow_length, flow_pose
    from models.pose_solver import solve_pose

    depth = depth.detach()
    # The fits run once on all sources together, stacked along the batch (S * B rows, source by source):
    # every fit is per row, and one call instead of one per source halves the step's small launches.
    S = len(flows)
    flow = torch.cat(flows)
    valid = _flow_valid(cfg, flow)  # where the fits count (per row, so once on the stack), once per step
    K, depth = (t.repeat(S, *([1] * (t.ndim - 1))) for t in (batch["K"], depth))  # the target's, once per source
    by_depth = cfg.pose.flow_length == "depth"
    if cfg.pose.source == "flow" and flow_pose_cache is not None:
        # The rotation and direction need no depth: each sample's are fitted once; the length given the
        # depth (pose.flow_length depth) at every step.
        T = torch.cat(flow_pose_cache(batch, flows, flow_pose_fit(cfg, batch["K"])))
        if by_depth:
            T = flow_length(flow, K, depth, T, valid)
    elif cfg.pose.source == "flow":
        T = flow_pose(flow, K, depth if by_depth else None, valid, length="parallax")
    else:
        T = torch.cat([P.detach() for P in poses])
    if cfg.pose.photo_refine > 0:
        # The rotation (pose.photo_keep rotation) or the rotation and direction (direction) from aligning
        # the images given the depth (models/photo_pose.py); the rest from the teacher flow, the length
        # given the depth (the whole aligned pose, its length too, made the depth worse: RESULTS.md).
        from models.photo_pose import photo_refine

        T = photo_refine(T, depth, K, batch["image_tgt"].repeat(S, 1, 1, 1), _stack_sources(batch, "images_src"),
                         cfg.pose.photo_refine)
        if cfg.pose.photo_keep == "rotation":
            T = flow_pose(flow, K, valid=valid, rotation=T[:, :3, :3].to(flow.dtype))
        T = flow_length(flow, K, depth, T.to(flow.dtype), valid)
    if cfg.pose.refine > 0:
        T = solve_pose(depth, flow, K, T, valid=valid, iters=cfg.pose.refine, dof=cfg.pose.refine_dof)
    init = list(T.chunk(S))
    if cfg.pose.refine > 0 and cfg.pose.refine_dof == "translation" and cfg.pose.source == "net":
        # PoseNet's rotation (the solve kept it) stays differentiable, so the losses still teach it;
        # the fitted translation is a constant, which PoseNet learns by distillation.
        init = [_rotation_with_translation(P, T) for P, T in zip(poses, init)]
    return init, poses


def _with_flow_translation(poses: list[torch.Tensor], flows: list[torch.Tensor], K: torch.Tensor) -> list[torch.Tensor]:
    """Per source, ``poses``' rotation (and its gradient) with the translation the teacher flow implies
    given that rotation (epipolar, no depth; in units of the mean inverse depth), a constant."""
    from models.flow_pose import flow_pose

    fitted = [flow_pose(f.detach(), K, rotation=P[:, :3, :3].detach(), length="parallax").to(P.dtype)
              for f, P in zip(flows, poses)]
    return [_rotation_with_translation(P, T) for P, T in zip(poses, fitted)]


def _rotation_with_translation(R_from: torch.Tensor, t_from: torch.Tensor) -> torch.Tensor:
    """(B, 4, 4) poses with the rotation (and its gradient) of ``R_from`` and the translation of ``t_from``."""
    return torch.cat([torch.cat([R_from[:, :3, :3], t_from[:, :3, 3:]], 2), R_from[:, 3:]], 1)


def full_res_depths(out: dict, size) -> list[torch.Tensor]:
    return [
        d if tuple(d.shape[-2:]) == tuple(size) else torch.nn.functional.interpolate(d, size, mode="bilinear", align_corners=False)
        for d in out["depth"]
    ]

