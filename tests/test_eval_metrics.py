"""eval.py's metric functions against hand-computed values."""
import math

import numpy as np
import pytest
import torch

from eval import crop_mask, depth_metrics, flow_epe, mean_metrics, pose_errors, textureless_mask


def test_depth_metrics_hand_computed():
    gt = np.array([[1.0, 2.0], [4.0, 0.0]])  # one invalid pixel
    pred = np.array([[1.1, 2.0], [2.0, 5.0]])
    m = depth_metrics(pred, gt, median_scaling=False)
    p, g = np.array([1.1, 2.0, 2.0]), np.array([1.0, 2.0, 4.0])
    assert m["n"] == 3 and m["scale"] == 1.0
    assert m["abs_rel"] == pytest.approx(np.mean(np.abs(p - g) / g))
    assert m["sq_rel"] == pytest.approx(np.mean((p - g) ** 2 / g))
    assert m["rms"] == pytest.approx(math.sqrt(np.mean((p - g) ** 2)))
    assert m["log10"] == pytest.approx(np.mean(np.abs(np.log10(p) - np.log10(g))))
    # ratios 1.1, 1, 2 -> d1 = 2/3, d2 (1.5625) = 2/3, d3 (1.953) = 2/3
    assert m["d1"] == pytest.approx(2 / 3) and m["d3"] == pytest.approx(2 / 3)


def test_median_scaling_and_caps():
    gt = np.full((4, 4), 2.0)
    m = depth_metrics(np.full((4, 4), 0.5), gt)  # any constant scale is undone by the median
    assert m["scale"] == pytest.approx(4.0) and m["abs_rel"] == pytest.approx(0.0) and m["d1"] == 1.0
    m = depth_metrics(np.full((4, 4), 50.0), gt, median_scaling=False, max_depth=10.0)  # clamped to 10
    assert m["abs_rel"] == pytest.approx(4.0)
    assert depth_metrics(np.ones((2, 2)), np.zeros((2, 2)))["n"] == 0


def test_crop_mask_nyu():
    m = crop_mask(480, 640, "nyu")
    assert m.sum() == (471 - 44) * (601 - 40) and m[44, 40] and not m[43, 40] and not m[44, 601]
    with pytest.raises(ValueError, match="crop"):
        crop_mask(4, 4, "bad")


def test_mean_metrics_skips_empty():
    rows = [{"abs_rel": 1.0, "n": 3}, {"abs_rel": 3.0, "n": 1}, {"abs_rel": float("nan"), "n": 0}]
    assert mean_metrics(rows) == {"abs_rel": 2.0, "images": 2}


def test_flow_epe():
    gt = torch.zeros(2, 3, 4)
    flow = torch.zeros(2, 3, 4)
    flow[0] = 3.0
    flow[1] = 4.0  # EPE 5 everywhere
    assert flow_epe(flow, gt) == pytest.approx(5.0)
    valid = torch.zeros(1, 3, 4)
    valid[0, 0, 0] = 1
    flow[:, 0, 0] = 0
    assert flow_epe(flow, gt, valid) == 0.0
    region = torch.ones(1, 3, 4, dtype=torch.bool)
    assert math.isnan(flow_epe(flow, gt, valid, ~region))


def test_pose_errors():
    def T(angle_deg, t):
        a = math.radians(angle_deg)
        M = torch.eye(4, dtype=torch.float64)
        M[:3, :3] = torch.tensor([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]], dtype=torch.float64)
        M[:3, 3] = torch.tensor(t, dtype=torch.float64)
        return M

    pred = torch.stack([T(10, [2.0, 0, 0]), T(0, [0, 1.0, 0])])
    gt = torch.stack([T(13, [1.0, 0, 0]), T(0, [1.0, 0, 0])])
    e = pose_errors(pred, gt)
    assert e["rot_deg"] == pytest.approx(1.5)  # (3 + 0) / 2
    assert e["trans_deg"] == pytest.approx(45.0)  # (0 + 90) / 2
    assert e["trans_deg_axis"] == pytest.approx(0.0, abs=1e-6)  # both true directions lie on x
    assert e["rot_gain"] == pytest.approx(10 / 13)  # (10 * 13 + 0) / 13^2
    assert "rot_deg_still" not in e  # every pair translates


def test_pose_errors_rotation_gain_and_pure_rotations():
    """rot_gain against numpy's least squares of random rotation vectors scaled by a known 0.7 plus
    noise (Rodrigues' formula written out here), and rot_deg_still, the pure-rotation pairs' mean error."""
    rng = np.random.default_rng(5)

    def rodrigues(w):
        th = np.linalg.norm(w)
        k = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / th
        return np.eye(3) + np.sin(th) * k + (1 - np.cos(th)) * k @ k

    wg = rng.normal(0, 0.05, (23, 3))
    wp = 0.7 * wg + rng.normal(0, 0.005, (23, 3))
    gt, pred = (torch.eye(4, dtype=torch.float64).repeat(23, 1, 1) for _ in range(2))
    gt[:, :3, :3] = torch.from_numpy(np.stack([rodrigues(w) for w in wg]))
    pred[:, :3, :3] = torch.from_numpy(np.stack([rodrigues(w) for w in wp]))
    gt[:, :3, 3] = torch.from_numpy(rng.normal(0, 0.1, (23, 3)))
    still = np.arange(23) % 4 == 0
    gt[torch.from_numpy(still), :3, 3] = 0.0
    e = pose_errors(pred, gt)
    assert e["rot_gain"] == pytest.approx((wp * wg).sum() / (wg * wg).sum(), rel=1e-9)
    assert 0.65 < e["rot_gain"] < 0.75
    err = [np.degrees(np.arccos(np.clip((np.trace(rodrigues(a).T @ rodrigues(b)) - 1) / 2, -1, 1)))
           for a, b in zip(wp[still], wg[still])]
    assert e["rot_deg_still"] == pytest.approx(np.mean(err), rel=1e-9)


def test_pose_errors_constant_axis_reference():
    """trans_deg_axis against an independent numpy computation (the principal axis by an eigen-
    decomposition of the directions' scatter), and exactly trans_deg for a predictor that says the
    axis with each pair's true sign."""
    g = torch.Generator().manual_seed(3)
    t = torch.randn(41, 3, generator=g, dtype=torch.float64) * torch.tensor([0.3, 0.1, 1.0], dtype=torch.float64)
    t[5] = 0.0  # a pure rotation: left out
    gt = torch.eye(4, dtype=torch.float64).repeat(41, 1, 1)
    gt[:, :3, 3] = t
    d = (t / t.norm(dim=1, keepdim=True).clamp(min=1e-12)).numpy()
    d = np.delete(d, 5, 0)
    w, v = np.linalg.eigh(d.T @ d)
    axis = v[:, -1]
    ref = np.degrees(np.arccos(np.clip(np.abs(d @ axis), 0, 1))).mean()
    pred = gt.clone()
    sign = torch.from_numpy(np.insert(np.sign(d @ axis), 5, 1.0))
    pred[:, :3, 3] = sign[:, None] * torch.from_numpy(axis)[None]
    e = pose_errors(pred, gt)
    assert e["trans_deg_axis"] == pytest.approx(ref, rel=1e-9)
    assert e["trans_deg"] == pytest.approx(ref, rel=1e-9)
    assert 10 < ref < 60


def test_textureless_mask():
    img = torch.full((3, 10, 12), 0.5)
    img[:, :, 6:] = torch.rand(3, 10, 6)
    m = textureless_mask(img)
    assert m[:, :4].all() and m[:, 7:].mean() < 0.5


def test_gt_flow_pair_matches_rigid_flow():
    """A plane at 2 m seen after a small translation: the pair's ground truth equals the rigid
    flow of the true pose, and a source depth that disagrees (an occluder) invalidates it."""
    from eval import gt_flow_pair
    from kernels.reference import rigid_flow_ref

    H, W = 12, 16
    K = torch.tensor([[20.0, 0, 7.5], [0, 20.0, 5.5], [0, 0, 1]], dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64)
    T[:3, 3] = torch.tensor([0.05, 0.0, 0.0])
    depth = torch.full((H, W), 2.0, dtype=torch.float64)
    flow, valid = gt_flow_pair(depth, depth, K, T)
    ref, _ = rigid_flow_ref(depth[None, None], K[None], T[None])
    sel = valid[0, 0] > 0
    assert sel.float().mean() > 0.8
    assert torch.allclose(flow[0][:, sel], ref[0][:, sel], atol=1e-5)
    occluded, valid2 = gt_flow_pair(depth, torch.full((H, W), 1.0, dtype=torch.float64), K, T)
    assert valid2.sum() == 0


def test_collapse_verdict_against_a_constant_depth():
    """With ground truth a depth has collapsed when it does not beat one constant depth per image
    (median-scaled, on the same images), however flat; without ground truth, when its CV is small.
    The constant itself, scored as a run, has collapsed by both tests."""
    from evaluation.evaluate import collapse_verdict

    gt = np.array([[1.0, 2.0], [3.0, 4.0]])
    const = depth_metrics(np.ones_like(gt), gt)
    flat_but_right = depth_metrics(gt ** 0.2, gt)  # the right order, 5x flatter in log depth
    assert flat_but_right["abs_rel"] < const["abs_rel"]
    cv = lambda d: float(d.std() / d.mean())
    assert cv(gt ** 0.2) < 0.2 < cv(gt)
    assert collapse_verdict(flat_but_right, const, cv(gt ** 0.2), 0.2) == (False, "AbsRel is not below a constant depth's")
    assert collapse_verdict(const, const, 0.0, 0.2)[0]
    inside_out = depth_metrics(1 / gt, gt)  # a spread depth that is worse than a constant
    assert collapse_verdict(inside_out, const, cv(1 / gt), 0.2)[0]
    assert collapse_verdict({}, {}, cv(gt ** 0.2), 0.2) == (True, "depth CV < 0.2")
    assert collapse_verdict({}, {}, cv(gt), 0.2) == (False, "depth CV < 0.2")
