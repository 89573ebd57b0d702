"""SSIM dissimilarity and the photometric error of view synthesis (monodepth2's definitions).

This module holds the ops: the variant setting, the torch custom ops (forward, backward, autograd)
and the public :func:`ssim` and :func:`photometric_error`. Their kernels live below it, every name
re-exported here: :mod:`kernels.ssim_pixel` (the per-window arithmetic both variants share, and the
``pixel`` kernels) and :mod:`kernels.ssim_rows` (the ``rows`` kernels).

Two implementations of each op, chosen per call by the module setting ``VARIANT``; they evaluate the
same per-window expressions in the same order (bitwise-equal results on the CPU backend):

``pixel`` (the default) and ``rows``. Measured on an H100 (SSIM, 8x192x256, CUDA-graph replayed,
``bench/results/nvidia-h100-80gb-hbm3_20261212-212139.json``, ``warp+graph`` against
``warp-rows+graph``): the ``rows`` forward is faster (0.022 vs 0.029 ms), its backward 4.8x slower
(0.533 vs 0.111 ms: each thread runs 8 rows one after the other and recomputes three columns of
statistics, 93 registers), so ``pixel`` runs both passes by default.

``rows``: one thread per column of ``ROWS`` = 8 output rows, sliding the 3x3 window down the column
with the last rows' pixels in registers (``ssim_fwd_rows``, ``photometric_fwd_rows``, and
``ssim_bwd_rows``, the whole backward in one kernel with no intermediate buffer).

``pixel``: one thread per output element, every window read from memory (``ssim_fwd``,
``photometric_fwd``; the backward ``ssim_bwd_stats`` into a (B, 4C, H, W) buffer of window-statistic
gradients, then ``ssim_bwd_gather``).

Both backwards are gather form and use no atomics: every input pixel sums the contributions of the
3x3 windows that read it, counting a window twice where reflection padding makes it read q twice,
plus (photometric error) the L1 term of q itself; gradients are bit-reproducible on every device.
"""
from __future__ import annotations

import math

import torch

from ._warp import warp_op, check_like, check_min_size, check_tensor, launch, scalar
from .reference import SSIM_C1, SSIM_C2

# The kernels and their device functions, re-exported by name: this module was their home, and tests
# and benchmarks reach them here.
from .ssim_pixel import (
    _clamp01,
    _dissimilarity,
    _pixel_grads,
    _reads,
    _reflect,
    _sign,
    _stat_grads,
    _window_stats,
    photometric_fwd,
    ssim_bwd_gather,
    ssim_bwd_stats,
    ssim_fwd,
)
from .ssim_rows import ROWS, _window_regs, photometric_fwd_rows, ssim_bwd_rows, ssim_fwd_rows

# Which kernels run the ops: "pixel" (the default, the faster fwd+bwd on an H100) or "rows". A module
# setting read at call time, so tests and benchmarks can compare; the two agree to rounding.
VARIANT = "pixel"


def _use_rows() -> bool:
    if VARIANT not in ("rows", "pixel"):
        raise ValueError(f"kernels.photometric.VARIANT must be 'rows' or 'pixel', got {VARIANT!r}")
    return VARIANT == "rows"


def _backward(
    grad: torch.Tensor, x: torch.Tensor, y: torch.Tensor, scale: float, l1_scale: float, rows: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    """The gradients of both images, by the ``rows`` kernel or the ``pixel`` pair (``rows``: the
    forward op's own argument, so the backward runs the forward's variant)."""
    B, C, H, W = x.shape
    c1, c2 = scalar(SSIM_C1, x.dtype), scalar(SSIM_C2, x.dtype)
    grad_x = torch.empty_like(x)
    grad_y = torch.empty_like(y)
    if rows:
        args = [grad, x, y, c1, c2, scalar(scale, x.dtype), scalar(l1_scale, x.dtype), grad_x, grad_y]
        launch(ssim_bwd_rows, (B, C, -(-H // ROWS), W), args, x.device)
        return grad_x, grad_y
    gstat = x.new_empty((B, 4 * C, H, W))
    launch(ssim_bwd_stats, (B, C, H, W), [grad, x, y, c1, c2, scalar(scale, x.dtype), gstat], x.device)
    launch(
        ssim_bwd_gather, (B, C, H, W), [gstat, x, y, grad, scalar(l1_scale, x.dtype), grad_x, grad_y], x.device
    )
    return grad_x, grad_y


# ----------------------------------------------------------------------------------------------
# ssim


@warp_op("ssim")
def _ssim(x: torch.Tensor, y: torch.Tensor, rows: bool) -> torch.Tensor:
    """``rows``: the ``rows`` kernels (else ``pixel``), an argument so that the forward and its
    backward run one variant, eagerly and as traced by torch.compile alike."""
    B, C, H, W = x.shape
    out = torch.empty_like(x)
    c1, c2 = scalar(SSIM_C1, x.dtype), scalar(SSIM_C2, x.dtype)
    if rows:
        launch(ssim_fwd_rows, (B, C, -(-H // ROWS), W), [x, y, c1, c2, out], x.device)
    else:
        launch(ssim_fwd, (B, C, H, W), [x, y, c1, c2, out], x.device)
    return out


@_ssim.register_fake
def _(x, y, rows):
    return torch.empty_like(x)


@warp_op("ssim_bwd")
def _ssim_backward(
    grad: torch.Tensor, x: torch.Tensor, y: torch.Tensor, rows: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    return _backward(grad, x, y, 1.0, 0.0, rows)


@_ssim_backward.register_fake
def _(grad, x, y, rows):
    return torch.empty_like(x), torch.empty_like(y)


def _ssim_setup(ctx, inputs, output):
    x, y, rows = inputs
    ctx.save_for_backward(x, y)
    ctx.rows = rows


def _ssim_grad(ctx, grad):
    x, y = ctx.saved_tensors
    return *_ssim_backward(grad.contiguous(), x, y, ctx.rows), None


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
    return _ssim(x, y, _use_rows())


# ----------------------------------------------------------------------------------------------
# photometric error


@warp_op("photometric_error")
def _photometric_error(target: torch.Tensor, warped: torch.Tensor, alpha: float, rows: bool) -> torch.Tensor:
    B, C, H, W = target.shape
    out = target.new_empty((B, 1, H, W))
    dt = target.dtype
    args = [target, warped, scalar(SSIM_C1, dt), scalar(SSIM_C2, dt), scalar(alpha, dt), scalar(1 - alpha, dt), out]
    if rows:
        launch(photometric_fwd_rows, (B, -(-H // ROWS), W), args, target.device)
    else:
        launch(photometric_fwd, (B, H, W), args, target.device)
    return out


@_photometric_error.register_fake
def _(target, warped, alpha, rows):
    B, C, H, W = target.shape
    return target.new_empty((B, 1, H, W))


@warp_op("photometric_error_bwd")
def _photometric_error_backward(
    grad: torch.Tensor, target: torch.Tensor, warped: torch.Tensor, alpha: float, rows: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    C = target.shape[1]
    return _backward(grad, target, warped, alpha / C, (1 - alpha) / C, rows)


@_photometric_error_backward.register_fake
def _(grad, target, warped, alpha, rows):
    return torch.empty_like(target), torch.empty_like(warped)


def _photometric_setup(ctx, inputs, output):
    target, warped, alpha, rows = inputs
    ctx.save_for_backward(target, warped)
    ctx.alpha = alpha
    ctx.rows = rows


def _photometric_grad(ctx, grad):
    target, warped = ctx.saved_tensors
    grad_target, grad_warped = _photometric_error_backward(grad.contiguous(), target, warped, ctx.alpha, ctx.rows)
    return grad_target, grad_warped, None, None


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
    return _photometric_error(target, warped, float(alpha), _use_rows())
