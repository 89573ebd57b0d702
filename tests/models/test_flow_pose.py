"""models.flow_pose.flow_pose against the plain-torch rigid flow: the pose that made an exact flow is
recovered (rotation, translation direction, and its length given the depth), masked pixels do not
bend it, a pure rotation gets no translation, and stage 3 uses it with ``pose.source: flow``."""
import math

import pytest
import torch

from kernels.reference import rigid_flow_ref
from models.flow_pose import flow_pose
from models.transforms import pose_vec_to_mat


def _case(B=3, H=37, W=51, dtype=torch.float64, seed=0, t_scale=0.05):
    g = torch.Generator().manual_seed(seed)
    depth = 1.5 + 3 * torch.rand(B, 1, H, W, generator=g, dtype=dtype)
    K = torch.tensor([[41.0, 0.0, 25.3], [0, 43.0, 18.1], [0, 0, 1]], dtype=dtype).expand(B, 3, 3)
    T = pose_vec_to_mat(0.03 * torch.randn(B, 3, generator=g, dtype=dtype), t_scale * torch.randn(B, 3, generator=g, dtype=dtype))
    return depth, K, T, rigid_flow_ref(depth, K, T)[0]


def _rot_deg(A, B):
    cos = ((A[:, :3, :3].transpose(1, 2) @ B[:, :3, :3]).diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2
    return torch.rad2deg(torch.arccos(cos.clamp(-1, 1)))


def test_recovers_the_pose_of_an_exact_flow():
    depth, K, T, flow = _case()
    est = flow_pose(flow, K, depth, stride=1)
    assert _rot_deg(est, T).max() < 1e-3
    torch.testing.assert_close(est[:, :3, 3], T[:, :3, 3], rtol=0, atol=1e-6)
    # without the depth: the direction only, unit length
    unit = flow_pose(flow, K)
    torch.testing.assert_close(unit[:, :3, 3], T[:, :3, 3] / T[:, :3, 3].norm(dim=1, keepdim=True), rtol=0, atol=1e-5)
    # the joint (R, t) fit is what removes the bas-relief bias of the rotation-only (Kabsch) fit
    assert _rot_deg(flow_pose(flow, K, depth, joint=0), T).max() > 10 * _rot_deg(est, T).max()


def test_masked_pixels_do_not_bend_it_and_the_depth_scale_carries_over():
    depth, K, T, flow = _case(seed=1)
    bad = flow.clone()
    valid = torch.ones_like(depth)
    bad[:, :, :9] += 20.0 * torch.randn_like(bad[:, :, :9])
    valid[:, :, :9] = 0
    est = flow_pose(bad, K, 2.0 * depth, valid=valid)
    assert _rot_deg(est, T).max() < 1e-3
    torch.testing.assert_close(est[:, :3, 3], 2.0 * T[:, :3, 3], rtol=0, atol=1e-5)  # in the depth's units


def test_parallax_length_is_in_units_of_the_mean_inverse_depth():
    """Without a depth, the length is the parallax's: the translation over the depth, so it doubles
    with the translation, halves with the depth, and is near |t| mean(1 / depth)."""
    depth, K, T, flow = _case(seed=4)
    length = flow_pose(flow, K, length="parallax")[:, :3, 3].norm(dim=1)
    T2 = T.clone()
    T2[:, :3, 3] *= 2
    torch.testing.assert_close(flow_pose(rigid_flow_ref(depth, K, T2)[0], K, length="parallax")[:, :3, 3].norm(dim=1),
                               2 * length, rtol=0.15, atol=0)  # the joint fit converges less far at small parallax
    torch.testing.assert_close(flow_pose(rigid_flow_ref(2 * depth, K, T)[0], K, length="parallax")[:, :3, 3].norm(dim=1),
                               length / 2, rtol=0.15, atol=0)
    expected = T[:, :3, 3].norm(dim=1) * (1 / depth).mean((1, 2, 3))
    assert ((length - expected).abs() / expected).max() < 0.1


def test_pure_rotation_has_no_translation_and_float32_works():
    depth, K, T, _ = _case(B=2, H=29, W=41, dtype=torch.float32, seed=2)
    T[:, :3, 3] = 0
    flow = rigid_flow_ref(depth, K, T)[0]
    est = flow_pose(flow, K, depth)
    assert est.dtype == torch.float32
    assert _rot_deg(est, T).max() < 0.05
    assert est[:, :3, 3].norm(dim=1).max() < 1e-3 * depth.mean()


def test_stage3_uses_it_and_posenet_learns_it():
    from configs import load_config
    from training.networks import stage3_poses

    depth, K, T, flow = _case(B=2, seed=3)
    cfg = load_config("configs/tiny.yaml", ["pose.source=flow", "pose.flow_length=depth"])

    def posenet(tgt, src, flow):  # a stand-in PoseNet: the identity pose
        return {"T_src_tgt": torch.eye(4, dtype=depth.dtype).repeat(src.shape[0], 1, 1)}

    batch = {"image_tgt": torch.zeros(2, 3, *depth.shape[-2:], dtype=depth.dtype),
             "images_src": torch.zeros(2, 1, 3, *depth.shape[-2:], dtype=depth.dtype), "K": K}
    poses, net = stage3_poses(cfg, posenet, batch, [flow], depth)
    assert _rot_deg(poses[0], T).max() < 1e-3 and math.isclose(float(net[0][0, 0, 0]), 1.0)
    torch.testing.assert_close(poses[0][:, :3, 3], T[:, :3, 3], rtol=0, atol=1e-5)


def test_flow_pose_cache_gives_the_fit_of_each_sample_and_orientation_once():
    """pose.source flow with the parallax length: the cached poses equal flow_pose of the batch's own
    flows (mirrored by flip_batch, K with them), and a sample's fit runs once per orientation."""
    from configs import load_config
    from models.augment import flip_batch
    from training.caches import FlowPoseCache
    from training.networks import stage3_poses

    depth, K, T, flow = _case(B=3, seed=4)
    cfg = load_config("configs/tiny.yaml", ["pose.source=flow"])
    posenet = lambda tgt, src, f: {"T_src_tgt": torch.eye(4, dtype=depth.dtype).repeat(src.shape[0], 1, 1)}
    batch = {"image_tgt": torch.zeros(3, 3, *depth.shape[-2:], dtype=depth.dtype), "key": ["a", "b", "c"],
             "images_src": torch.zeros(3, 1, 3, *depth.shape[-2:], dtype=depth.dtype), "K": K}
    cache, fitted = FlowPoseCache(), []

    def counting(b, flows, fit):  # the cache, counting the rows it fits
        return cache(b, flows, lambda f, rows: fitted.extend(rows.tolist()) or fit(f, rows))

    torch.manual_seed(0)
    for step in range(5):
        fb, flows, _ = flip_batch(batch, [flow], None)
        got, _ = stage3_poses(cfg, posenet, fb, flows, depth, counting)
        # the fit of a sub-batch differs from the whole batch's in the last bit of float64
        torch.testing.assert_close(got[0], flow_pose(flows[0], fb["K"], length="parallax"), rtol=0, atol=1e-12)
    assert 3 < len(cache.poses) <= 6 and len(fitted) == len(cache.poses)  # each (key, orientation) once


def test_cached_depth_length_equals_the_whole_fit_and_flow_length_keeps_the_direction():
    """pose.flow_length depth with the cache: each sample's rotation and unit direction are fitted once,
    the length given the depth at every step; the poses equal flow_pose(flow, K, depth) of the batch.
    flow_length alone recovers the true length from an exact flow for any length of its input (the
    direction and rotation kept), leaves a zero translation zero and refuses a wrong shape."""
    from configs import load_config
    from models.flow_pose import flow_length
    from training.caches import FlowPoseCache
    from training.networks import stage3_poses

    depth, K, T, flow = _case(B=3, seed=5)
    cfg = load_config("configs/tiny.yaml", ["pose.source=flow", "pose.flow_length=depth"])
    posenet = lambda tgt, src, f: {"T_src_tgt": torch.eye(4, dtype=depth.dtype).repeat(src.shape[0], 1, 1)}
    batch = {"image_tgt": torch.zeros(3, 3, *depth.shape[-2:], dtype=depth.dtype), "key": ["a", "b", "c"],
             "images_src": torch.zeros(3, 1, 3, *depth.shape[-2:], dtype=depth.dtype), "K": K}
    cache = FlowPoseCache()
    for scale in (1.0, 0.5, 2.0):  # the depth changes from step to step, the cached fit does not
        got, _ = stage3_poses(cfg, posenet, batch, [flow], scale * depth, cache)
        torch.testing.assert_close(got[0], flow_pose(flow, K, scale * depth), rtol=0, atol=1e-12)
        torch.testing.assert_close(got[0][:, :3, 3], T[:, :3, 3] * scale, rtol=0, atol=1e-5 * scale)
    assert len(cache.poses) == 3 and float(cache.poses[("a", False)][0, :3, 3].norm()) == pytest.approx(1.0)

    wrong = T.clone()
    wrong[:, :3, 3] *= torch.tensor([0.1, 3.0, 40.0], dtype=T.dtype)[:, None]
    torch.testing.assert_close(flow_length(flow, K, depth, wrong), T, rtol=0, atol=1e-6)
    still = T.clone()
    still[:, :3, 3] = 0
    assert flow_length(flow, K, depth, still)[:, :3, 3].abs().max() == 0
    with pytest.raises(ValueError, match="depth must be"):
        flow_length(flow, K, depth[:, :, 1:], T)
    with pytest.raises(ValueError, match="T must be"):
        flow_length(flow, K, depth, T[:2])


def test_prefill_fills_both_caches_for_every_sample_and_orientation_and_keeps_the_rng(monkeypatch, caplog):
    """prefill_teacher before stage 3: the teacher cache holds SF-Net's flows of every sample, the pose
    cache flow_pose of each flow and of its mirror (flip_batch's flow and K), a step after it fits
    nothing, and the global RNG is where it was (the steps draw what they drew without it). Where the
    flows would not fit in the device's room it warns and fills nothing beyond its first batch."""
    import training.caches
    from configs import load_config
    from models.augment import flip_batch
    from training.caches import FlowPoseCache, TeacherCache, cache_room, prefill_teacher
    from training.networks import stage3_poses

    n, S = 5, 2
    depth, K, T, flow_a = _case(B=n, seed=7)
    flow_b = rigid_flow_ref(depth, K, T.inverse())[0]
    flows = torch.stack([flow_a, flow_b], 1)  # (n, S, 2, H, W)
    H, W = depth.shape[-2:]
    items = [{"key": f"s{i}", "image_tgt": torch.zeros(3, H, W, dtype=depth.dtype), "K": K[i],
              "images_src": torch.cat([flows[i], torch.zeros(S, 1, H, W, dtype=depth.dtype)], 1),
              "seeds": torch.zeros(S, 2, H, W, dtype=depth.dtype), "seed_mask": torch.zeros(S, 1, H, W, dtype=depth.dtype)}
             for i in range(n)]
    sfnet = lambda tgt, src, seeds, mask: {"flow": src[:, :2]}  # the flow the sample's sources carry
    cfg = load_config("configs/tiny.yaml", ["pose.source=flow", "pose.flow_length=depth", "augment.flip=true",
                                            "data.num_workers=0"])
    teacher, cache = TeacherCache(), FlowPoseCache()
    torch.manual_seed(3)
    before = torch.get_rng_state()
    assert prefill_teacher(cfg, None, sfnet, items, "cpu", teacher, cache, batch_size=2) == n
    assert torch.equal(torch.get_rng_state(), before)
    assert sorted(teacher.flows) == [f"s{i}" for i in range(n)] and len(cache.poses) == 2 * n
    whole = {"image_tgt": torch.zeros(n, 3, H, W, dtype=depth.dtype), "K": K, "key": [it["key"] for it in items]}
    for mirrored, (b, fl, _) in ((False, (whole, list(flows.unbind(1)), None)),
                                 (True, flip_batch(whole, list(flows.unbind(1)), None, p=1.0))):
        for i in range(n):
            torch.testing.assert_close(teacher.flows[f"s{i}"], flows[i], rtol=0, atol=0)
            for s in range(S):
                want = flow_pose(fl[s][i:i + 1], b["K"][i:i + 1])[0]
                torch.testing.assert_close(cache.poses[(f"s{i}", mirrored)][s], want, rtol=0, atol=1e-9)
    posenet = lambda tgt, src, f: {"T_src_tgt": torch.eye(4, dtype=depth.dtype).repeat(src.shape[0], 1, 1)}
    batch = {**whole, "images_src": torch.zeros(n, S, 3, H, W, dtype=depth.dtype)}
    fb, fl, _ = flip_batch(batch, list(flows.unbind(1)), None)
    fits = []
    got, _ = stage3_poses(cfg, posenet, fb, fl, depth, lambda b, f, fit: cache(b, f, lambda *a: fits.append(1) or fit(*a)))
    assert not fits
    torch.testing.assert_close(got[0], flow_pose(fl[0], fb["K"], depth), rtol=0, atol=1e-9)

    assert cache_room(torch.device("cpu")) > 2 ** 30
    room = n * S * flows[0, 0].nelement() * flows.element_size()  # all the flows
    monkeypatch.setattr(training.caches, "cache_room", lambda device: room - 1)  # one byte short
    teacher, cache = TeacherCache(), FlowPoseCache()
    assert prefill_teacher(cfg, None, sfnet, items, "cpu", teacher, cache, batch_size=2) == 0
    assert len(teacher.flows) == 2 and not cache.poses and "cached as the steps come" in caplog.text
    assert prefill_teacher(cfg, None, sfnet, items, "cpu", TeacherCache(room), FlowPoseCache(), batch_size=2) == n


def test_gt_rotation_diagnostic_keeps_the_true_rotation_and_fits_the_translation():
    """pose.source gt_rotation: the true rotation as it is and the translation the exact rigid flow
    implies given it, whose direction is the true one; PoseNet's poses come back for distillation."""
    from configs import ConfigError, load_config
    from training.networks import stage3_poses

    depth, K, T, flow = _case(B=2, seed=6)
    cfg = load_config("configs/tiny.yaml", ["pose.source=gt_rotation"])
    posenet = lambda tgt, src, f: {"T_src_tgt": torch.eye(4, dtype=depth.dtype).repeat(src.shape[0], 1, 1)}
    batch = {"image_tgt": torch.zeros(2, 3, *depth.shape[-2:], dtype=depth.dtype), "T_src_tgt": T[:, None],
             "images_src": torch.zeros(2, 1, 3, *depth.shape[-2:], dtype=depth.dtype), "K": K}
    poses, net = stage3_poses(cfg, posenet, batch, [flow], depth)
    torch.testing.assert_close(poses[0][:, :3, :3], T[:, :3, :3], rtol=0, atol=0)
    t, t_true = poses[0][:, :3, 3], T[:, :3, 3]
    cos = (t * t_true).sum(1) / (t.norm(dim=1) * t_true.norm(dim=1))
    assert cos.min() > 1 - 1e-8 and torch.equal(net[0], torch.eye(4, dtype=depth.dtype).repeat(2, 1, 1))
    with pytest.raises(ValueError, match="needs a teacher flow and the true poses"):
        stage3_poses(cfg, posenet, {k: v for k, v in batch.items() if k != "T_src_tgt"}, [flow], depth)
    with pytest.raises(ConfigError, match="gt_rotation .* supervision photometric"):
        load_config("configs/tiny.yaml", ["pose.source=gt_rotation", "supervision=photometric"])


def _room(B=4, H=48, W=64, seed=5):
    """A box room seen from inside (back wall, side walls, floor, ceiling: five planes), NYU-like
    intrinsics, handheld motion of adjacent frames (3-4 deg of turn, 3-5 cm of travel): the case where
    rotation and translation trade off along a flat valley of the epipolar residuals."""
    dt = torch.float64
    g = torch.Generator().manual_seed(seed)
    f = 0.81 * W
    K = torch.tensor([[f, 0.0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]], dtype=dt).expand(B, 3, 3)
    ys, xs = torch.meshgrid(torch.arange(H, dtype=dt), torch.arange(W, dtype=dt), indexing="ij")
    ray = torch.stack([(xs - K[0, 0, 2]) / f, (ys - K[0, 1, 2]) / f, torch.ones_like(xs)])  # z = 1
    depth = []
    for _ in range(B):
        back, left, right, floor, ceil = (torch.tensor([3.0, -1.6, 1.6, 1.2, -1.1], dtype=dt)
                                          + torch.tensor([1.5, 0.5, 0.5, 0.3, 0.3], dtype=dt) * torch.rand(5, generator=g, dtype=dt)).tolist()
        z = torch.full_like(xs, float(back))
        for axis, d in ((0, left), (0, right), (1, floor), (1, ceil)):
            hit = d / ray[axis]
            z = torch.where((hit > 0) & (hit < z), hit, z)
        depth.append(z)
    depth = torch.stack(depth)[:, None]
    rot = torch.deg2rad(torch.tensor(3.5, dtype=dt)) * torch.nn.functional.normalize(
        torch.tensor([0.2, 1.0, 0.1], dtype=dt) + 0.3 * torch.randn(B, 3, generator=g, dtype=dt), dim=1)
    tra = 0.04 * torch.nn.functional.normalize(torch.tensor([1.0, 0.1, 0.5], dtype=dt) + 0.5 * torch.randn(B, 3, generator=g, dtype=dt), dim=1)
    T = pose_vec_to_mat(rot, tra)
    return depth, K, T, rigid_flow_ref(depth, K, T)[0]


def test_recovers_the_pose_in_a_planar_room():
    """A room's few planes make the rotation-translation valley flat; the joint fit must still reach its
    minimum (a damped or single-start fit stops 0.2-1 deg and tens of degrees of direction short)."""
    depth, K, T, flow = _room()
    est = flow_pose(flow, K)
    assert _rot_deg(est, T).max() < 0.01
    cos = torch.nn.functional.cosine_similarity(est[:, :3, 3], T[:, :3, 3], dim=1)
    assert torch.rad2deg(torch.arccos(cos.clamp(-1, 1))).max() < 0.5


def test_white_noise_costs_the_rotation_little_in_a_planar_room():
    """The fit minimises the Sampson (first-order geometric) error: with 0.3 px of white noise on a
    room's flow the rotation stays within about 0.1 deg of the truth (0.03-0.3 deg over these six
    pairs). A fit of the algebraic epipolar residuals slides along the rotation-translation valley
    instead (0.4-0.8 deg and 35-90 deg of direction here; 0.7 deg on the synthetic ``quick`` set)."""
    depth, K, T, flow = _room(B=6, seed=7)
    noisy = flow + 0.3 * torch.randn(flow.shape, generator=torch.Generator().manual_seed(0), dtype=flow.dtype)
    est = flow_pose(noisy, K, stride=1)
    assert _rot_deg(est, T).median() < 0.2 and _rot_deg(est, T).max() < 0.4
    cos = torch.nn.functional.cosine_similarity(est[:, :3, 3], T[:, :3, 3], dim=1)
    assert torch.rad2deg(torch.arccos(cos.clamp(-1, 1))).median() < 15


def test_sampson_residuals_and_jacobian_match_the_pixel_form_and_autograd():
    """_sampson against an independent evaluation in pixel coordinates (the fundamental matrix
    F = K^-T [t]x R K^-1, residual q^T F p over the norm of its four pixel derivatives), and its
    Jacobian against torch.func.jacfwd of the residuals under the update it documents."""
    from torch.func import jacfwd

    from models.flow_pose import _sampson, _skew, _tangent
    from models.transforms import axis_angle_to_matrix

    g = torch.Generator().manual_seed(3)
    B, N, dt = 3, 11, torch.float64
    R = axis_angle_to_matrix(0.1 * torch.randn(B, 3, generator=g, dtype=dt))
    t = torch.nn.functional.normalize(torch.randn(B, 3, generator=g, dtype=dt), dim=-1)
    K = torch.tensor([[40.0, 0, 3.5], [0, 43.0, 2.5], [0, 0, 1]], dtype=dt)
    p = torch.cat([30 * torch.randn(B, N, 2, generator=g, dtype=dt), torch.ones(B, N, 1, dtype=dt)], -1)
    q = p + torch.cat([3 * torch.randn(B, N, 2, generator=g, dtype=dt), torch.zeros(B, N, 1, dtype=dt)], -1)
    K_inv = torch.linalg.inv(K)
    rt, rs = p @ K_inv.T, q @ K_inv.T
    f = torch.tensor([[40.0, 43.0]], dtype=dt).expand(B, 2)
    r, J = _sampson(R, t, rt, rs, f)
    Fm = K_inv.T @ _skew(t) @ R @ K_inv
    Fp, Ftq = p @ Fm.transpose(1, 2), torch.einsum("bni,bij->bnj", q, Fm)
    ref = (q * Fp).sum(-1) / (Fp[..., :2].square().sum(-1) + Ftq[..., :2].square().sum(-1)).sqrt()
    torch.testing.assert_close(r, ref)

    def res(d):
        Rn = axis_angle_to_matrix(d[:, :3]) @ R
        tn = torch.nn.functional.normalize(t + (_tangent(t) @ d[:, 3:, None])[..., 0], dim=-1)
        return _sampson(Rn, tn, rt, rs, f)[0]

    Jr = jacfwd(res)(torch.zeros(B, 5, dtype=dt))  # (B, N, B, 5)
    torch.testing.assert_close(J, torch.stack([Jr[b, :, b] for b in range(B)]))


def test_translation_given_a_rotation():
    """``rotation``: the rotation is used as given; from the exact flow and the true rotation the
    translation direction (and, with the depth, the translation) is exact; with a rotation 0.5 deg
    off it moves (the direction is that sensitive to the rotation); a wrong shape is refused."""
    depth, K, T, flow = _case(seed=6)
    unit = flow_pose(flow, K, rotation=T[:, :3, :3], stride=1)
    assert torch.equal(unit[:, :3, :3], T[:, :3, :3])
    torch.testing.assert_close(unit[:, :3, 3], T[:, :3, 3] / T[:, :3, 3].norm(dim=1, keepdim=True), rtol=0, atol=1e-6)
    full = flow_pose(flow, K, depth, rotation=T[:, :3, :3], stride=1)
    torch.testing.assert_close(full[:, :3, 3], T[:, :3, 3], rtol=0, atol=1e-6)
    off = pose_vec_to_mat(torch.tensor([0.0, math.radians(0.5), 0.0], dtype=T.dtype).expand(3, 3),
                          torch.zeros(3, 3, dtype=T.dtype))[:, :3, :3] @ T[:, :3, :3]
    moved = flow_pose(flow, K, rotation=off, stride=1)
    cos = torch.nn.functional.cosine_similarity(moved[:, :3, 3], T[:, :3, 3], dim=1)
    assert float(torch.rad2deg(torch.acos(cos.clamp(-1, 1))).max()) > 1.0
    import pytest
    with pytest.raises(ValueError, match=r"rotation must be \(B, 3, 3\) = \(3, 3, 3\); got \(3, 3\)"):
        flow_pose(flow, K, rotation=T[0, :3, :3])


def test_stage3_translation_from_the_flow_given_posenets_rotation():
    """pose.translation: flow: the losses get PoseNet's rotation (with its gradient) and the translation
    the exact flow implies given it (its direction exact); PoseNet's own pose comes back for the
    distillation; the config refuses it beside pose.source flow or pose.refine."""
    import pytest

    from configs import ConfigError, load_config
    from training.networks import stage3_poses

    depth, K, T, flow = _case(B=2, seed=7)
    cfg = load_config("configs/tiny.yaml", ["pose.translation=flow"])
    angle = torch.zeros(2, 3, dtype=depth.dtype, requires_grad=True)

    def posenet(tgt, src, flow):  # the true rotation (times a learnable one), no translation
        R = (pose_vec_to_mat(angle, torch.zeros(2, 3, dtype=depth.dtype)) @ T)[:, :3, :3]
        out = torch.eye(4, dtype=depth.dtype).repeat(2, 1, 1)
        return {"T_src_tgt": torch.cat([torch.cat([R, out[:, :3, 3:]], 2), out[:, 3:]], 1)}

    batch = {"image_tgt": torch.zeros(2, 3, *depth.shape[-2:], dtype=depth.dtype),
             "images_src": torch.zeros(2, 1, 3, *depth.shape[-2:], dtype=depth.dtype), "K": K}
    poses, net = stage3_poses(cfg, posenet, batch, [flow], depth)
    torch.testing.assert_close(poses[0][:, :3, :3], T[:, :3, :3], rtol=0, atol=1e-12)
    cos = torch.nn.functional.cosine_similarity(poses[0][:, :3, 3], T[:, :3, 3], dim=1)
    assert float(cos.detach().min()) > 1 - 1e-9
    assert float(net[0][:, :3, 3].detach().abs().max()) == 0.0
    poses[0][:, :3, :3].sum().backward()
    assert float(angle.grad.abs().sum()) > 0
    for bad in (["pose.source=flow"], ["pose.refine=2"]):
        with pytest.raises(ConfigError, match="pose.translation: flow takes PoseNet's rotation"):
            load_config("configs/tiny.yaml", ["pose.translation=flow", *bad])


def test_flow_rotation_of_a_pure_rotation():
    """flow_rotation: the rotation of an exact pure-rotation flow (the homography K R K^-1 whatever the
    depth) with no translation; the numpy fit of data.rotation (the parallax filter's) agrees on a noisy
    flow; a flow with parallax on a third of the pixels keeps the rotation close (the trimmed refits);
    a K of the wrong shape is refused by name."""
    import numpy as np
    import pytest

    from data.rotation import fit_rotation
    from models.flow_pose import flow_rotation

    depth, K, T, _ = _case(B=3, seed=11, t_scale=0.0)
    flow = rigid_flow_ref(depth, K, T)[0]
    est = flow_rotation(flow, K, stride=1)
    assert _rot_deg(est, T).max() < 1e-4
    assert float(est[:, :3, 3].abs().max()) == 0.0 and est.shape == (3, 4, 4)
    g = torch.Generator().manual_seed(2)
    noisy = flow + 0.2 * torch.randn(flow.shape, generator=g, dtype=flow.dtype)
    est = flow_rotation(noisy, K, stride=1, keep=1.0, iters=1)  # one plain fit, as the numpy reference below
    H, W = flow.shape[-2:]
    ys, xs = np.mgrid[0:H, 0:W]
    p = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    for b in range(3):
        q = p + noisy[b].reshape(2, -1).T.numpy()
        R_np, _ = fit_rotation(p, q, K[b].numpy(), keep=1.0, iters=1)
        assert np.degrees(np.arccos(np.clip((np.trace(R_np.T @ est[b, :3, :3].numpy()) - 1) / 2, -1, 1))) < 1e-3
    assert _rot_deg(est, T).max() < 0.05
    moved = T.clone()
    moved[:, :3, 3] = torch.tensor([0.3, 0.0, 0.0], dtype=T.dtype)
    mixed = flow.clone()
    mixed[:, :, : H // 3] = rigid_flow_ref(depth, K, moved)[0][:, :, : H // 3]
    assert _rot_deg(flow_rotation(mixed, K, stride=1), T).max() < 0.5 * _rot_deg(flow_rotation(mixed, K, stride=1, keep=1.0), T).min()
    with pytest.raises(ValueError, match=r"K must be \(B, 3, 3\)"):
        flow_rotation(flow, K[0])
