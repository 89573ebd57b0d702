"""kernels.photometric (ssim, photometric_error) against the plain-torch references, on the test device.

Every test runs once per implementation (``kernels.photometric.VARIANT``: ``pixel``, the default, and
``rows``)."""
from __future__ import annotations

import functools

import pytest
import torch
import torch.nn.functional as F
from conftest import DEVICE, ON_CUDA, assert_close, cpu_only, noncontig

from bench.bench_ssim import make_inputs as _make_inputs
import kernels.photometric as photometric
from kernels.reference import SSIM_C1, SSIM_C2, photometric_error_ref, ssim_ref
from kernels.photometric import (
    _photometric_error,
    _photometric_error_backward,
    _ssim,
    _ssim_backward,
    photometric_error,
    ssim,
)

DTYPES = (torch.float32, torch.float64)
VARIANTS = ("rows", "pixel")
OPS = {"ssim": (ssim, ssim_ref), "photometric_error": (photometric_error, photometric_error_ref)}


@pytest.fixture(params=VARIANTS, autouse=True)
def variant(request, monkeypatch):
    """Runs every test once per implementation."""
    monkeypatch.setattr(photometric, "VARIANT", request.param)
    return request.param


def make_inputs(*args, **kwargs):
    """bench_ssim's factory (drawn on the CPU), on the test device."""
    return _make_inputs(*args, device=DEVICE, **kwargs)


def _fwd_bwd(fn, a, b, grad_out):
    out = fn(a, b)
    return out.detach(), torch.autograd.grad(out, (a, b), grad_out)


def _check_against_reference(op, a, b, dtype):
    fn, fn_ref = OPS[op]
    out_ref = fn_ref(a, b)
    grad_out = torch.randn_like(out_ref)
    out_ref, grads_ref = _fwd_bwd(fn_ref, a, b, grad_out)
    out, grads = _fwd_bwd(fn, a, b, grad_out)
    assert_close(out, out_ref, dtype, f"{op} output")
    assert_close(grads[0], grads_ref[0], dtype, f"{op} grad 1st")
    assert_close(grads[1], grads_ref[1], dtype, f"{op} grad 2nd")


def _unclamped_dissimilarity(x, y):
    """(1 - SSIM) / 2 before the clamp, written like the reference (to find where the clamp acts)."""
    pool = lambda t: F.avg_pool2d(F.pad(t, (1, 1, 1, 1), mode="reflect"), 3, 1)  # noqa: E731
    mx, my = pool(x), pool(y)
    sx, sy, sxy = pool(x * x) - mx**2, pool(y * y) - my**2, pool(x * y) - mx * my
    n = (2 * mx * my + SSIM_C1) * (2 * sxy + SSIM_C2)
    return (1 - n / ((mx**2 + my**2 + SSIM_C1) * (sx + sy + SSIM_C2))) / 2


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("C", [1, 3])
@pytest.mark.parametrize("op", OPS)
def test_matches_reference(op, C, dtype):
    a, b = make_inputs(2, C, 13, 17, dtype=dtype)
    a, b = (noncontig(t.detach()).requires_grad_() for t in (a, b))
    _check_against_reference(op, a, b, dtype)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("hw", [(8, 5), (9, 4), (16, 3), (23, 6), (41, 7)])
@pytest.mark.parametrize("op", OPS)
def test_row_blocks(op, hw, dtype):
    """Heights around and across the ``rows`` kernels' blocks of ROWS = 8 rows (whole, one row more,
    two blocks, partial last blocks): each block's first and last rows read the neighbouring blocks'."""
    a, b = make_inputs(2, 2, *hw, dtype=dtype)
    _check_against_reference(op, noncontig(a.detach()).requires_grad_(), b, dtype)


@cpu_only("bitwise agreement of the two variants holds where no compiler contracts their sums differently")
@pytest.mark.parametrize("op", OPS)
def test_variants_bitwise_equal(op, monkeypatch):
    """Both implementations sum every window and every gather in the same order."""
    a, b = make_inputs(2, 3, 19, 11)
    fn = OPS[op][0]
    grad_out = torch.randn_like(fn(a, b))
    results = []
    for v in VARIANTS:
        monkeypatch.setattr(photometric, "VARIANT", v)
        out, grads = _fwd_bwd(fn, a, b, grad_out)
        results.append((out, *grads))
    assert all(torch.equal(r, p) for r, p in zip(*results))


def test_variant_setting_checked(monkeypatch):
    monkeypatch.setattr(photometric, "VARIANT", "fast")
    with pytest.raises(ValueError, match="VARIANT must be 'rows' or 'pixel'"):
        ssim(*make_inputs(1, 1, 4, 4))


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("hw", [(2, 2), (2, 5), (3, 2), (3, 3), (4, 6)])
@pytest.mark.parametrize("op", OPS)
def test_small_images(op, hw, dtype):
    """Reflection padding makes windows read a pixel twice at H or W of 2 and 3."""
    _check_against_reference(op, *make_inputs(2, 3, *hw, dtype=dtype), dtype)


@pytest.mark.parametrize("alpha", [0.0, 0.5, 1.0])
def test_photometric_alpha(alpha):
    a, b = make_inputs(2, 3, 7, 9, dtype=torch.float64)
    fn = functools.partial(photometric_error, alpha=alpha)
    fn_ref = functools.partial(photometric_error_ref, alpha=alpha)
    grad_out = torch.randn(2, 1, 7, 9, dtype=torch.float64).to(DEVICE)
    out_ref, grads_ref = _fwd_bwd(fn_ref, a, b, grad_out)
    out, grads = _fwd_bwd(fn, a, b, grad_out)
    assert_close(out, out_ref, name="output")
    assert_close(grads[0], grads_ref[0], name="grad target")
    assert_close(grads[1], grads_ref[1], name="grad warped")


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("op", OPS)
def test_identical_regions(op, dtype):
    """Where warped == target the dissimilarity is exactly 0 (the clamp's edge, which passes the
    gradient) and |target - warped| has derivative 0; round-off pushes some values below 0."""
    a, b = make_inputs(2, 3, 13, 17, dtype=dtype, noise=1e-4)
    with torch.no_grad():
        b[..., 3:9, 4:12] = a[..., 3:9, 4:12]
    if dtype == torch.float32:
        if ON_CUDA:
            pytest.skip(
                "CPU-only check: at float32 the clamp's decisions here are round-off of the variances, "
                "which the CUDA compiler (FMA contraction) and torch's CUDA pooling round differently "
                "from each other; float64 runs"
            )
        assert (_unclamped_dissimilarity(a, b) < 0).any(), "the clamp should act somewhere"
    _check_against_reference(op, a, b, dtype)


@cpu_only(
    "the float32 variances are pure round-off here, and which windows leave [0, 1] depends on how each "
    "backend rounds; only the CPU backend rounds the op's statistics like the reference's"
)
@pytest.mark.parametrize("op", OPS)
def test_clamp_blocks_gradient(op):
    """Far from [0, 1] the float32 variances E[x^2] - mu^2 are round-off, and (1 - SSIM) / 2 leaves
    [0, 1] by a margin; there the clamp must pass no gradient to the window statistics."""
    g = torch.Generator().manual_seed(0)
    a = (100 + 0.05 * torch.rand(2, 3, 13, 17, generator=g, device="cpu")).requires_grad_()
    b = (100 + 0.05 * torch.rand(2, 3, 13, 17, generator=g, device="cpu")).requires_grad_()
    v = _unclamped_dissimilarity(a.detach(), b.detach())
    assert (v < -1e-3).any() and (v > 1 + 1e-3).any()
    clamped = (v < -1e-3) | (v > 1 + 1e-3)
    fn, fn_ref = OPS[op]
    if op == "photometric_error":
        clamped = clamped.all(1, keepdim=True)
        assert clamped.sum() >= 5
    # The upstream gradient reaches only clamped pixels: the SSIM part of the gradient is exactly 0.
    grad_out = torch.randn(clamped.shape) * clamped
    out_ref, grads_ref = _fwd_bwd(fn_ref, a, b, grad_out)
    out, grads = _fwd_bwd(fn, a, b, grad_out)
    assert_close(out, out_ref, name="output")
    for grad, grad_ref in zip(grads, grads_ref):
        if op == "ssim":
            assert torch.equal(grad, torch.zeros_like(grad)) and torch.equal(grad_ref, torch.zeros_like(grad))
        else:
            assert_close(grad, grad_ref, name="grad")


@pytest.mark.parametrize("hw", [(4, 5), (2, 3)])
@pytest.mark.parametrize("op", OPS)
def test_gradcheck_float64(op, hw):
    a, b = make_inputs(1, 2, *hw, dtype=torch.float64, noise=0.3, seed=3)
    assert torch.autograd.gradcheck(OPS[op][0], (a, b))


@pytest.mark.parametrize("op", OPS)
def test_backward_bitwise_reproducible(op):
    a, b = make_inputs(2, 3, 13, 17)
    fn = OPS[op][0]
    grad_out = torch.randn_like(fn(a, b))
    first = torch.autograd.grad(fn(a, b), (a, b), grad_out)
    second = torch.autograd.grad(fn(a, b), (a, b), grad_out)
    assert all(torch.equal(g1, g2) for g1, g2 in zip(first, second))


def test_custom_op_registration(variant):
    """Schema, fake (meta) kernels, autograd registration and AOT dispatch of the four custom ops."""
    a, b = make_inputs(2, 3, 4, 5, dtype=torch.float64)
    rows = variant == "rows"
    torch.library.opcheck(_ssim.op, (a, b, rows))
    torch.library.opcheck(_photometric_error.op, (a, b, 0.85, rows))
    a, b = a.detach(), b.detach()
    torch.library.opcheck(_ssim_backward.op, (torch.randn_like(a), a, b, rows))
    grad = torch.randn(2, 1, 4, 5, dtype=a.dtype).to(DEVICE)
    torch.library.opcheck(_photometric_error_backward.op, (grad, a, b, 0.85, rows))


def _bad_inputs():
    x = torch.rand(2, 3, 6, 7).to(DEVICE)
    y = torch.rand(2, 3, 6, 7).to(DEVICE)
    for op, (na, nb) in (("ssim", ("x", "y")), ("photometric_error", ("target", "warped"))):
        yield f"{op}-a_3d", op, (x[0], y), {}, ValueError, rf"^{na} must be 4-D"
        yield f"{op}-a_not_tensor", op, (x.cpu().numpy(), y), {}, TypeError, rf"^{na} must be a torch.Tensor"
        yield f"{op}-b_int", op, (x, y.to(torch.int64)), {}, TypeError, rf"^{nb} must be float32 or float64"
        yield f"{op}-b_dtype", op, (x, y.double()), {}, TypeError, rf"^{nb} has dtype torch.float64"
        yield f"{op}-b_device", op, (x, y.to("meta")), {}, ValueError, rf"^{nb} must be on a CPU or CUDA device"
        yield f"{op}-b_batch", op, (x, y[:1]), {}, ValueError, rf"^{nb} batch size"
        yield f"{op}-b_channels", op, (x, y[:, :2]), {}, ValueError, rf"^{nb} size of dim 1"
        yield f"{op}-b_height", op, (x, y[:, :, :5]), {}, ValueError, rf"^{nb} height"
        yield f"{op}-b_width", op, (x, y[..., :5]), {}, ValueError, rf"^{nb} width"
        yield f"{op}-h1", op, (x[:, :, :1], y[:, :, :1]), {}, ValueError, rf"^{na} must be at least 2x2"
        yield f"{op}-w1", op, (x[..., :1], y[..., :1]), {}, ValueError, rf"^{na} must be at least 2x2"
    yield "alpha_str", "photometric_error", (x, y), {"alpha": "0.85"}, TypeError, r"^alpha must be a finite float"
    yield "alpha_nan", "photometric_error", (x, y), {"alpha": float("nan")}, TypeError, r"^alpha must be"


@pytest.mark.parametrize(
    "op, args, kwargs, error, match", [c[1:] for c in _bad_inputs()], ids=[c[0] for c in _bad_inputs()]
)
def test_bad_inputs(op, args, kwargs, error, match):
    with pytest.raises(error, match=match):
        OPS[op][0](*args, **kwargs)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("op", OPS)
def test_device_mismatch(op):
    with pytest.raises(ValueError, match=r" is on cuda"):
        OPS[op][0](torch.rand(1, 1, 4, 4), torch.rand(1, 1, 4, 4, device="cuda"))


@pytest.mark.parametrize("op", OPS)
def test_backward_runs_the_forward_variant(op, monkeypatch):
    """The variant is an argument of the forward op: a VARIANT changed between forward and backward
    does not change which backward kernels run."""
    launched = []
    real_launch = photometric.launch
    def spy(kernel, *args, **kwargs):
        launched.append(kernel)
        return real_launch(kernel, *args, **kwargs)

    monkeypatch.setattr(photometric, "launch", spy)
    a, b = make_inputs(1, 3, 9, 7)
    for fwd, other in (("rows", "pixel"), ("pixel", "rows")):
        monkeypatch.setattr(photometric, "VARIANT", fwd)
        out = OPS[op][0](a, b)
        monkeypatch.setattr(photometric, "VARIANT", other)
        launched.clear()
        torch.autograd.grad(out, (a, b), torch.ones_like(out))
        pixel = [photometric.ssim_bwd_stats, photometric.ssim_bwd_gather]
        assert launched == ([photometric.ssim_bwd_rows] if fwd == "rows" else pixel)
