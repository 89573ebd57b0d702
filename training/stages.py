"""Stage 1 (SF-Net on photometric loss with sparse seeds) and stage 3 (DepthNet + PoseNet, supervised
by the frozen SF-Net's flow), each a :class:`training.loop.Stage`, and the pictures they save."""
from __future__ import annotations

import contextlib
import logging
import time
from pathlib import Path

import torch

import kernels
from models.augment import color_jitter, flip_batch
from models.losses import depth_pose_loss, depth_variation, pose_distance, sfnet_loss
from models.flow_pose import flow_rotation
from training.datasets import to_device
from training.loop import Stage, infinite_batches, make_loader, unwrap
from training.caches import FlowPoseCache, TeacherCache, prefill_teacher
from training.networks import (build_depth_pose, build_sfnet, distilled_pairs, flow_loss_mask, full_res_depths,
                               seeded_pairs, sfnet_flows, source_poses, stage3_poses, teacher_flows)

log = logging.getLogger(__name__)


def stage1_sfnet(cfg, rt, run, train_set, metrics):
    ops = kernels.ops(cfg.ops)
    # The initialisation depends on the seed and the stage only, not on what drew before.
    torch.manual_seed(cfg.seed + 1)
    sfnet = rt.wrap(build_sfnet(cfg).to(rt.device))
    stage = Stage("stage1", {"sfnet": sfnet}, cfg.stage1, run, cfg, rt)
    stage.try_resume()

    def step(batch):
        src = [batch["images_src"][:, s] for s in range(batch["images_src"].shape[1])]
        return sfnet_loss(ops, batch["image_tgt"], src, sfnet_flows(sfnet, batch), cfg.loss.ssim_alpha, cfg.loss.sf_smooth)

    stage.train(make_loader(cfg, train_set, rt), step, metrics, vis_fn=lambda b, s: vis_flow(run, sfnet, b, s))
    sfnet = unwrap(sfnet).eval()
    for p in sfnet.parameters():
        p.requires_grad_(False)
    return sfnet


def stage3_depth_pose(cfg, rt, run, train_set, sfnet, metrics, rotations=None):
    """``rotations``: the samples the filter dropped; with ``loss.pure_rotation_pose`` > 0 each step also
    takes a batch of them, where PoseNet learns the rotation the teacher flow fits (flow_rotation; its
    translation is left free: a pull towards zero there shrinks every translation, measured), and
    DepthNet learns nothing (their depth is unobservable)."""
    ops = kernels.ops(cfg.ops)
    torch.manual_seed(cfg.seed + 3)  # as in stage 1: whether stage 1 and the filter ran or resumed
    depthnet, posenet = build_depth_pose(cfg)
    depthnet, posenet = rt.wrap(depthnet.to(rt.device)), rt.wrap(posenet.to(rt.device))
    stage = Stage("stage3", {"depth": depthnet, "pose": posenet}, cfg.stage3, run, cfg, rt,
                  warmup={"depth": cfg.stage3.depth_warmup})
    stage.try_resume()
    use_flow = cfg.supervision != "photometric"
    teacher = TeacherCache() if cfg.stage3.cache_teacher else (lambda *a: teacher_flows(*a))
    flow_poses = FlowPoseCache() if cfg.stage3.cache_teacher else None  # pose.source flow: each sample's fit once
    if flow_poses is not None and use_flow and cfg.pose.source == "flow" and cfg.stage3.steps > 0 and not stage.done:
        t0 = time.time()
        n = prefill_teacher(cfg, ops, sfnet, train_set, rt.device, teacher, flow_poses)
        if n:
            log.info("stage 3: the teacher's flows and the poses they imply for %d samples in %.1f s", n, time.time() - t0)
    rotation_batches = None
    if rotations is not None and cfg.loss.pure_rotation_pose > 0:
        if len(rotations) < cfg.data.batch_size:
            log.warning("loss.pure_rotation_pose: the filter dropped %d samples, fewer than one batch of %d; "
                        "PoseNet learns from the kept ones alone", len(rotations), cfg.data.batch_size)
        else:
            # Its own order, a function of (seed, step) as the main loader's, so a resumed run sees the same.
            rotation_batches = infinite_batches(make_loader(cfg, rotations, rt), stage.step, cfg.seed + 7)

    def rotation_term(batch):
        flows, valid = teacher(cfg, ops, sfnet, batch)
        if cfg.augment.flip:
            batch, flows, valid = flip_batch(batch, flows, valid)
        net = source_poses(posenet, batch, flows if cfg.pose.input == "flow" else None)
        valid = valid if valid is not None else [None] * len(flows)
        return sum(pose_distance(P, flow_rotation(f.detach(), batch["K"], v), rotation_only=True)
                   for P, f, v in zip(net, flows, valid)) / len(net)

    def step(batch):
        flows, valid = teacher(cfg, ops, sfnet, batch)
        if cfg.augment.flip:
            batch, flows, valid = flip_batch(batch, flows, valid)
        fb_share = torch.stack([v.mean() for v in valid]).mean() if cfg.loss.teacher_fb else None
        depth_valid = None  # flow_seed_scope depth: the pose's term over valid, the depth's near the seeds
        if use_flow and cfg.loss.flow_seed_radius > 0:
            near = flow_loss_mask(cfg, batch, valid)
            valid, depth_valid = (valid, near) if cfg.loss.flow_seed_scope == "depth" else (near, None)
        seeded_share = None  # loss.min_seeds: the share of the batch's pairs whose berHu term counts
        if use_flow and cfg.loss.min_seeds > 0:
            valid = seeded_pairs(batch, cfg.loss.min_seeds, valid)
            depth_valid = None if depth_valid is None else seeded_pairs(batch, cfg.loss.min_seeds, depth_valid)
            seeded_share = torch.stack([v.flatten(1).amax(1) > 0 for v in seeded_pairs(batch, cfg.loss.min_seeds, None)]).float().mean()
        tgt = batch["image_tgt"]
        src = [batch["images_src"][:, s] for s in range(batch["images_src"].shape[1])]
        out = depthnet(color_jitter(tgt, cfg.augment.color))
        depths = full_res_depths(out, tgt.shape[-2:])
        poses, net_poses = stage3_poses(cfg, posenet, batch, flows, depths[0], flow_poses)
        losses = depth_pose_loss(ops, tgt, src, depths, poses, batch["K"], flows if use_flow else None, cfg.loss,
                                 valid if use_flow else None, depth_valid)
        if net_poses is not None:  # PoseNet learns the pose from the flow
            distill = sum(pose_distance(a, b, keep=distilled_pairs(cfg, b)) for a, b in zip(net_poses, poses)) / len(poses)
            losses["loss"] = losses["loss"] + cfg.loss.pose_distill * distill
            losses["pose_distill"] = distill.detach()
        if rotation_batches is not None:
            rot = rotation_term(to_device(next(rotation_batches), rt.device))
            losses["loss"] = losses["loss"] + cfg.loss.pure_rotation_pose * rot
            losses["pure_rotation_pose"] = rot.detach()
        if seeded_share is not None:
            losses["seeded_pairs"] = seeded_share
        if fb_share is not None:  # the share of pixels whose teacher flow passes the forward-backward test
            losses["teacher_fb"] = fb_share
        losses["depth_cv"] = depth_variation(depths[0].detach())
        # The shares of sigmoid disparities at the far end (< 0.01) and at the near end (> 0.99), where
        # their gradient vanishes: a depth that collapses there cannot come back (RESULTS.md section 0).
        disp = out["disp"][0].detach()
        losses["disp_low"] = (disp < 0.01).float().mean()
        losses["disp_high"] = (disp > 0.99).float().mean()
        return losses

    stage.train(make_loader(cfg, train_set, rt), step, metrics, vis_fn=lambda b, s: vis_depth(run, depthnet, b, s))
    return unwrap(depthnet).eval(), unwrap(posenet).eval()


@contextlib.contextmanager
def _picture_mode(model: torch.nn.Module):
    """``model`` unwrapped, in eval mode and without autograd, then back in its previous mode: a
    picture must not update BatchNorm's running statistics (nor need more than one image for them)."""
    model = unwrap(model)
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            yield model
    finally:
        model.train(was_training)


def vis_flow(run: Path, sfnet, batch, step):
    from data.visualize import flow_to_rgb, save_grid

    with _picture_mode(sfnet) as net:
        one = {k: v[:1] for k, v in batch.items() if k in ("image_tgt", "images_src", "seeds", "seed_mask")}
        flow = sfnet_flows(net, one)[0][0].float().cpu().numpy()
    img = batch["image_tgt"][0].float().cpu().permute(1, 2, 0).numpy()
    (run / "vis").mkdir(exist_ok=True)
    save_grid([[img, flow_to_rgb(flow)]], run / "vis" / f"stage1_{step:06d}.png")


def vis_depth(run: Path, depthnet, batch, step):
    from data.visualize import depth_to_rgb, save_grid

    with _picture_mode(depthnet) as net:
        d = net(batch["image_tgt"][:1])["depth"][0][0, 0].float().cpu().numpy()
    img = batch["image_tgt"][0].float().cpu().permute(1, 2, 0).numpy()
    row = [img, depth_to_rgb(d)]
    if "depth_tgt" in batch:
        row.append(depth_to_rgb(batch["depth_tgt"][0, 0].float().cpu().numpy()))
    (run / "vis").mkdir(exist_ok=True)
    save_grid([row], run / "vis" / f"stage3_{step:06d}.png")

