"""stage3_poses runs its pose fits on all sources at once, stacked along the batch. Each variant's poses
against the same fits called source by source (the per-row reference), on two sources of an exact
rigid flow with noise, odd sizes and non-contiguous inputs."""
import pytest
import torch

from configs import load_config
from kernels.reference import rigid_flow_ref
from models.flow_pose import flow_length, flow_pose
from models.photo_pose import photo_refine
from models.pose_solver import solve_pose
from models.transforms import pose_vec_to_mat
from training.caches import FlowPoseCache
from training.networks import _flow_valid, flow_pose_fit, stage3_poses

VARIANTS = [
    ["pose.source=flow", "pose.flow_length=depth"],
    ["pose.source=flow", "pose.flow_length=parallax"],
    ["pose.source=flow", "pose.flow_length=depth", "pose.photo_refine=2", "pose.photo_keep=direction",
     "loss.teacher_in_view=true"],
    ["pose.source=flow", "pose.flow_length=depth", "pose.photo_refine=2", "pose.photo_keep=rotation"],
    ["pose.source=net", "pose.refine=2"],
]


def _case(B=3, S=2, H=23, W=29, seed=0):
    g = torch.Generator().manual_seed(seed)
    depth = 1.5 + 3 * torch.rand(B, 1, W, H, generator=g, dtype=torch.float64).transpose(2, 3)  # non-contiguous
    K = torch.tensor([[25.0, 0.0, 14.2], [0, 26.0, 11.1], [0, 0, 1]], dtype=torch.float64).repeat(B, 1, 1)
    T = [pose_vec_to_mat(0.03 * torch.randn(B, 3, generator=g, dtype=torch.float64),
                         0.1 * torch.randn(B, 3, generator=g, dtype=torch.float64)) for _ in range(S)]
    flows = [rigid_flow_ref(depth, K, t)[0] + 0.2 * torch.randn(B, 2, H, W, generator=g, dtype=torch.float64)
             for t in T]
    img = torch.rand(B, S + 1, 3, H, W, generator=g, dtype=torch.float64)
    batch = {"image_tgt": img[:, 0], "images_src": img[:, 1:], "K": K}
    net = [pose_vec_to_mat(0.02 * torch.randn(B, 3, generator=g, dtype=torch.float64),
                           0.1 * torch.randn(B, 3, generator=g, dtype=torch.float64)) for _ in range(S)]
    return batch, flows, depth, net


def _per_source(cfg, batch, flows, depth, net):
    """The fits of stage3_poses, one source at a time."""
    K, out = batch["K"], []
    for s, (f, P) in enumerate(zip(flows, net)):
        v = _flow_valid(cfg, f)
        if cfg.pose.source == "flow" and cfg.pose.flow_length == "depth":
            T = flow_length(f, K, depth, flow_pose(f, K, valid=v, length="unit"), v)
        elif cfg.pose.source == "flow":
            T = flow_pose(f, K, valid=v, length="parallax")
        else:
            T = P
        if cfg.pose.photo_refine > 0:
            T = photo_refine(T, depth, K, batch["image_tgt"], batch["images_src"][:, s], cfg.pose.photo_refine)
            if cfg.pose.photo_keep == "rotation":
                T = flow_pose(f, K, valid=v, rotation=T[:, :3, :3])
            T = flow_length(f, K, depth, T, v)
        if cfg.pose.refine > 0:
            T = solve_pose(depth, f, K, T, valid=v, iters=cfg.pose.refine, dof=cfg.pose.refine_dof)
        out.append(T)
    return out


@pytest.mark.parametrize("overrides", VARIANTS, ids=lambda o: ",".join(x.split(".")[-1] for x in o))
def test_stacked_fits_match_the_per_source_fits(overrides):
    cfg = load_config("configs/tiny.yaml", overrides)
    batch, flows, depth, net = _case()
    posenet = lambda tgt, src, f: {"T_src_tgt": torch.cat(net)}  # one forward over the stacked sources
    cache = FlowPoseCache() if cfg.pose.source == "flow" and cfg.pose.flow_length == "depth" else None
    got, nets = stage3_poses(cfg, posenet, batch, flows, depth, cache)
    want = _per_source(cfg, batch, flows, depth, net)
    assert len(got) == len(want) == 2 and len(nets) == 2
    for g, w in zip(got, want):
        assert g.shape == (3, 4, 4) and torch.isfinite(g).all()
        torch.testing.assert_close(g, w, rtol=1e-9, atol=1e-9)
    # the sources differ: the stacking kept each source's rows to itself
    assert (got[0][:, :3, 3] - got[1][:, :3, 3]).abs().max() > 1e-3


def test_the_cached_fit_is_the_uncached_one():
    """The cache's per-source fits (pose.source flow, length given the depth) then the stacked length fit:
    the same poses as the stacked fits without the cache."""
    cfg = load_config("configs/tiny.yaml", ["pose.source=flow", "pose.flow_length=depth"])
    batch, flows, depth, net = _case(seed=1)
    posenet = lambda tgt, src, f: {"T_src_tgt": torch.cat(net)}
    with_cache, _ = stage3_poses(cfg, posenet, batch, flows, depth, FlowPoseCache())
    fit = flow_pose_fit(cfg, batch["K"])
    rows = torch.arange(3)
    for s, f in enumerate(flows):
        want = flow_length(f, batch["K"], depth, fit(f, rows), None)
        torch.testing.assert_close(with_cache[s], want, rtol=1e-9, atol=1e-9)
