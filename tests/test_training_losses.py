"""models/losses.py: the training objectives against hand-computed values and across op backends."""
import pytest
import torch

import kernels
from configs import LossConfig
from models.losses import depth_pose_loss, depth_variation, photometric_min, sfnet_loss

OPS = {name: kernels.ops(name) for name in ("torch", "warp")}


def camera(B, H, W, f=100.0):
    K = torch.tensor([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]], dtype=torch.float64)
    return K.expand(B, 3, 3).clone()


def translation(B, t):
    T = torch.eye(4, dtype=torch.float64).repeat(B, 1, 1)
    T[:, :3, 3] = torch.tensor(t, dtype=torch.float64)
    return T


def test_photometric_min_is_the_per_pixel_minimum():
    ops = OPS["torch"]
    tgt, a, b = (torch.rand(2, 3, 9, 11, dtype=torch.float64) for _ in range(3))
    got = photometric_min(ops, tgt, [a, b], 0.85)
    want = torch.minimum(ops.photometric_error(tgt, a, 0.85), ops.photometric_error(tgt, b, 0.85))
    assert torch.equal(got, want)


def test_berhu_rigid_flow_term_hand_computed():
    """Constant depth 2 m, translation 0.1 m along x, f = 100: rigid flow is 5 px in x, 0 in y.
    Teacher 4 px: d = 1 (x) and 0 (y); c = 0.2; berHu (1 + 0.04) / 0.4 = 2.6 on x, 0 on y -> 1.3."""
    B, H, W = 1, 7, 9
    w = LossConfig(flow=1.0, photo=0.0, depth_smooth=0.0, normal_smooth=0.0)
    depth = torch.full((B, 1, H, W), 2.0, dtype=torch.float64)
    teacher = torch.zeros(B, 2, H, W, dtype=torch.float64)
    teacher[:, 0] = 4.0
    img = torch.rand(B, 3, H, W, dtype=torch.float64)
    for ops in OPS.values():
        out = depth_pose_loss(ops, img, [img], [depth], [translation(B, [0.1, 0, 0])], camera(B, H, W), [teacher], w)
        assert float(out["loss"]) == pytest.approx(1.3, rel=1e-9)
        assert float(out["flow"]) == pytest.approx(1.3, rel=1e-9)


def test_identity_pose_and_zero_teacher_give_zero_flow_loss():
    B, H, W = 2, 6, 8
    w = LossConfig(flow=1.0, photo=1.0, depth_smooth=0.0, normal_smooth=0.0)
    depth = torch.rand(B, 1, H, W, dtype=torch.float64) + 1
    img = torch.rand(B, 3, H, W, dtype=torch.float64)
    out = depth_pose_loss(OPS["torch"], img, [img], [depth], [translation(B, [0, 0, 0])], camera(B, H, W),
                          [torch.zeros(B, 2, H, W, dtype=torch.float64)], w)
    assert float(out["flow"]) == pytest.approx(0.0, abs=1e-12) and float(out["photo"]) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_backends_agree_forward_and_backward(dtype):
    """The same objective through the Warp kernels and through the torch references."""
    B, H, W = 2, 11, 13
    torch.manual_seed(0)
    img, src = torch.rand(B, 3, H, W, dtype=dtype), torch.rand(B, 3, H, W, dtype=dtype)
    depth0 = (torch.rand(B, 1, H, W, dtype=dtype) + 1)
    flow0 = torch.randn(B, 2, H, W, dtype=dtype)
    teacher = torch.randn(B, 2, H, W, dtype=dtype)
    T = translation(B, [0.05, -0.02, 0.03]).to(dtype)
    K = camera(B, H, W, 20.0).to(dtype)
    results = {}
    for name, ops in OPS.items():
        depth = depth0.clone().requires_grad_()
        flow = flow0.clone().requires_grad_()
        l1 = sfnet_loss(ops, img, [src], [flow], 0.85, 0.1)["loss"]
        l3 = depth_pose_loss(ops, img, [src], [depth], [T], K, [teacher], LossConfig())["loss"]
        (l1 + l3).backward()
        results[name] = (l1.detach(), l3.detach(), flow.grad, depth.grad)
    tol = 1e-4 if dtype == torch.float32 else 1e-9
    for a, b in zip(results["warp"], results["torch"]):
        torch.testing.assert_close(a, b, rtol=tol, atol=tol)


def test_depth_variation():
    d = torch.tensor([[1.0, 3.0], [1.0, 3.0]]).view(1, 1, 2, 2)  # mean 2, std (unbiased) 2/sqrt(3)
    assert float(depth_variation(d)) == pytest.approx((4 / 3) ** 0.5 / 2)
    assert float(depth_variation(torch.ones(3, 1, 4, 4))) == 0.0
    valid = torch.tensor([[1.0, 1.0], [0.0, 0.0]]).view(1, 1, 2, 2)
    assert float(depth_variation(d, valid)) == pytest.approx(0.5)  # values 1, 3: std 1 (biased), mean 2


@pytest.mark.parametrize("radius", [0.0, 1.0, 2.5, 4.2])
def test_near_seeds_is_a_euclidean_distance_test(radius):
    """Against a brute-force distance to the nearest seed, on a non-contiguous mask of odd size."""
    from models.losses import near_seeds

    g = torch.Generator().manual_seed(int(radius * 10))
    mask = (torch.rand(3, 1, 17, 13, generator=g) < 0.03).double().transpose(2, 3)  # (3, 1, 13, 17)
    mask[2] = 0  # an image without seeds
    got = near_seeds(mask, radius)
    ys, xs = torch.meshgrid(torch.arange(13.0), torch.arange(17.0), indexing="ij")
    for b in range(3):
        sy, sx = torch.nonzero(mask[b, 0] > 0.5, as_tuple=True)
        if len(sy) == 0:
            want = torch.zeros(13, 17)
        else:
            d2 = (ys[..., None] - sy.double()) ** 2 + (xs[..., None] - sx.double()) ** 2
            want = (d2.min(-1).values <= radius * radius + 1e-9).double()
        assert torch.equal(got[b, 0], want.to(got.dtype)), b
    with pytest.raises(ValueError, match=r"seed_mask must be \(B, 1, H, W\), got \(3, 13, 17\)"):
        near_seeds(mask[:, 0], radius)
    with pytest.raises(ValueError, match="radius must be >= 0, got -1"):
        near_seeds(mask, -1)


def test_flow_loss_mask_keeps_the_teachers_mask_and_adds_the_seeds():
    from configs import load_config
    from models.losses import near_seeds
    from training.networks import flow_loss_mask

    mask = torch.zeros(2, 2, 1, 9, 11)
    mask[0, 0, 0, 4, 5] = mask[1, 1, 0, 0, 0] = 1
    valid = [torch.ones(2, 1, 9, 11), torch.ones(2, 1, 9, 11)]
    valid[1][1, 0, 0, 1] = 0
    off = load_config("configs/tiny.yaml")
    assert flow_loss_mask(off, {"seed_mask": mask}, valid) is valid and flow_loss_mask(off, {}, None) is None
    on = load_config("configs/tiny.yaml", ["loss.flow_seed_radius=1.5"])
    got = flow_loss_mask(on, {"seed_mask": mask}, valid)
    for s in range(2):
        torch.testing.assert_close(got[s], valid[s] * near_seeds(mask[:, s], 1.5), rtol=0, atol=0)
    assert got[1][1, 0, 0, 1] == 0 and got[1][1, 0, 1, 1] == 1 and got[0][0, 0, 4, 6] == 1 and got[0].sum() == 9
    torch.testing.assert_close(flow_loss_mask(on, {"seed_mask": mask}, None)[0], near_seeds(mask[:, 0], 1.5))
    with pytest.raises(ValueError, match="needs the batch's seed_mask"):
        flow_loss_mask(on, {}, None)


def test_seeded_pairs_zero_the_pairs_with_too_few_seeds():
    """loss.min_seeds: a pair's masks are kept whole where it has at least N seeds (counted here by a
    loop over the pixels) and zeroed where it has fewer; None means everywhere."""
    from configs import ConfigError, load_config
    from training.networks import seeded_pairs

    g = torch.Generator().manual_seed(4)
    B, S, H, W = 3, 2, 7, 9
    counts = [[0, 5], [4, 6], [9, 1]]
    mask = torch.zeros(B, S, 1, H, W)
    for b in range(B):
        for s in range(S):
            mask[b, s, 0].view(-1)[torch.randperm(H * W, generator=g)[:counts[b][s]]] = 1
    mask[0, 1, 0, 0, 0] = 0.4 if mask[0, 1, 0, 0, 0] == 0 else mask[0, 1, 0, 0, 0]  # not a seed (<= 0.5)
    masks = [torch.rand(B, 1, H, W, generator=g) for _ in range(S)]
    for given in (masks, None):
        got = seeded_pairs({"seed_mask": mask}, 5, given)
        for b in range(B):
            for s in range(S):
                n = sum(int(mask[b, s, 0, y, x] > 0.5) for y in range(H) for x in range(W))
                base = torch.ones(1, H, W) if given is None else given[s][b]
                torch.testing.assert_close(got[s][b], base * float(n >= 5), rtol=0, atol=0)
    assert [int(got[s][b].sum() > 0) for b in range(B) for s in range(S)] == [0, 1, 0, 1, 1, 0]
    with pytest.raises(ValueError, match="loss.min_seeds > 0 needs the batch's seed_mask"):
        seeded_pairs({}, 5, None)
    with pytest.raises(ConfigError, match="loss.min_seeds: 8 .* supervision photometric has no seeds"):
        load_config("configs/tiny.yaml", ["loss.min_seeds=8", "supervision=photometric"])
    with pytest.raises(ConfigError, match="min_seeds"):
        load_config("configs/tiny.yaml", ["loss.min_seeds=-1"])


@pytest.mark.parametrize("name", ["torch", "warp"])
def test_depth_valid_splits_the_flow_terms_gradients(name):
    """With depth_valid, the depth's gradient is that of berHu over depth_valid and the pose's that of
    berHu over teacher_valid (autograd of each plain term as the reference)."""
    ops = OPS[name]
    B, H, W = 2, 9, 11
    g = torch.Generator().manual_seed(3)
    w = LossConfig(flow=1.0, photo=0.0, depth_smooth=0.0, normal_smooth=0.0)
    img = torch.rand(B, 3, H, W, dtype=torch.float64, generator=g)
    teacher = [3 * torch.randn(B, 2, H, W, dtype=torch.float64, generator=g)]
    full = [(torch.rand(B, 1, H, W, generator=g) < 0.9).double()]
    near = [(torch.rand(B, 1, H, W, generator=g) < 0.3).double()]
    K = camera(B, H, W, 20.0)

    def leaves():
        depth = (1 + torch.rand(B, 1, H, W, dtype=torch.float64, generator=torch.Generator().manual_seed(5))).requires_grad_()
        T = translation(B, [0.1, -0.05, 0.02]).requires_grad_()
        return depth, T

    depth, T = leaves()
    out = depth_pose_loss(ops, img, [img], [depth], [T], K, teacher, w, full, near)
    gd, gT = torch.autograd.grad(out["loss"], (depth, T))
    d_ref, T_ref = leaves()
    ref_d = ops.berhu(ops.rigid_flow(d_ref, K, T_ref.detach())[0], teacher[0], near[0], w.berhu_threshold)
    ref_T = ops.berhu(ops.rigid_flow(d_ref.detach(), K, T_ref)[0], teacher[0], full[0], w.berhu_threshold)
    torch.testing.assert_close(gd, torch.autograd.grad(ref_d, d_ref)[0])
    torch.testing.assert_close(gT, torch.autograd.grad(ref_T, T_ref)[0])
    torch.testing.assert_close(out["flow"], (ref_d + ref_T).detach())
    assert gd[(near[0] == 0).expand_as(gd)].abs().max() == 0 and gd.abs().max() > 0


def test_near_seeds_with_a_radius_beyond_the_image_covers_it():
    from models.losses import near_seeds

    mask = torch.zeros(2, 1, 5, 7)
    mask[0, 0, 4, 6] = 1
    got = near_seeds(mask, 1e6)
    assert bool((got[0] == 1).all()) and bool((got[1] == 0).all())


@pytest.mark.parametrize("name", ["torch", "warp"])
def test_automask_counts_the_pixels_the_warp_explains_better_than_no_motion(name):
    """loss.automask: the photometric term is the mean of the warped per-pixel minimum where it is
    below the unwarped sources' minimum (monodepth2), zero elsewhere, computed here by hand from the
    ops' photometric_error; its gradient reaches the depth through the counted pixels only."""
    ops = OPS[name]
    torch.manual_seed(3)
    B, H, W = 2, 9, 11
    K = camera(B, H, W, f=20.0)
    img = torch.rand(B, 3, H, W, dtype=torch.float64)
    still_half = torch.rand(B, 3, H, W, dtype=torch.float64)
    still_half[..., : W // 2] = img[..., : W // 2]  # no motion explains the left half: masked there
    srcs = [torch.rand(B, 3, H, W, dtype=torch.float64), still_half]
    T = [translation(B, [0.1, 0.0, 0.0]), translation(B, [-0.05, 0.02, 0.0])]
    depth = (torch.rand(B, 1, H, W, dtype=torch.float64) + 1).requires_grad_()
    w = LossConfig(flow=0.0, photo=1.0, depth_smooth=0.0, normal_smooth=0.0, automask=True)
    got = depth_pose_loss(ops, img, srcs, [depth], T, K, None, w)["photo"]
    ref = kernels.ops("torch")
    warped = [ref.bilinear_warp(s, ref.rigid_flow(depth, K, t)[0], "border")[0] for s, t in zip(srcs, T)]
    err = torch.minimum(*(ref.photometric_error(img, x, w.ssim_alpha) for x in warped))
    still = torch.minimum(*(ref.photometric_error(img, s, w.ssim_alpha) for s in srcs))
    keep = err < still
    assert 0 < int(keep.sum()) < keep.numel()  # both kinds of pixel occur
    want = (err * keep).mean()
    torch.testing.assert_close(got, want.detach(), rtol=1e-9, atol=1e-12)
    g_got, = torch.autograd.grad(depth_pose_loss(ops, img, srcs, [depth], T, K, None, w)["loss"], depth)
    g_want, = torch.autograd.grad(want, depth)
    torch.testing.assert_close(g_got, g_want, rtol=1e-7, atol=1e-10)
    plain = depth_pose_loss(ops, img, srcs, [depth], T, K, None, LossConfig(flow=0.0, photo=1.0, depth_smooth=0.0,
                                                                            normal_smooth=0.0))["photo"]
    torch.testing.assert_close(plain, err.mean().detach(), rtol=1e-9, atol=1e-12)


def _turned(T: torch.Tensor, w) -> torch.Tensor:
    """T_src_tgt with the source camera turned by the rotation vector ``w`` (Rodrigues, float64)."""
    w = torch.tensor(w, dtype=torch.float64)
    th = w.norm()
    k = w / th
    Kx = torch.tensor([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]], dtype=torch.float64)
    R = torch.eye(3, dtype=torch.float64) + torch.sin(th) * Kx + (1 - torch.cos(th)) * Kx @ Kx
    out = T.clone()
    out[:, :3, :] = R @ T[:, :3, :]
    return out


def _noisy_teacher_case(ops, seed: int):
    """A pair with a random image and depth, a translation, and a teacher flow: the rigid flow plus
    0.1 px of noise. Returns (image, K, depth, T, [teacher flow], [all-ones mask])."""
    B, H, W = 2, 13, 17
    g = torch.Generator().manual_seed(seed)
    img = torch.rand(B, 3, H, W, dtype=torch.float64, generator=g)
    K = camera(B, H, W, 100.0)
    depth = 1 + torch.rand(B, 1, H, W, dtype=torch.float64, generator=g)
    T = translation(B, [0.02, -0.01, 0.04])
    teacher = [ops.rigid_flow(depth, K, T)[0] + 0.1 * torch.randn(B, 2, H, W, dtype=torch.float64, generator=g)]
    return img, K, depth, T, teacher, [torch.ones(B, 1, H, W, dtype=torch.float64)]


@pytest.mark.parametrize("name", ["torch", "warp"])
@pytest.mark.parametrize("fit", ["rotation", "all"])
def test_depth_pose_fit_ignores_a_rotation_error_of_the_pose(name, fit):
    """loss.depth_pose_fit: the depth's term of a pose whose source camera is turned by 1 deg is that
    of the true pose (a noisy teacher: the refit pose fits the noise too, so a little below it), where
    the plain term is far above it; the pose's own term is the plain one."""
    ops = OPS[name]
    img, K, depth, T, teacher, full = _noisy_teacher_case(ops, 4)
    wrong = _turned(T, [0.0, 0.0175, 0.0])
    on = LossConfig(flow=1.0, photo=0.0, depth_smooth=0.0, normal_smooth=0.0, depth_pose_fit=fit, flow_to_pose=False)
    off = LossConfig(flow=1.0, photo=0.0, depth_smooth=0.0, normal_smooth=0.0, flow_to_pose=False)
    true_term = float(depth_pose_loss(ops, img, [img], [depth], [T], K, teacher, off, full)["flow"])
    free_wrong = float(depth_pose_loss(ops, img, [img], [depth], [wrong], K, teacher, on, full)["flow"])
    plain_wrong = float(depth_pose_loss(ops, img, [img], [depth], [wrong], K, teacher, off, full)["flow"])
    assert 0.9 * true_term < free_wrong <= true_term * 1.001 and plain_wrong > 10 * true_term
    # With flow_to_pose the pose's term is the plain one: the sum less the depth's term.
    both = LossConfig(flow=1.0, photo=0.0, depth_smooth=0.0, normal_smooth=0.0, depth_pose_fit=fit)
    total = float(depth_pose_loss(ops, img, [img], [depth], [wrong], K, teacher, both, full)["flow"])
    assert total == pytest.approx(free_wrong + plain_wrong, rel=1e-9)


@pytest.mark.parametrize("name", ["torch", "warp"])
def test_depth_pose_fit_length_ignores_a_length_error_of_the_pose(name):
    """loss.depth_pose_fit length: the depth's term of a pose whose translation is 1.6x too long is that
    of the true pose to 1 % (the fit is a Huber least squares, the term berHu), where the plain term is
    far above it; a 1 deg turn it cannot take out (the fit only scales the translation)."""
    ops = OPS[name]
    img, K, depth, T, teacher, full = _noisy_teacher_case(ops, 8)
    long = T.clone()
    long[:, :3, 3] *= 1.6
    on = LossConfig(flow=1.0, photo=0.0, depth_smooth=0.0, normal_smooth=0.0, depth_pose_fit="length", flow_to_pose=False)
    off = LossConfig(flow=1.0, photo=0.0, depth_smooth=0.0, normal_smooth=0.0, flow_to_pose=False)
    term = lambda P, w: float(depth_pose_loss(ops, img, [img], [depth], [P], K, teacher, w, full)["flow"])  # noqa: E731
    true_term = term(T, off)
    assert 0.9 * true_term < term(long, on) <= true_term * 1.01 and term(long, off) > 5 * true_term
    turned = _turned(T, [0.0, 0.0175, 0.0])
    assert term(turned, on) > 5 * true_term

def test_depth_pose_fit_is_checked():
    from configs import ConfigError, load_config

    with pytest.raises(ConfigError, match="loss.depth_pose_fit: rotation .* supervision photometric has no flow term"):
        load_config("configs/tiny.yaml", ["loss.depth_pose_fit=rotation", "supervision=photometric"])
    with pytest.raises(ConfigError, match="depth_pose_fit"):
        load_config("configs/tiny.yaml", ["loss.depth_pose_fit=translation"])
    assert load_config("configs/tiny.yaml", ["loss.depth_pose_fit=length"]).loss.depth_pose_fit == "length"
    assert load_config("configs/tiny.yaml", ["loss.depth_pose_fit=all"]).loss.depth_pose_fit == "all"
    with pytest.raises(ConfigError, match="loss.depth_pose_fit_damping: must be > 0, got 0"):
        load_config("configs/tiny.yaml", ["loss.depth_pose_fit_damping=0"])


@pytest.mark.parametrize("fit", ["rotation", "all"])
def test_depth_pose_fit_damping_keeps_the_pose(fit):
    """A very large damping leaves the pose as it is: the depth's term is the plain one (mode none,
    its gradient too); a moderate one corrects part of a 1 deg turn."""
    ops = OPS["torch"]
    B, H, W = 2, 13, 17
    g = torch.Generator().manual_seed(6)
    img = torch.rand(B, 3, H, W, dtype=torch.float64, generator=g)
    K = camera(B, H, W, 100.0)
    T = translation(B, [0.02, -0.01, 0.04])
    depth0 = 1 + torch.rand(B, 1, H, W, dtype=torch.float64, generator=g)
    teacher = [ops.rigid_flow(depth0, K, T)[0]]
    wrong = _turned(T, [0.0, 0.0175, 0.0])
    base = dict(flow=1.0, photo=0.0, depth_smooth=0.0, normal_smooth=0.0, flow_to_pose=False)

    def term(**kw):
        depth = depth0.clone().requires_grad_()
        out = depth_pose_loss(ops, img, [img], [depth], [wrong], K, teacher, LossConfig(**base, **kw),
                              [torch.ones(B, 1, H, W, dtype=torch.float64)])
        return out["flow"], torch.autograd.grad(out["loss"], depth)[0]

    plain, g_plain = term()
    kept, g_kept = term(depth_pose_fit=fit, depth_pose_fit_damping=1e8)
    torch.testing.assert_close(kept, plain, rtol=1e-6, atol=0)
    torch.testing.assert_close(g_kept, g_plain, rtol=1e-5, atol=1e-12)
    part, _ = term(depth_pose_fit=fit, depth_pose_fit_damping=1.0)
    full, _ = term(depth_pose_fit=fit)
    assert float(full) < 0.05 * float(plain) and float(full) < float(part) < float(plain)
