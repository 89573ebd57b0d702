"""kernels.geometry (backproject, rigid_flow, depth_normals) against kernels.reference."""
from __future__ import annotations

import math

import pytest
import torch

from kernels._warp import wp
from kernels.geometry import RED_PIXELS, backproject, depth_normals, rigid_flow
from kernels.reference import MIN_DEPTH_Z, backproject_ref, depth_normals_ref, rigid_flow_ref
from tests.conftest import DEVICE, ON_CUDA, assert_close, noncontig

DTYPES = [torch.float32, torch.float64]
B, H, W = 2, 13, 17


# ----------------------------------------------------------------------------------------------
# input factories (shared with bench/bench_geometry.py). Each draws from torch's global CPU
# generator (seeded per test) and moves the result to ``device``: the same values on every device,
# and no dependence on the CUDA generator's state.


def make_camera(B: int, H: int, W: int, dtype=torch.float64, device=DEVICE) -> torch.Tensor:
    """(B, 3, 3) pinhole intrinsics: fx, fy in [100, 500], principal point within 5% of the centre."""
    cpu = dict(dtype=dtype, device="cpu")
    f = 100 + 400 * torch.rand(B, 2, **cpu)
    size = torch.tensor([W, H], **cpu)
    c = (size - 1) / 2 + (torch.rand(B, 2, **cpu) - 0.5) * 0.1 * size
    K = torch.zeros(B, 3, 3, **cpu)
    K[:, 0, 0], K[:, 1, 1] = f[:, 0], f[:, 1]
    K[:, :2, 2] = c
    K[:, 2, 2] = 1
    return K.to(device)


def make_depth(B: int, H: int, W: int, dtype=torch.float64, device=DEVICE) -> torch.Tensor:
    """(B, 1, H, W) depths uniform in [0.1, 10]."""
    return (0.1 + 9.9 * torch.rand(B, 1, H, W, dtype=dtype, device="cpu")).to(device)


def make_pose(B: int, dtype=torch.float64, device=DEVICE, max_deg: float = 3.0, max_m: float = 0.05) -> torch.Tensor:
    """(B, 4, 4) rigid motions: rotation by up to max_deg about a random axis, translation up to max_m."""
    f64 = dict(dtype=torch.float64, device="cpu")
    axis = torch.nn.functional.normalize(torch.randn(B, 3, **f64), dim=1)
    w = axis * math.radians(max_deg) * torch.rand(B, 1, **f64)
    skew = torch.zeros(B, 3, 3, **f64)
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    skew = skew - skew.transpose(1, 2)
    T = torch.eye(4, **f64).repeat(B, 1, 1)
    T[:, :3, :3] = torch.linalg.matrix_exp(skew)
    T[:, :3, 3] = (2 * torch.rand(B, 3, **f64) - 1) * max_m
    return T.to(dtype=dtype, device=device)


def _pose_behind(B: int, dtype) -> torch.Tensor:
    """Small motions, then batch 1 moved 5 m backwards: its points nearer than ~5 m fall behind the source."""
    T = make_pose(B, dtype)
    T[1, 2, 3] = -5.0
    return T


def _close(actual, expected, name=""):
    assert_close(actual.detach(), expected.detach(), name=name)


def _grads(out, inputs, grad_out):
    return torch.autograd.grad(out, inputs, grad_out, allow_unused=True, materialize_grads=True)


# ----------------------------------------------------------------------------------------------
# backproject


@pytest.mark.parametrize("size", [(H, W), (1, 5), (4, 1)], ids=lambda s: f"{s[0]}x{s[1]}")
@pytest.mark.parametrize("dtype", DTYPES)
def test_backproject_matches_reference(dtype, size):
    depth = noncontig(make_depth(B, *size, dtype)).requires_grad_()
    K_inv = noncontig(torch.linalg.inv(make_camera(B, *size, dtype))).requires_grad_()
    out, ref = backproject(depth, K_inv), backproject_ref(depth, K_inv)
    _close(out, ref, name="points")
    g = torch.randn_like(ref)
    for a, e, name in zip(_grads(out, (depth, K_inv), g), _grads(ref, (depth, K_inv), g), ("depth", "K_inv")):
        _close(a, e, name=f"grad {name}")


# Sizes whose pixels span several blocks of the camera-gradient reductions, the last one partial.
MULTI_BLOCK = (41, 2 * RED_PIXELS // 41 + 3)


@pytest.fixture(params=["one", "cooperative"] if not ON_CUDA else ["cuda"])
def reduction_blocks(request, monkeypatch):
    """The block reductions on the CPU run as one thread per block, or (wp.config.enable_cpu_blocks)
    as real blocks of RED_BLOCK lanes; on CUDA as real blocks."""
    if request.param == "cooperative":
        monkeypatch.setattr(wp.config, "enable_cpu_blocks", True)
    return request.param


@pytest.mark.parametrize("dtype", DTYPES)
def test_camera_gradient_reductions_over_blocks(dtype, reduction_blocks):
    """dL/dK_inv of backproject and dL/dT of rigid_flow, summed per block of pixels then over the
    blocks, against the references; non-contiguous inputs."""
    size = MULTI_BLOCK
    depth = noncontig(make_depth(B, *size, dtype)).requires_grad_()
    K = make_camera(B, *size, dtype)
    K_inv = noncontig(torch.linalg.inv(K)).requires_grad_()
    out, ref = backproject(depth, K_inv), backproject_ref(depth, K_inv)
    g = torch.randn_like(ref)
    for a, e, name in zip(_grads(out, (depth, K_inv), g), _grads(ref, (depth, K_inv), g), ("depth", "K_inv")):
        _close(a, e, name=f"backproject grad {name}")
    T = noncontig(make_pose(B, dtype)).requires_grad_()
    (flow, _), (flow_r, _) = rigid_flow(depth, K, T), rigid_flow_ref(depth, K, T)
    g = torch.randn_like(flow_r)
    for a, e, name in zip(_grads(flow, (depth, T), g), _grads(flow_r, (depth, T), g), ("depth", "T_src_tgt")):
        _close(a, e, name=f"rigid_flow grad {name}")


def test_backproject_reprojects_to_pixel_grid():
    K = make_camera(B, H, W)
    X = backproject(make_depth(B, H, W), torch.linalg.inv(K))
    p = torch.einsum("bij,bjhw->bihw", K, X)
    y, x = torch.meshgrid(torch.arange(H, dtype=X.dtype), torch.arange(W, dtype=X.dtype), indexing="ij")
    _close(p[:, :2] / p[:, 2:], torch.stack([x, y]).expand(B, 2, H, W).to(DEVICE))


def test_backproject_gradcheck():
    depth = make_depth(2, 3, 4).requires_grad_()
    K_inv = torch.linalg.inv(make_camera(2, 3, 4)).requires_grad_()
    assert torch.autograd.gradcheck(backproject, (depth, K_inv))


# ----------------------------------------------------------------------------------------------
# rigid_flow


@pytest.mark.parametrize(
    "behind, size",
    [(False, (H, W)), (True, (H, W)), (False, (1, 5)), (False, (4, 1))],
    ids=["in_front", "behind", "1x5", "4x1"],
)
@pytest.mark.parametrize("dtype", DTYPES)
def test_rigid_flow_matches_reference(dtype, behind, size):
    depth = noncontig(make_depth(B, *size, dtype)).requires_grad_()
    K = noncontig(make_camera(B, *size, dtype))
    T = noncontig(_pose_behind(B, dtype) if behind else make_pose(B, dtype)).requires_grad_()
    (flow, valid), (flow_r, valid_r) = rigid_flow(depth, K, T), rigid_flow_ref(depth, K, T)
    assert torch.equal(valid, valid_r)
    assert (valid_r[1] == 0).any() if behind else bool((valid_r == 1).all())
    assert not valid.requires_grad
    _close(flow, flow_r, name="flow")
    # The clamped flows behind the camera are ~1000x larger; check the valid ones on their own scale.
    _close(flow * valid_r, flow_r * valid_r, name="flow (valid)")
    g = torch.randn_like(flow_r)
    (gd, gT), (gd_r, gT_r) = _grads(flow, (depth, T), g), _grads(flow_r, (depth, T), g)
    _close(gd, gd_r, name="grad depth")
    _close(gd * valid_r, gd_r * valid_r, name="grad depth (valid)")
    _close(gT, gT_r, name="grad T_src_tgt")


def test_rigid_flow_gradient_at_the_clamp_follows_torch_clamp():
    # Depth 1e-3 under the identity pose gives z_s == 1e-3 exactly: valid is 0 but, as with
    # torch.clamp(min=...), the gradient still flows through z_s. (K^-1's last row, checked on the
    # CPU, is exactly (0, 0, 1).)
    K = make_camera(1, 4, 5, device="cpu")
    assert torch.equal(torch.linalg.inv(K)[0, 2], torch.tensor([0.0, 0.0, 1.0], dtype=K.dtype))
    K = K.to(DEVICE)
    depth = make_depth(1, 4, 5)
    depth[0, 0, 1, 2] = MIN_DEPTH_Z
    depth.requires_grad_()
    T = torch.eye(4, dtype=K.dtype, device=DEVICE)[None].requires_grad_()
    (flow, valid), (flow_r, valid_r) = rigid_flow(depth, K, T), rigid_flow_ref(depth, K, T)
    assert valid[0, 0, 1, 2] == 0 and torch.equal(valid, valid_r)
    g = torch.randn_like(flow)
    for a, e in zip(_grads(flow, (depth, T), g), _grads(flow_r, (depth, T), g)):
        _close(a, e)


def test_rigid_flow_identity_pose_is_zero():
    K = make_camera(B, H, W)
    flow, valid = rigid_flow(make_depth(B, H, W), K, torch.eye(4, dtype=K.dtype, device=DEVICE).repeat(B, 1, 1))
    assert flow.abs().max() < 1e-9
    assert bool((valid == 1).all())


def test_rigid_flow_sideways_translation_is_disparity():
    # X_s = X + (t_x, 0, 0) moves every pixel by fx t_x / depth along x only.
    K = make_camera(B, H, W)
    depth = make_depth(B, H, W)
    T = torch.eye(4, dtype=K.dtype, device=DEVICE).repeat(B, 1, 1)
    T[:, 0, 3] = torch.tensor([0.03, -0.07], dtype=K.dtype, device=DEVICE)
    flow, _ = rigid_flow(depth, K, T)
    expected_x = K[:, 0, 0].reshape(B, 1, 1, 1) * T[:, 0, 3].reshape(B, 1, 1, 1) / depth
    _close(flow, torch.cat([expected_x, torch.zeros_like(depth)], 1))


def test_rigid_flow_gradcheck():
    K = make_camera(2, 3, 4)
    T = make_pose(2, max_deg=5, max_m=0.1)
    T[1, 2, 3] = -5.0  # some points behind the source camera
    depth = make_depth(2, 3, 4).requires_grad_()
    T.requires_grad_()
    assert torch.autograd.gradcheck(lambda d, t: rigid_flow(d, K, t)[0], (depth, T))


def test_rigid_flow_gives_K_no_gradient():
    depth = make_depth(1, 3, 4).requires_grad_()
    K = make_camera(1, 3, 4).requires_grad_()
    flow, _ = rigid_flow(depth, K, make_pose(1))
    flow.sum().backward()
    assert K.grad is None and depth.grad is not None


# ----------------------------------------------------------------------------------------------
# depth_normals


@pytest.mark.parametrize("size", [(H, W), (2, 2), (2, 5), (5, 2)], ids=lambda s: f"{s[0]}x{s[1]}")
@pytest.mark.parametrize("dtype", DTYPES)
def test_depth_normals_matches_reference(dtype, size):
    h, w = size
    depth = noncontig(make_depth(B, h, w, dtype)).requires_grad_()
    K_inv = noncontig(torch.linalg.inv(make_camera(B, h, w, dtype)))
    out, ref = depth_normals(depth, K_inv), depth_normals_ref(depth, K_inv)
    _close(out, ref, name="normals")
    g = torch.randn_like(ref)
    _close(*_grads(out, depth, g), *_grads(ref, depth, g), name="grad depth")


def test_depth_normals_of_planes():
    K = make_camera(B, H, W)
    K_inv = torch.linalg.inv(K)
    like = dict(dtype=K.dtype, device=DEVICE)
    fronto = depth_normals(torch.full((B, 1, H, W), 3.0, **like), K_inv)
    _close(fronto, torch.tensor([0.0, 0.0, -1.0], **like).reshape(1, 3, 1, 1).expand(B, 3, H, W))
    # The plane n0 . X = -2 seen through the camera: depth = -2 / (n0 . K_inv [x, y, 1]).
    n0 = torch.nn.functional.normalize(torch.tensor([0.3, -0.2, -1.0], **like), dim=0)
    rays = backproject(torch.ones(B, 1, H, W, **like), K_inv)
    depth = -2.0 / torch.einsum("i,bihw->bhw", n0, rays).unsqueeze(1)
    _close(depth_normals(depth, K_inv), n0.reshape(1, 3, 1, 1).expand(B, 3, H, W))


def test_depth_normals_degenerate_tangents_match_reference():
    # Zero depth makes t_x = t_y = 0 around a patch: |n| < 1e-12, where the normalisation is clamped.
    depth = make_depth(B, H, W)
    depth[:, :, 3:7, 4:9] = 0
    depth.requires_grad_()
    K_inv = torch.linalg.inv(make_camera(B, H, W))
    out, ref = depth_normals(depth, K_inv), depth_normals_ref(depth, K_inv)
    assert (out[:, :, 4:6, 5:8] == 0).all()
    _close(out, ref)
    g = torch.randn_like(ref)
    _close(*_grads(out, depth, g), *_grads(ref, depth, g))


@pytest.mark.parametrize("size", [(3, 4), (2, 3)], ids=lambda s: f"{s[0]}x{s[1]}")
def test_depth_normals_gradcheck(size):
    # A plane plus noise: far from degenerate (parallel) tangents.
    K_inv = torch.linalg.inv(make_camera(2, *size))
    depth = (2.0 + 0.3 * torch.rand(2, 1, *size, dtype=torch.float64)).to(DEVICE).requires_grad_()
    assert torch.autograd.gradcheck(lambda d: depth_normals(d, K_inv), (depth,))


def test_depth_normals_gives_K_inv_no_gradient():
    depth = make_depth(1, 3, 4).requires_grad_()
    K_inv = torch.linalg.inv(make_camera(1, 3, 4)).requires_grad_()
    depth_normals(depth, K_inv).sum().backward()
    assert K_inv.grad is None and depth.grad is not None


# ----------------------------------------------------------------------------------------------
# bad input


def _bad_cases(matrix: str) -> dict:
    """name -> (depth, matrix argument, T_src_tgt, error, message pattern); ``matrix`` is K or K_inv."""
    depth, K, T = make_depth(2, 4, 5), make_camera(2, 4, 5), make_pose(2)
    nan_K = K.clone()
    nan_K[1, 0, 0] = float("nan")
    inf_T = T.clone()
    inf_T[0, 2, 3] = float("inf")
    cases = {
        "depth rank": (depth[:, 0], K, T, ValueError, "depth must be 4-D"),
        "depth channels": (depth.expand(2, 2, 4, 5), K, T, ValueError, "depth must have 1 channel"),
        "depth dtype": (depth.to(torch.int32), K, T, TypeError, "depth must be float32 or float64"),
        "depth device": (depth.to("meta"), K, T, ValueError, "depth must be on a CPU or CUDA device"),
        "matrix type": (depth, K.tolist(), T, TypeError, f"{matrix} must be a torch.Tensor"),
        "matrix shape": (depth, K[:, :2], T, ValueError, rf"{matrix} must be \(B, 3, 3\)"),
        "matrix batch": (depth, K[:1], T, ValueError, f"{matrix} batch size is 1"),
        "matrix dtype": (depth, K.float(), T, TypeError, f"{matrix} has dtype torch.float32"),
        "matrix non-finite": (depth, nan_K, T, ValueError, f"{matrix} must be finite"),
    }
    if matrix == "K":
        cases["T shape"] = (depth, K, T[:, :3], ValueError, r"T_src_tgt must be \(B, 4, 4\)")
        cases["T batch"] = (depth, K, T[:1], ValueError, "T_src_tgt batch size is 1")
        cases["T non-finite"] = (depth, K, inf_T, ValueError, "T_src_tgt must be finite")
    return cases


@pytest.mark.parametrize("case", list(_bad_cases("K")))
def test_rigid_flow_rejects_bad_input(case):
    depth, K, T, err, match = _bad_cases("K")[case]
    with pytest.raises(err, match=match):
        rigid_flow(depth, K, T)


@pytest.mark.parametrize("op", [backproject, depth_normals], ids=["backproject", "depth_normals"])
@pytest.mark.parametrize("case", list(_bad_cases("K_inv")))
def test_K_inv_ops_reject_bad_input(op, case):
    depth, K_inv, _, err, match = _bad_cases("K_inv")[case]
    with pytest.raises(err, match=match):
        op(depth, K_inv)


@pytest.mark.parametrize("size", [(1, 5), (4, 1)])
def test_depth_normals_rejects_single_row_or_column(size):
    with pytest.raises(ValueError, match="depth must be at least 2x2"):
        depth_normals(make_depth(1, *size), torch.linalg.inv(make_camera(1, *size)))


# ----------------------------------------------------------------------------------------------
# torch.library registration (schema, fake tensors, autograd, AOT dispatch)


@pytest.mark.parametrize("op", ["backproject", "rigid_flow", "depth_normals"])
def test_opcheck(op):
    depth = make_depth(2, 4, 5).requires_grad_()
    K = make_camera(2, 4, 5)
    args = {
        "backproject": (depth, torch.linalg.inv(K).requires_grad_()),
        "rigid_flow": (depth, K, make_pose(2).requires_grad_()),
        "depth_normals": (depth, torch.linalg.inv(K)),
    }[op]
    torch.library.opcheck(getattr(torch.ops.movingindoor, op).default, args)
