"""kernels.warping.bilinear_warp against the plain-torch reference and grid_sample, on the test device.

grid_sample, the independent check of the conventions, always runs on the CPU in float64: on CUDA,
``F.grid_sample(padding_mode="zeros", align_corners=True)`` dispatches to cuDNN's sampler, whose flow
gradient is another implementation's: in the H100 benchmark run (8x192x256) it differed from the op's
by 26 % (max relative) where the op and the reference agreed to 2e-7.
"""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from conftest import DEVICE, assert_close, noncontig

from bench.bench_warping import make_inputs as _make_inputs
from kernels.reference import bilinear_warp_ref
from kernels.warping import _bilinear_warp, _bilinear_warp_backward, bilinear_warp

DTYPES = (torch.float32, torch.float64)
PADDINGS = ("zeros", "border")


def make_inputs(*args, **kwargs):
    """bench_warping's factory (drawn on the CPU), on the test device."""
    return _make_inputs(*args, device=DEVICE, **kwargs)


def _fwd_bwd(fn, image, flow, padding, grad_out):
    warped, valid = fn(image, flow, padding)
    wanted = [t for t in (image, flow) if t.requires_grad]
    return warped.detach(), valid, torch.autograd.grad(warped, wanted, grad_out)


def _check_against(fn_ref, image, flow, padding, dtype):
    grad_out = torch.randn_like(image.detach())
    warped_ref, valid_ref, grads_ref = _fwd_bwd(fn_ref, image, flow, padding, grad_out)
    warped, valid, grads = _fwd_bwd(bilinear_warp, image, flow, padding, grad_out)
    assert_close(warped, warped_ref, dtype, "warped")
    assert torch.equal(valid, valid_ref), "valid"
    for g, g_ref, name in zip(grads, grads_ref, ("grad image", "grad flow")):
        assert_close(g, g_ref, dtype, name)
    return valid


def _grid_sample_warp(image, flow, padding):
    """The same warp through grid_sample on the CPU (differentiably moved there and back), the grid
    normalised for align_corners=True (H, W > 1)."""
    B, C, H, W = image.shape
    cpu_image, cpu_flow = image.cpu(), flow.cpu()
    y, x = torch.meshgrid(
        torch.arange(H, dtype=image.dtype), torch.arange(W, dtype=image.dtype), indexing="ij"
    )
    gx = 2 * (x + cpu_flow[:, 0]) / (W - 1) - 1
    gy = 2 * (y + cpu_flow[:, 1]) / (H - 1) - 1
    grid = torch.stack([gx, gy], -1)
    warped = F.grid_sample(cpu_image, grid, mode="bilinear", padding_mode=padding, align_corners=True)
    return warped.to(image.device), bilinear_warp_ref(image, flow.detach(), padding)[1]


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("padding", PADDINGS)
@pytest.mark.parametrize("C", [1, 3])
def test_matches_reference(C, padding, dtype):
    # flow std 6 px on a 13x17 image: a good share of the samples falls outside.
    image, flow = make_inputs(2, C, 13, 17, dtype=dtype, flow_scale=6.0)
    image, flow = (noncontig(t.detach()).requires_grad_() for t in (image, flow))
    valid = _check_against(bilinear_warp_ref, image, flow, padding, dtype)
    assert 0.1 < float(valid.mean()) < 0.9


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("padding", PADDINGS)
@pytest.mark.parametrize("hw", [(1, 1), (1, 17), (13, 1), (2, 2), (2, 7), (5, 2)])
def test_thin_images(hw, padding, dtype):
    image, flow = make_inputs(2, 3, *hw, dtype=dtype, flow_scale=1.5)
    _check_against(bilinear_warp_ref, image, flow, padding, dtype)


@pytest.mark.parametrize("padding", PADDINGS)
@pytest.mark.parametrize("hw", [(13, 17), (2, 2), (2, 5)])
def test_reference_equals_grid_sample(hw, padding):
    """The reference itself against grid_sample (float64), forward and both gradients."""
    image, flow = make_inputs(2, 3, *hw, dtype=torch.float64, flow_scale=6.0)
    _check_against(_grid_sample_warp, image, flow, padding, torch.float64)


@pytest.mark.parametrize("padding", PADDINGS)
def test_exact_border_gradient_convention(padding):
    """Samples exactly on the image border (x + u = 0 or W - 1, y + v = 0 or H - 1) and beyond.

    There the reference (torch.clamp) and grid_sample disagree on the flow gradient of border
    padding; the op follows grid_sample (0 on the border). Normalised coordinates of exactly 0 and
    W - 1 are exactly -1 and 1, so grid_sample sees the same points.
    """
    B, C, H, W = 1, 2, 5, 6
    image = torch.rand(B, C, H, W, dtype=torch.float64).to(DEVICE).requires_grad_()
    y, x = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    # Rows alternate targets: left edge, right edge, past the right edge; y on the top, bottom edge.
    tx = torch.tensor([0.0, W - 1.0, W + 0.5], dtype=torch.float64)[torch.arange(W) % 3].expand(H, W)
    ty = torch.tensor([0.0, H - 1.0, 0.3, -0.7, 2.5], dtype=torch.float64)[:, None].expand(H, W)
    flow = torch.stack([tx - x, ty - y])[None].to(DEVICE).requires_grad_()
    _check_against(_grid_sample_warp, image, flow, padding, torch.float64)


@pytest.mark.parametrize("padding", PADDINGS)
def test_gradcheck_float64(padding):
    B, C, H, W = 1, 2, 4, 5
    g = torch.Generator().manual_seed(1)
    image = torch.rand(B, C, H, W, generator=g, dtype=torch.float64, device="cpu").to(DEVICE).requires_grad_()
    # Integer displacements plus fractions in [0.2, 0.8]: no sample point near a floor() jump or
    # the clamp edges, where the function is not differentiable.
    whole = torch.randint(-3, 4, (B, 2, H, W), generator=g, device="cpu").to(torch.float64)
    frac = 0.2 + 0.6 * torch.rand(B, 2, H, W, generator=g, dtype=torch.float64, device="cpu")
    flow = (whole + frac).to(DEVICE).requires_grad_()
    assert torch.autograd.gradcheck(lambda i, f: bilinear_warp(i, f, padding)[0], (image, flow))


def test_image_without_grad_and_valid_without_grad():
    """Warping a data image: the scatter is skipped, the flow gradient is unchanged; valid is a constant."""
    image, flow = make_inputs(2, 3, 13, 17, dtype=torch.float64, flow_scale=6.0)
    image = image.detach()
    _check_against(bilinear_warp_ref, image, flow, "zeros", torch.float64)
    warped, valid = bilinear_warp(image, flow)
    assert warped.requires_grad and not valid.requires_grad


def test_flow_gradient_deterministic():
    image, flow = make_inputs(2, 3, 13, 17, flow_scale=6.0)
    warped, _ = bilinear_warp(image, flow)
    grad_out = torch.randn_like(warped)
    first = torch.autograd.grad(bilinear_warp(image, flow)[0], flow, grad_out)[0]
    second = torch.autograd.grad(bilinear_warp(image, flow)[0], flow, grad_out)[0]
    assert torch.equal(first, second)


@pytest.mark.parametrize("image_grad", [True, False])
def test_custom_op_registration(image_grad):
    """Schema, fake (meta) kernels, autograd registration and AOT dispatch of both custom ops."""
    image, flow = make_inputs(2, 3, 5, 6, dtype=torch.float64, flow_scale=2.0)
    image.requires_grad_(image_grad)
    torch.library.opcheck(_bilinear_warp.op, (image, flow, True))
    grad_out = torch.randn_like(image.detach())
    torch.library.opcheck(_bilinear_warp_backward.op, (grad_out, image.detach(), flow.detach(), False, image_grad))


def _bad_inputs():
    image = torch.rand(2, 3, 6, 7).to(DEVICE)
    flow = torch.rand(2, 2, 6, 7).to(DEVICE)
    yield "image_3d", (image[0], flow), {}, ValueError, r"^image must be 4-D"
    yield "image_list", (image.tolist(), flow), {}, TypeError, r"^image must be a torch.Tensor"
    yield "image_int", (image.to(torch.int32), flow), {}, TypeError, r"^image must be float32 or float64"
    yield "flow_channels", (image, flow[:, :1]), {}, ValueError, r"^flow must have 2 channel"
    yield "flow_dtype", (image, flow.double()), {}, TypeError, r"^flow has dtype torch.float64"
    yield "flow_device", (image, flow.to("meta")), {}, ValueError, r"^flow must be on a CPU or CUDA device"
    yield "flow_batch", (image, flow[:1]), {}, ValueError, r"^flow batch size"
    yield "flow_height", (image, flow[:, :, :5]), {}, ValueError, r"^flow height"
    yield "flow_width", (image, flow[..., :5]), {}, ValueError, r"^flow width"
    yield "padding_name", (image, flow), {"padding": "reflection"}, ValueError, r"^padding must be one of"
    yield "padding_type", (image, flow), {"padding": 0}, ValueError, r"^padding must be one of"


@pytest.mark.parametrize(
    "args, kwargs, error, match", [c[1:] for c in _bad_inputs()], ids=[c[0] for c in _bad_inputs()]
)
def test_bad_inputs(args, kwargs, error, match):
    with pytest.raises(error, match=match):
        bilinear_warp(*args, **kwargs)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_device_mismatch():
    with pytest.raises(ValueError, match=r"^flow is on cuda"):
        bilinear_warp(torch.rand(1, 1, 4, 4), torch.rand(1, 2, 4, 4, device="cuda"))
