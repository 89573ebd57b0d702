"""SSIM dissimilarity and the photometric error of view synthesis (monodepth2's definitions).

Forwards are one Warp kernel per op. Backwards are gather form and use no atomics, so gradients are
bit-reproducible on every device:

1. ``ssim_bwd_stats``: at every window centre p, the derivatives of the loss with respect to the
   window statistics mu_x, mu_y, E[x^2], E[y^2], E[xy] (zero where the clamp is active);
   dL/dE[x^2] = dL/dE[y^2], so 4 numbers per pixel and channel.
2. ``ssim_bwd_gather``: every input pixel q sums the contributions of the 3x3 windows that read it,
   counting a window twice where reflection padding makes it read q twice, plus (photometric
   error) the L1 term of q itself.
"""
from __future__ import annotations

import math
from typing import Any

import torch

from ._warp import warp_op, check_like, check_min_size, check_tensor, launch, scalar, wp, declare_float_overloads
from .reference import SSIM_C1, SSIM_C2


@wp.func
def _reflect(i: int, n: int):
    """Index ``i`` in [-1, n] reflected into [0, n - 1] without repeating the edge (n >= 2)."""
    if i < 0:
        return -i
    if i > n - 1:
        return 2 * (n - 1) - i
    return i


@wp.func
def _window_stats(x: wp.array4d(dtype=Any), y: wp.array4d(dtype=Any), b: int, c: int, py: int, px: int):
    """mu_x, mu_y, E[x^2], E[y^2], E[xy] over the reflection-padded 3x3 window centred at (py, px)."""
    H = x.shape[2]
    W = x.shape[3]
    sx = x.dtype(0.0)
    sy = x.dtype(0.0)
    sxx = x.dtype(0.0)
    syy = x.dtype(0.0)
    sxy = x.dtype(0.0)
    for dy in range(-1, 2):
        r = _reflect(py + dy, H)
        for dx in range(-1, 2):
            q = _reflect(px + dx, W)
            a = x[b, c, r, q]
            t = y[b, c, r, q]
            sx += a
            sy += t
            sxx += a * a
            syy += t * t
            sxy += a * t
    nine = x.dtype(9.0)
    return sx / nine, sy / nine, sxx / nine, syy / nine, sxy / nine


@wp.func
def _dissimilarity(mx: Any, my: Any, exx: Any, eyy: Any, exy: Any, c1: Any, c2: Any):
    """(1 - SSIM) / 2 before the clamp."""
    two = type(mx)(2.0)
    sx = exx - mx * mx
    sy = eyy - my * my
    sxy = exy - mx * my
    n = (two * mx * my + c1) * (two * sxy + c2)
    d = (mx * mx + my * my + c1) * (sx + sy + c2)
    return (type(mx)(1.0) - n / d) / two


@wp.func
def _clamp01(v: Any):
    """clamp(v, 0, 1) that keeps a NaN (as torch.clamp does); wp.clamp(NaN, 0, 1) is finite, which
    would turn a NaN or Inf pixel into a plausible dissimilarity."""
    if v < type(v)(0.0):
        return type(v)(0.0)
    if v > type(v)(1.0):
        return type(v)(1.0)
    return v


@wp.func
def _sign(v: Any):
    # torch's |.| has derivative sign(v) with sign(0) = 0; wp.sign(0) is 1.
    zero = type(v)(0.0)
    if v > zero:
        return type(v)(1.0)
    if v < zero:
        return type(v)(-1.0)
    return zero


@wp.kernel(enable_backward=False)
def ssim_fwd(
    x: wp.array4d(dtype=wp.Float),
    y: wp.array4d(dtype=wp.Float),
    c1: wp.Float,
    c2: wp.Float,
    # outputs
    out: wp.array4d(dtype=wp.Float),
):
    b, c, py, px = wp.tid()
    mx, my, exx, eyy, exy = _window_stats(x, y, b, c, py, px)
    v = _dissimilarity(mx, my, exx, eyy, exy, c1, c2)
    out[b, c, py, px] = _clamp01(v)


@wp.kernel(enable_backward=False)
def photometric_fwd(
    target: wp.array4d(dtype=wp.Float),
    warped: wp.array4d(dtype=wp.Float),
    c1: wp.Float,
    c2: wp.Float,
    alpha: wp.Float,
    one_minus_alpha: wp.Float,
    # outputs
    out: wp.array4d(dtype=wp.Float),
):
    b, py, px = wp.tid()
    C = target.shape[1]
    s = target.dtype(0.0)
    l1 = target.dtype(0.0)
    for c in range(C):
        mx, my, exx, eyy, exy = _window_stats(target, warped, b, c, py, px)
        v = _dissimilarity(mx, my, exx, eyy, exy, c1, c2)
        s += _clamp01(v)
        l1 += wp.abs(target[b, c, py, px] - warped[b, c, py, px])
    n = target.dtype(C)
    out[b, 0, py, px] = alpha * (s / n) + one_minus_alpha * (l1 / n)


@wp.kernel(enable_backward=False)
def ssim_bwd_stats(
    grad: wp.array4d(dtype=wp.Float),
    x: wp.array4d(dtype=wp.Float),
    y: wp.array4d(dtype=wp.Float),
    c1: wp.Float,
    c2: wp.Float,
    scale: wp.Float,
    # outputs
    gstat: wp.array4d(dtype=wp.Float),
):
    """gstat[b, 4c + k] = dL/d(stat k) of the window at (py, px): k = mu_x, mu_y, E[x^2] (= E[y^2]),
    E[xy]. The upstream gradient is ``scale * grad[b, c % grad.shape[1]]`` (one channel broadcasts)."""
    b, c, py, px = wp.tid()
    zero = x.dtype(0.0)
    one = x.dtype(1.0)
    two = x.dtype(2.0)
    mx, my, exx, eyy, exy = _window_stats(x, y, b, c, py, px)
    sx = exx - mx * mx
    sy = eyy - my * my
    sxy = exy - mx * my
    A = two * mx * my + c1
    Bn = two * sxy + c2
    P = mx * mx + my * my + c1
    Q = sx + sy + c2
    S = (A * Bn) / (P * Q)
    v = (one - S) / two
    g_mx = zero
    g_my = zero
    g_e = zero
    g_xy = zero
    # clamp passes the gradient on [0, 1] inclusive, as torch.clamp does; a NaN window (NaN or Inf
    # in its pixels) passes it too, so the NaN reaches the gradient as it does in torch's chain.
    if not (v < zero or v > one):
        gS = -scale * grad[b, c % grad.shape[1], py, px] / two
        gA = gS * Bn / (P * Q)
        gB = gS * A / (P * Q)
        gP = -gS * S / P
        gQ = -gS * S / Q
        g_mx = two * (my * (gA - gB) + mx * (gP - gQ))
        g_my = two * (mx * (gA - gB) + my * (gP - gQ))
        g_e = gQ
        g_xy = two * gB
    gstat[b, 4 * c + 0, py, px] = g_mx
    gstat[b, 4 * c + 1, py, px] = g_my
    gstat[b, 4 * c + 2, py, px] = g_e
    gstat[b, 4 * c + 3, py, px] = g_xy


@wp.kernel(enable_backward=False)
def ssim_bwd_gather(
    gstat: wp.array4d(dtype=wp.Float),
    x: wp.array4d(dtype=wp.Float),
    y: wp.array4d(dtype=wp.Float),
    grad: wp.array4d(dtype=wp.Float),
    l1_scale: wp.Float,
    # outputs
    grad_x: wp.array4d(dtype=wp.Float),
    grad_y: wp.array4d(dtype=wp.Float),
):
    """dL/dx(q), dL/dy(q) from the windows that read q, plus ``l1_scale * grad * sign(x - y)``."""
    b, c, qy, qx = wp.tid()
    H = x.shape[2]
    W = x.shape[3]
    a_mx = x.dtype(0.0)
    a_my = x.dtype(0.0)
    a_e = x.dtype(0.0)
    a_xy = x.dtype(0.0)
    for dy in range(-1, 2):
        py = qy + dy
        if py >= 0 and py < H:
            # The window at row 0 reads row 1 twice (rows -1 and 1); the window at row H-1 reads
            # row H-2 twice. Same for columns.
            wy = 1 + wp.where(qy == 1 and dy == -1, 1, 0) + wp.where(qy == H - 2 and dy == 1, 1, 0)
            for dx in range(-1, 2):
                px = qx + dx
                if px >= 0 and px < W:
                    wx = 1 + wp.where(qx == 1 and dx == -1, 1, 0) + wp.where(qx == W - 2 and dx == 1, 1, 0)
                    m = x.dtype(wy * wx)
                    a_mx += m * gstat[b, 4 * c + 0, py, px]
                    a_my += m * gstat[b, 4 * c + 1, py, px]
                    a_e += m * gstat[b, 4 * c + 2, py, px]
                    a_xy += m * gstat[b, 4 * c + 3, py, px]
    xq = x[b, c, qy, qx]
    yq = y[b, c, qy, qx]
    two = x.dtype(2.0)
    nine = x.dtype(9.0)
    gx = (a_mx + two * xq * a_e + yq * a_xy) / nine
    gy = (a_my + two * yq * a_e + xq * a_xy) / nine
    if l1_scale != x.dtype(0.0):
        s = l1_scale * grad[b, c % grad.shape[1], qy, qx] * _sign(xq - yq)
        gx += s
        gy -= s
    grad_x[b, c, qy, qx] = gx
    grad_y[b, c, qy, qx] = gy


def _backward(
    grad: torch.Tensor, x: torch.Tensor, y: torch.Tensor, scale: float, l1_scale: float
) -> tuple[torch.Tensor, torch.Tensor]:
    B, C, H, W = x.shape
    gstat = x.new_empty((B, 4 * C, H, W))
    c1, c2 = scalar(SSIM_C1, x.dtype), scalar(SSIM_C2, x.dtype)
    launch(ssim_bwd_stats, (B, C, H, W), [grad, x, y, c1, c2, scalar(scale, x.dtype), gstat], x.device)
    grad_x = torch.empty_like(x)
    grad_y = torch.empty_like(y)
    launch(
        ssim_bwd_gather, (B, C, H, W), [gstat, x, y, grad, scalar(l1_scale, x.dtype), grad_x, grad_y], x.device
    )
    return grad_x, grad_y


# ----------------------------------------------------------------------------------------------
# ssim


@warp_op("ssim")
def _ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    out = torch.empty_like(x)
    c1, c2 = scalar(SSIM_C1, x.dtype), scalar(SSIM_C2, x.dtype)
    launch(ssim_fwd, tuple(x.shape), [x, y, c1, c2, out], x.device)
    return out


@_ssim.register_fake
def _(x, y):
    return torch.empty_like(x)


@warp_op("ssim_bwd")
def _ssim_backward(grad: torch.Tensor, x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return _backward(grad, x, y, 1.0, 0.0)


@_ssim_backward.register_fake
def _(grad, x, y):
    return torch.empty_like(x), torch.empty_like(y)


def _ssim_setup(ctx, inputs, output):
    ctx.save_for_backward(*inputs)


def _ssim_grad(ctx, grad):
    x, y = ctx.saved_tensors
    return _ssim_backward(grad.contiguous(), x, y)


_ssim.register_autograd(_ssim_grad, setup_context=_ssim_setup)


def _check_pair(name_a: str, a, name_b: str, b) -> tuple[torch.Tensor, torch.Tensor]:
    a = check_tensor(name_a, a)
    b = check_tensor(name_b, b)
    check_like(name_b, b, name_a, a, dims=(0, 1, 2, 3))
    check_min_size(name_a, a, 2, 2, "3x3 windows with reflection padding")
    return a, b


def ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Per-pixel SSIM dissimilarity clamp((1 - SSIM) / 2, 0, 1) (monodepth2's definition).

    SSIM = (2 mu_x mu_y + C1)(2 s_xy + C2) / ((mu_x^2 + mu_y^2 + C1)(s_x + s_y + C2)) with means and
    biased (co)variances s_x = E[x^2] - mu_x^2, s_xy = E[xy] - mu_x mu_y over the 3x3 window,
    reflection padding, C1 = 0.01^2, C2 = 0.03^2; each channel on its own.

    Args:
        x: (B, C, H, W) float32 or float64, H, W >= 2.
        y: (B, C, H, W), same shape, dtype and device as ``x``.

    Returns:
        (B, C, H, W). Gradients to ``x`` and ``y``; gather-form backward, no atomics,
        bit-reproducible.
    """
    x, y = _check_pair("x", x, "y", y)
    return _ssim(x, y)


# ----------------------------------------------------------------------------------------------
# photometric error


@warp_op("photometric_error")
def _photometric_error(target: torch.Tensor, warped: torch.Tensor, alpha: float) -> torch.Tensor:
    B, C, H, W = target.shape
    out = target.new_empty((B, 1, H, W))
    dt = target.dtype
    args = [target, warped, scalar(SSIM_C1, dt), scalar(SSIM_C2, dt), scalar(alpha, dt), scalar(1 - alpha, dt), out]
    launch(photometric_fwd, (B, H, W), args, target.device)
    return out


@_photometric_error.register_fake
def _(target, warped, alpha):
    B, C, H, W = target.shape
    return target.new_empty((B, 1, H, W))


@warp_op("photometric_error_bwd")
def _photometric_error_backward(
    grad: torch.Tensor, target: torch.Tensor, warped: torch.Tensor, alpha: float
) -> tuple[torch.Tensor, torch.Tensor]:
    C = target.shape[1]
    return _backward(grad, target, warped, alpha / C, (1 - alpha) / C)


@_photometric_error_backward.register_fake
def _(grad, target, warped, alpha):
    return torch.empty_like(target), torch.empty_like(warped)


def _photometric_setup(ctx, inputs, output):
    target, warped, alpha = inputs
    ctx.save_for_backward(target, warped)
    ctx.alpha = alpha


def _photometric_grad(ctx, grad):
    target, warped = ctx.saved_tensors
    grad_target, grad_warped = _photometric_error_backward(grad.contiguous(), target, warped, ctx.alpha)
    return grad_target, grad_warped, None


_photometric_error.register_autograd(_photometric_grad, setup_context=_photometric_setup)


def photometric_error(target: torch.Tensor, warped: torch.Tensor, alpha: float = 0.85) -> torch.Tensor:
    """Per-pixel photometric error of a synthesized view (monodepth2's reprojection loss).

    pe = alpha * mean_c ssim(target, warped) + (1 - alpha) * mean_c |target - warped|, with
    :func:`ssim` above; one fused kernel forward, one gather-form backward.

    Args:
        target: (B, C, H, W) float32 or float64, H, W >= 2.
        warped: (B, C, H, W), same shape, dtype and device as ``target``.
        alpha: finite weight of the SSIM term.

    Returns:
        (B, 1, H, W). Gradients to ``target`` and ``warped``; no atomics, bit-reproducible. The L1
        term's derivative at target == warped is 0 (torch's convention for |.|).
    """
    target, warped = _check_pair("target", target, "warped", warped)
    # (Under torch.compile a float argument may arrive as a symbolic float: the check is for eager.)
    if not torch.compiler.is_compiling() and (
        isinstance(alpha, bool) or not isinstance(alpha, (int, float)) or not math.isfinite(alpha)
    ):
        raise TypeError(f"alpha must be a finite float, got {alpha!r} ({type(alpha).__name__})")
    return _photometric_error(target, warped, float(alpha))


# One module build for both float dtypes (instead of one rebuild per first launch of each).
declare_float_overloads(ssim_fwd, photometric_fwd, ssim_bwd_stats, ssim_bwd_gather)
