"""models.pose_solver.solve_pose against the plain-torch rigid flow: it recovers the pose that made
a flow from its depth, ignores masked and outlying pixels, and works in float32 on odd sizes."""
import torch

from kernels.reference import rigid_flow_ref
from models.pose_solver import solve_pose
from models.transforms import pose_vec_to_mat


def _case(B=3, H=37, W=51, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    depth = 1 + 3 * torch.rand(B, 1, H, W, generator=g, dtype=dtype)
    K = torch.tensor([[41.0, 0.2, 25.3], [0, 43.0, 18.1], [0, 0, 1]], dtype=dtype).expand(B, 3, 3)
    T = pose_vec_to_mat(0.05 * torch.randn(B, 3, generator=g, dtype=dtype), 0.08 * torch.randn(B, 3, generator=g, dtype=dtype))
    return depth, K, T, rigid_flow_ref(depth, K, T)[0]


def test_recovers_the_pose_of_an_exact_flow():
    depth, K, T, flow = _case()
    eye = torch.eye(4, dtype=depth.dtype).expand_as(T)
    assert (solve_pose(depth, flow, K, eye, iters=1) - T).abs().max() > 1e-6  # one step is not enough ...
    torch.testing.assert_close(solve_pose(depth, flow, K, eye, iters=6, stride=1), T, rtol=0, atol=1e-9)  # ... six are


def test_masked_and_outlying_pixels_do_not_bend_it():
    depth, K, T, flow = _case(seed=1)
    bad = flow.clone()
    valid = torch.ones_like(depth)
    bad[:, :, :10] += 25.0  # a band of wrong flow
    valid[:, :, :10] = 0
    eye = torch.eye(4, dtype=depth.dtype).expand_as(T)
    torch.testing.assert_close(solve_pose(depth, bad, K, eye, valid=valid, iters=6), T, rtol=0, atol=1e-8)
    # unmasked, a few wrong pixels: the Huber weights keep the pose close
    few = flow.clone()
    few[:, :, 5, ::7] += 30.0
    err = (solve_pose(depth, few, K, eye, iters=8) - T).abs().max()
    assert err < 2e-3


def test_float32_odd_sizes_and_translation_units():
    depth, K, T, flow = _case(B=2, H=23, W=29, dtype=torch.float32, seed=2)
    eye = torch.eye(4).expand_as(T)
    out = solve_pose(depth, flow, K, eye, iters=6)
    assert out.dtype == torch.float32
    torch.testing.assert_close(out, T, rtol=0, atol=1e-4)
    # a depth twice as far explains the same flow with twice the translation
    T2 = solve_pose(2 * depth, flow, K, eye, iters=6)
    torch.testing.assert_close(T2[:, :3, 3], 2 * T[:, :3, 3], rtol=0, atol=2e-4)


def test_translation_only_keeps_the_rotation_and_recovers_the_translation():
    """dof="translation": started from the true rotation and a wrong translation, the exact flow gives
    back the true translation, and the rotation is T_init's to the last bit; started from a wrong
    rotation, the rotation stays wrong (it is not fitted)."""
    depth, K, T, flow = _case(seed=3)
    init = T.clone()
    init[:, :3, 3] = 0.0
    out = solve_pose(depth, flow, K, init, iters=8, stride=1, dof="translation")
    assert torch.equal(out[:, :3, :3], T[:, :3, :3])
    torch.testing.assert_close(out[:, :3, 3], T[:, :3, 3], rtol=0, atol=1e-8)
    tilted = pose_vec_to_mat(torch.tensor([[0.01, 0.0, 0.0]], dtype=T.dtype).expand(3, 3),
                             torch.zeros(3, 3, dtype=T.dtype)) @ init
    out2 = solve_pose(depth, flow, K, tilted, iters=8, dof="translation")
    assert torch.equal(out2[:, :3, :3], tilted[:, :3, :3])
    import pytest
    with pytest.raises(ValueError, match="dof must be 'all', 'translation', 'rotation' or 'length', got 'rot'"):
        solve_pose(depth, flow, K, init, dof="rot")


def test_rotation_only_turns_the_source_camera_about_its_centre():
    """dof="rotation": the true pose with its source camera turned by about 1.4 deg comes back from
    the exact flow, the camera centre (-R^T t) kept to the last bits; a wrong centre stays wrong."""
    depth, K, T, flow = _case(seed=5)
    turn = pose_vec_to_mat(torch.tensor([[0.01, -0.02, 0.005]], dtype=T.dtype).expand(3, 3), torch.zeros(3, 3, dtype=T.dtype))
    init = turn @ T
    out = solve_pose(depth, flow, K, init, iters=6, stride=1, dof="rotation")
    torch.testing.assert_close(out, T, rtol=0, atol=1e-9)
    centre = lambda P: -(P[:, :3, :3].transpose(1, 2) @ P[:, :3, 3:])[..., 0]  # noqa: E731
    torch.testing.assert_close(centre(out), centre(init), rtol=0, atol=1e-12)
    moved = init.clone()
    moved[:, :3, 3] += 0.05
    out2 = solve_pose(depth, flow, K, moved, iters=6, dof="rotation")
    torch.testing.assert_close(centre(out2), centre(moved), rtol=0, atol=1e-12)
    assert (out2 - T).abs().max() > 1e-3



def test_length_only_scales_the_translation():
    """dof="length": the true pose with its translation 0.55x or 1.7x as long comes back from the exact
    flow, the rotation to the last bit; a wrong direction stays wrong (the fit only scales it), and
    a factor beyond [1/4, 4] is held at the bound."""
    depth, K, T, flow = _case(seed=7)
    for f in (0.55, 1.7):
        init = T.clone()
        init[:, :3, 3] *= f
        out = solve_pose(depth, flow, K, init, iters=6, stride=1, dof="length")
        assert torch.equal(out[:, :3, :3], T[:, :3, :3])
        torch.testing.assert_close(out, T, rtol=0, atol=1e-9)
    bent = T.clone()
    bent[:, :3, 3] = torch.flip(T[:, :3, 3], [1])
    out = solve_pose(depth, flow, K, bent, iters=6, dof="length")
    cos = (out[:, :3, 3] * bent[:, :3, 3]).sum(1) / (out[:, :3, 3].norm(dim=1) * bent[:, :3, 3].norm(dim=1))
    torch.testing.assert_close(cos, torch.ones_like(cos))
    tiny = T.clone()
    tiny[:, :3, 3] *= 0.01
    out = solve_pose(depth, flow, K, tiny, iters=6, dof="length")
    torch.testing.assert_close(out[:, :3, 3], 4 * tiny[:, :3, 3])

def test_stage3_translation_refine_keeps_posenet_rotation_differentiable():
    """pose.refine with refine_dof translation in stage 3: the pose the losses use has PoseNet's
    rotation (with its gradient, so the losses still teach it) and the translation fitted to the
    flow given the depth (a constant)."""
    from configs import load_config
    from training.networks import stage3_poses

    depth, K, T, flow = _case(B=2, seed=4)
    cfg = load_config("configs/tiny.yaml", ["pose.refine=6", "pose.refine_dof=translation"])
    angle = torch.zeros(2, 3, dtype=depth.dtype, requires_grad=True)

    def posenet(tgt, src, flow):  # a stand-in PoseNet: the true rotation (times a learnable one), no translation
        out = pose_vec_to_mat(angle, torch.zeros(2, 3, dtype=depth.dtype)) @ T
        out = torch.cat([torch.cat([out[:, :3, :3], torch.zeros(2, 3, 1, dtype=depth.dtype)], 2), out[:, 3:]], 1)
        return {"T_src_tgt": out}

    batch = {"image_tgt": torch.zeros(2, 3, *depth.shape[-2:], dtype=depth.dtype),
             "images_src": torch.zeros(2, 1, 3, *depth.shape[-2:], dtype=depth.dtype), "K": K}
    poses, net = stage3_poses(cfg, posenet, batch, [flow], depth)
    torch.testing.assert_close(poses[0][:, :3, :3], T[:, :3, :3], rtol=0, atol=1e-12)
    torch.testing.assert_close(poses[0][:, :3, 3], T[:, :3, 3], rtol=0, atol=1e-6)
    assert float(net[0][:, :3, 3].detach().abs().max()) == 0.0
    poses[0][:, :3, :3].sum().backward()
    assert angle.grad is not None and float(angle.grad.abs().sum()) > 0


def test_projection_jacobian_matches_autograd_of_the_projection():
    """models.transforms.projection_jacobian (both Gauss-Newton fits use it) against autograd's Jacobian
    of q = pi(K exp([w, v]) X) at (w, v) = 0, with a skewed K and an odd number of points."""
    from models.transforms import projection_jacobian

    g = torch.Generator().manual_seed(3)
    B, N = 2, 7
    X = torch.rand(B, N, 3, generator=g, dtype=torch.float64) * torch.tensor([2.0, 2.0, 3.0], dtype=torch.float64) \
        + torch.tensor([-1.0, -1.0, 1.0], dtype=torch.float64)
    K = torch.tensor([[[90.0, 1.5, 40.0], [0.0, 80.0, 30.0], [0.0, 0.0, 1.0]]], dtype=torch.float64).repeat(B, 1, 1)
    K[1, 0, 0] = 70.0

    def project(xi):  # xi (B, 6) -> q (B, N, 2)
        T = pose_vec_to_mat(xi[:, :3], xi[:, 3:])
        Xs = X @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]
        return (Xs @ K[:, :2].transpose(1, 2)) / Xs[..., 2:]

    full = torch.autograd.functional.jacobian(project, torch.zeros(B, 6, dtype=torch.float64))  # (B, N, 2, B, 6)
    want = torch.stack([full[b, :, :, b] for b in range(B)])
    torch.testing.assert_close(projection_jacobian(X, K), want, rtol=1e-9, atol=1e-9)
