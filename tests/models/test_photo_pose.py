"""models.photo_pose.photo_refine against images rendered through the plain-torch rigid flow: from a pose off by
about a degree and tens of degrees of direction it recovers the pose that made the target; it keeps the
true pose; a pair without usable pixels keeps its pose; bad input is refused by name; stage 3 applies it
to the flow's pose with ``pose.photo_refine`` and refuses it without ``pose.source: flow``."""
import pytest
import torch
import torch.nn.functional as F

from kernels.reference import rigid_flow_ref
from models.photo_pose import photo_refine
from models.transforms import axis_angle_to_matrix, pose_vec_to_mat


def _texture(g, B, terms=12):
    """Per image and channel a random sum of sinusoids over the pixel plane (periods 7-25 px): an image
    defined everywhere, so the target can show what lies outside the source's frame."""
    freq = 2 * torch.pi / (7 + 18 * torch.rand(B, 3, terms, generator=g, dtype=torch.float64))
    ang = 2 * torch.pi * torch.rand(B, 3, terms, generator=g, dtype=torch.float64)
    phase = 2 * torch.pi * torch.rand(B, 3, terms, generator=g, dtype=torch.float64)

    def at(x, y):  # x, y (B, H, W) -> (B, 3, H, W) in [0, 1]
        arg = (freq * ang.cos())[..., None, None] * x[:, None, None] + (freq * ang.sin())[..., None, None] * y[:, None, None]
        return 0.5 + 0.5 * (arg + phase[..., None, None]).sin().sum(2) / terms ** 0.5 / 2
    return at


def _case(B=3, H=41, W=57, seed=0):
    """A textured scene, a smooth depth of 1.5-4.5, a pose of ~2 deg and ~8 cm, the source image and the
    target that the scene shows through that pose (target(p) = texture(p + rigid flow(p)))."""
    g = torch.Generator().manual_seed(seed)
    at = _texture(g, B)
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    xs, ys = xs.expand(B, H, W), ys.expand(B, H, W)
    src = at(xs, ys)
    coarse = torch.rand(B, 1, 4, 5, generator=g, dtype=torch.float64)
    depth = 1.5 + 3 * F.interpolate(coarse, size=(H, W), mode="bilinear", align_corners=True)
    K = torch.tensor([[45.0, 0.0, (W - 1) / 2 + 0.7], [0, 46.0, (H - 1) / 2 - 0.4], [0, 0, 1]], dtype=torch.float64)
    K = K.expand(B, 3, 3)
    T = pose_vec_to_mat(0.035 * torch.randn(B, 3, generator=g, dtype=torch.float64),
                        0.05 * torch.randn(B, 3, generator=g, dtype=torch.float64))
    flow = rigid_flow_ref(depth, K, T)[0]
    return src, at(xs + flow[:, 0], ys + flow[:, 1]), depth, K, T


def _errors(est, T):
    cos = ((est[:, :3, :3].transpose(1, 2) @ T[:, :3, :3]).diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2
    rot = torch.rad2deg(torch.arccos(cos.clamp(-1, 1)))
    c = F.cosine_similarity(est[:, :3, 3], T[:, :3, 3], dim=1).clamp(-1, 1)
    return rot, torch.rad2deg(torch.arccos(c)), (est[:, :3, 3] - T[:, :3, 3]).norm(dim=1) / T[:, :3, 3].norm(dim=1)


def _perturbed(T, seed=1, deg=1.0, t_err=0.4):
    g = torch.Generator().manual_seed(seed)
    axis = F.normalize(torch.randn(len(T), 3, generator=g, dtype=T.dtype), dim=1)
    start = T.clone()
    start[:, :3, :3] = axis_angle_to_matrix(axis * torch.deg2rad(torch.tensor(deg, dtype=T.dtype))) @ T[:, :3, :3]
    start[:, :3, 3] = T[:, :3, 3] + t_err * T[:, :3, 3].norm(dim=1, keepdim=True) * F.normalize(
        torch.randn(len(T), 3, generator=g, dtype=T.dtype), dim=1)
    return start


def test_recovers_the_pose_that_made_the_target():
    src, tgt, depth, K, T = _case()
    start = _perturbed(T)
    r0, d0, _ = _errors(start, T)
    assert r0.min() > 0.9 and d0.min() > 5  # the start is well off
    est = photo_refine(start, depth, K, tgt, src, iters=10, sigmas=(1.0, 0.0), stride=1)
    rot, direction, length = _errors(est, T)
    assert est.dtype == start.dtype and rot.max() < 0.05 and direction.max() < 2.0 and length.max() < 0.05
    torch.testing.assert_close(est[:, 3], T[:, 3])  # still a rigid transform
    torch.testing.assert_close(est[:, :3, :3] @ est[:, :3, :3].transpose(1, 2),
                               torch.eye(3, dtype=T.dtype).expand(len(T), 3, 3), rtol=0, atol=1e-5)


def test_keeps_the_true_pose_and_a_pair_without_pixels_keeps_its_own():
    src, tgt, depth, K, T = _case(B=2, H=33, W=47, seed=3)
    est = photo_refine(T, depth, K, tgt, src, iters=5, sigmas=(0.0,), stride=1)
    rot, direction, length = _errors(est, T)
    assert rot.max() < 0.05 and direction.max() < 1.0 and length.max() < 0.02  # bilinear sampling of the source
    start = _perturbed(T)
    none = depth.clone()
    none[1] = 0  # the second pair has no depth: nothing to align
    est = photo_refine(start.float(), none.float(), K.float(), tgt.float(), src.float(), iters=3, stride=2)
    assert est.dtype == torch.float32
    assert torch.equal(est[1], start[1].float()) and not torch.allclose(est[0], start[0].float())


def test_a_pair_gone_non_finite_keeps_its_start_and_leaves_the_others_alone():
    """One pair's source holds NaNs, so its Gauss-Newton steps turn non-finite: it keeps its start; the
    other pairs come out as they do without that pair (each pair is fitted on its own)."""
    src, tgt, depth, K, T = _case(B=3, H=29, W=37, seed=5)
    start = _perturbed(T)
    bad = src.clone()
    bad[1, :, 5:9, 7:12] = float("nan")
    est = photo_refine(start, depth, K, tgt, bad, iters=3, stride=1)
    assert torch.equal(est[1], start[1].float().double()) and torch.isfinite(est).all()  # it aligns in float32
    alone = photo_refine(start[[0, 2]], depth[[0, 2]], K[[0, 2]], tgt[[0, 2]], src[[0, 2]], iters=3, stride=1)
    torch.testing.assert_close(est[[0, 2]], alone, rtol=1e-12, atol=1e-12)
    assert not torch.allclose(est[0], start[0])
    sing = K.clone()
    sing[0, 0, 0] = 0.0
    with pytest.raises(RuntimeError, match="singular"):  # torch.linalg.inv refuses a singular K
        photo_refine(start, depth, sing, tgt, src)


def test_refuses_bad_input_by_name():
    src, tgt, depth, K, T = _case(B=2, H=21, W=25)
    with pytest.raises(ValueError, match="depth must have shape"):
        photo_refine(T, depth[:, 0], K, tgt, src)
    with pytest.raises(ValueError, match="image_src must have shape"):
        photo_refine(T, depth, K, tgt, src[:, :1])
    with pytest.raises(ValueError, match="K must have shape"):
        photo_refine(T, depth, K[:1], tgt, src)
    with pytest.raises(TypeError, match="T must be a float tensor"):
        photo_refine(T.long(), depth, K, tgt, src)


def _huber_cost(T, depth, K, tgt, src, huber=0.02):
    """Per pair: the summed Huber cost of the grey residual of the source warped by T's rigid flow (the
    plain-torch references), on the pixels that stay in view, and that mask."""
    from kernels.reference import bilinear_warp_ref

    flow, valid = rigid_flow_ref(depth, K, T)
    warped, inside = bilinear_warp_ref(src, flow)
    a = (warped.mean(1) - tgt.mean(1)).abs()
    return torch.where(a <= huber, a * a / 2, huber * (a - huber / 2)), (valid * inside)[:, 0] > 0


def test_an_alignment_that_does_not_lower_the_cost_keeps_its_start():
    """From the true pose, one step on images blurred by 3 px moves away and one unblurred step may not
    come back: such pairs keep the true pose exactly, and every other ends at a cost (the plain-torch
    warp's, on the pixels both poses see) no higher than the truth's. With another pair's source
    (nothing to align) the same holds."""
    src, tgt, depth, K, T = _case(B=4, seed=3)

    def check(est, source):
        kept = (est == T.float().double()).all(2).all(1)
        (c0, ok0), (c1, ok1) = _huber_cost(T, depth, K, tgt, source), _huber_cost(est, depth, K, tgt, source)
        both = ok0 & ok1
        lower = (c1 * both).sum((1, 2)) <= (c0 * both).sum((1, 2)) * (1 + 1e-3)
        assert (kept | lower).all(), (kept, lower)
        return kept

    kept = check(photo_refine(T, depth, K, tgt, src, iters=1, sigmas=(3.0, 0.0), stride=1), src)
    assert kept.any() and not kept.all(), kept  # the guard acted on some pairs, not on every one
    check(photo_refine(T, depth, K, tgt, src.roll(1, 0), stride=1, sigmas=(2.0, 0.0)), src.roll(1, 0))


def test_stage3_refines_the_flows_pose_with_the_switch():
    """pose.photo_refine N: stage 3's rotation is photo_refine's of the flow's pose (its length given the
    depth) with N steps a level, the translation the flow's given that rotation with its length given
    the depth; the rotation is nearer the truth than the flow's. Without pose.source flow the config is
    refused."""
    from configs import ConfigError, load_config
    from models.flow_pose import flow_length, flow_pose
    from training.caches import FlowPoseCache
    from training.networks import stage3_poses

    src, tgt, depth, K, T = _case(B=2, H=33, W=45, seed=4)
    flow = rigid_flow_ref(depth, K, T)[0] + 0.3  # a teacher flow with an error
    cfg = load_config("configs/tiny.yaml", ["pose.source=flow", "pose.flow_length=depth", "pose.photo_refine=4"])
    posenet = lambda tgt, src, f: {"T_src_tgt": torch.eye(4, dtype=depth.dtype).repeat(src.shape[0], 1, 1)}
    batch = {"image_tgt": tgt, "images_src": src[:, None], "K": K, "key": ["a", "b"]}
    got, _ = stage3_poses(cfg, posenet, batch, [flow], depth, FlowPoseCache())
    R = photo_refine(flow_pose(flow, K, depth), depth, K, tgt, src, iters=4)[:, :3, :3]
    torch.testing.assert_close(got[0], flow_length(flow, K, depth, flow_pose(flow, K, rotation=R)), rtol=0, atol=1e-9)
    assert _errors(got[0], T)[0].mean() < _errors(flow_pose(flow, K, depth), T)[0].mean()
    # pose.photo_keep direction: the aligned rotation and direction, the length fitted to the flow given the depth
    cfg = load_config("configs/tiny.yaml", ["pose.source=flow", "pose.flow_length=depth", "pose.photo_refine=4",
                                            "pose.photo_keep=direction"])
    kept, _ = stage3_poses(cfg, posenet, batch, [flow], depth, FlowPoseCache())
    aligned = photo_refine(flow_pose(flow, K, depth), depth, K, tgt, src, iters=4)
    torch.testing.assert_close(kept[0], flow_length(flow, K, depth, aligned), rtol=0, atol=1e-9)
    torch.testing.assert_close(kept[0][:, :3, :3], aligned[:, :3, :3], rtol=0, atol=1e-12)
    cos = torch.nn.functional.cosine_similarity(kept[0][:, :3, 3], aligned[:, :3, 3], dim=1)
    torch.testing.assert_close(cos, torch.ones_like(cos), rtol=0, atol=1e-12)
    assert _errors(kept[0], T)[1].mean() < _errors(got[0], T)[1].mean()  # the images' direction beats the flow's
    with pytest.raises(ConfigError, match="pose.photo_refine"):
        load_config("configs/tiny.yaml", ["pose.photo_refine=2"])
    with pytest.raises(ConfigError, match="pose.photo_keep"):
        load_config("configs/tiny.yaml", ["pose.source=flow", "pose.photo_keep=direction"])
