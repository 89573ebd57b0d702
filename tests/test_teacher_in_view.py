"""loss.teacher_in_view: SF-Net's flow counts only where it keeps the pixel near the source image, and a
pair thrown off as a whole counts nowhere. The mask against a per-pixel loop, the flow's pose of the
pairs it keeps unchanged to the bit and a thrown-off pair's translation dropped, and the teacher cache
giving the same masks as the teacher."""
import numpy as np
import pytest
import torch

from configs import load_config
from kernels.reference import rigid_flow_ref
from models.transforms import pose_vec_to_mat
from training.caches import TeacherCache
from training.networks import PAIR_OUT, distilled_pairs, stage3_poses, teacher_flows, teacher_in_view, teacher_masks


def _loop_in_view(flow, margin):
    B, _, H, W = flow.shape
    inside = np.zeros((B, 1, H, W))
    for b in range(B):
        for y in range(H):
            for x in range(W):
                qx, qy = x + flow[b, 0, y, x], y + flow[b, 1, y, x]
                inside[b, 0, y, x] = float(-margin <= qx <= W - 1 + margin and -margin <= qy <= H - 1 + margin)
        if inside[b].mean() < 1 - PAIR_OUT:
            inside[b] = 0
    return inside


@pytest.mark.parametrize("margin", [None, 0.0, 1.5])
def test_in_view_against_a_loop(margin):
    torch.manual_seed(0)
    B, H, W = 4, 9, 13
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    toward = torch.stack([(W - 1) / 2 - xs, (H - 1) / 2 - ys]) * torch.rand(B, 1, H, W, dtype=torch.float64)
    flow = toward.clone()  # towards the centre by a random share: inside with any margin
    flow[0] += torch.randn(2, H, W, dtype=torch.float64) * 6  # many beyond: pair 0 thrown off
    flow[1, 0, 4, 6] = 1e4  # one pixel of 117 beyond (0.9 %): pair 1 kept, that pixel out
    flow[2, 1, 3, 2] = float("nan")  # a NaN is out, as beyond the margin
    flow[3, 0, :, 0] = -0.4  # the left column moves just out of view: kept with any margin >= 0.4
    m = max(H, W) / 4 if margin is None else margin
    want = _loop_in_view(np.nan_to_num(flow.numpy(), nan=1e9), m)
    got = teacher_in_view(flow.transpose(2, 3).contiguous().transpose(2, 3), margin)  # non-contiguous
    assert got.shape == (B, 1, H, W) and got.dtype == flow.dtype
    np.testing.assert_array_equal(got.numpy(), want)
    assert want[0].sum() == 0 and want[1].sum() == H * W - 1 and want[2, 0, 3, 2] == 0
    assert want[3, 0, :, 0].sum() == (H if m >= 0.4 else 0)


def test_in_view_refuses_bad_input():
    with pytest.raises(ValueError, match=r"flow must be \(B, 2, H, W\); got \(2, 3, 5, 7\)"):
        teacher_in_view(torch.zeros(2, 3, 5, 7))
    with pytest.raises(ValueError, match="margin must be >= 0"):
        teacher_in_view(torch.zeros(1, 2, 5, 7), -1.0)


def _case(B=3, H=31, W=41, seed=0):
    g = torch.Generator().manual_seed(seed)
    depth = 1.5 + 3 * torch.rand(B, 1, H, W, generator=g, dtype=torch.float64)
    K = torch.tensor([[33.0, 0.0, 20.3], [0, 35.0, 15.1], [0, 0, 1]], dtype=torch.float64).expand(B, 3, 3)
    T = pose_vec_to_mat(0.03 * torch.randn(B, 3, generator=g, dtype=torch.float64),
                        0.05 * torch.randn(B, 3, generator=g, dtype=torch.float64))
    return depth, K, T, rigid_flow_ref(depth, K, T)[0]


def test_stage3_keeps_the_pairs_in_view_and_drops_a_thrown_off_one():
    """pose.source flow, its length given the depth, with and without the image-aligned pose: the poses of
    the pairs whose flow stays near the image are those without the mask to the bit; a pair whose flow a
    homography threw thousands of px off over a third of the image gets no translation with it, and an
    absurd one without it (the length fit pulled by the thrown-off pixels)."""
    depth, K, T, flow = _case(seed=2)
    H, W = depth.shape[-2:]
    flow[2, :, : H // 3] = flow[2, :, : H // 3] * 200 + 3000
    posenet = lambda tgt, src, f: {"T_src_tgt": torch.eye(4, dtype=depth.dtype).repeat(src.shape[0], 1, 1)}
    g = torch.Generator().manual_seed(1)
    img = torch.rand(3, 3, H, W, generator=g, dtype=torch.float64)
    batch = {"image_tgt": img, "images_src": img[:, None], "K": K}
    for extra in ([], ["pose.photo_refine=2", "pose.photo_keep=direction"]):
        base = ["pose.source=flow", "pose.flow_length=depth", *extra]
        off, _ = stage3_poses(load_config("configs/tiny.yaml", base), posenet, batch, [flow], depth)
        on, _ = stage3_poses(load_config("configs/tiny.yaml", [*base, "loss.teacher_in_view=true"]),
                             posenet, batch, [flow], depth)
        torch.testing.assert_close(on[0][:2], off[0][:2], rtol=0, atol=0)
        assert float(on[0][2, :3, 3].norm()) == 0
        assert float(off[0][2, :3, 3].norm()) > 5 * float(T[2, :3, 3].norm())
        assert torch.isfinite(on[0]).all()
        # PoseNet is not distilled towards the dropped pair's pose (it has no translation to teach)
        on_cfg = load_config("configs/tiny.yaml", [*base, "loss.teacher_in_view=true"])
        assert distilled_pairs(on_cfg, on[0]).tolist() == [True, True, False]
        assert distilled_pairs(load_config("configs/tiny.yaml", base), off[0]) is None


def test_pose_distance_over_the_kept_pairs():
    """pose_distance with ``keep``: the distance over the kept poses alone (against the same distance of the
    kept subset, and a per-entry mean in plain torch), 0 when none is kept, a bad mask refused."""
    from models.losses import pose_distance
    from models.transforms import mat_to_pose_vec

    g = torch.Generator().manual_seed(3)
    a = pose_vec_to_mat(0.1 * torch.randn(5, 3, generator=g, dtype=torch.float64),
                        torch.randn(5, 3, generator=g, dtype=torch.float64)).requires_grad_()
    b = pose_vec_to_mat(0.1 * torch.randn(5, 3, generator=g, dtype=torch.float64),
                        torch.randn(5, 3, generator=g, dtype=torch.float64))
    keep = torch.tensor([True, False, True, True, False])
    got = pose_distance(a, b, keep=keep)
    torch.testing.assert_close(got, pose_distance(a[keep], b[keep]))
    (wa, ta), (wb, tb) = mat_to_pose_vec(a), mat_to_pose_vec(b)
    want = 100 * torch.cat([wa - wb, ta - tb], -1)[keep].abs().mean()
    torch.testing.assert_close(got, want)
    got.backward()
    assert a.grad[~keep].abs().max() == 0 and a.grad[keep].abs().max() > 0
    assert float(pose_distance(a.detach(), b, keep=torch.zeros(5, dtype=torch.bool))) == 0
    assert float(pose_distance(a.detach(), b, rotation_only=True, keep=keep)) == pytest.approx(
        float(100 * (wa - wb)[keep].abs().mean().detach()))
    with pytest.raises(ValueError, match="keep must be a \\(5,\\) bool"):
        pose_distance(a, b, keep=torch.ones(4, dtype=torch.bool))
    with pytest.raises(ValueError, match="keep must be"):
        pose_distance(a, b, keep=torch.ones(5))


def test_the_teacher_and_its_cache_give_the_same_masks():
    """SF-Net's flows through teacher_flows and through the teacher cache (first the computed masks, then the
    cached flows'): teacher_in_view's masks with the switch on, None with it off."""
    depth, K, T, flow = _case(B=2, seed=3)
    H, W = depth.shape[-2:]
    flow[1] = flow[1] + 1000  # thrown off
    sfnet = lambda tgt, src, seeds, mask: {"flow": src[:, :2]}  # the flow the sample's sources carry
    batch = {"image_tgt": torch.zeros(2, 3, H, W, dtype=depth.dtype), "key": ["a", "b"], "K": K,
             "images_src": torch.cat([flow, torch.zeros(2, 1, H, W, dtype=depth.dtype)], 1)[:, None],
             "seeds": torch.zeros(2, 1, 2, H, W, dtype=depth.dtype),
             "seed_mask": torch.zeros(2, 1, 1, H, W, dtype=depth.dtype)}
    for on in (False, True):
        cfg = load_config("configs/tiny.yaml", [f"loss.teacher_in_view={str(on).lower()}"])
        _, direct = teacher_flows(cfg, None, sfnet, batch)
        cache = TeacherCache()
        (f1,), first = cache(cfg, None, sfnet, batch)
        (f2,), second = cache(cfg, None, sfnet, batch)  # from the cache
        assert sorted(cache.flows) == ["a", "b"] and not cache.valid
        torch.testing.assert_close(f2, flow, rtol=0, atol=0)
        if not on:
            assert direct is None and first is None and second is None
            continue
        want = teacher_in_view(flow)
        assert float(want[0].min()) == 1 and float(want[1].max()) == 0
        for got in (direct, first, second):
            torch.testing.assert_close(got[0], want, rtol=0, atol=0)
    fb = [torch.ones(2, 1, H, W, dtype=depth.dtype)]
    fb[0][0, 0, 0, 0] = 0
    got = teacher_masks(load_config("configs/tiny.yaml", ["loss.teacher_in_view=true"]), [flow], fb)
    torch.testing.assert_close(got[0], fb[0] * teacher_in_view(flow), rtol=0, atol=0)
