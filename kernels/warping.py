"""Bilinear warping of an image by a dense flow field (backward warping, view synthesis).

warped(p) = image sampled bilinearly at p + flow(p): the Warp twin of
``grid_sample(image, grid, align_corners=True, padding_mode=padding)`` with the grid in pixels.

Backward: the flow gradient is per pixel and deterministic; the image gradient is a scatter (each
output pixel feeds the 4 source pixels it read) done with atomic adds, so it is not bit-reproducible
on the GPU: the order of the additions varies between runs (visible in float32 at ~1e-7 relative;
the single-threaded CPU backend is reproducible).
"""
from __future__ import annotations

from typing import Any

import torch

from ._warp import warp_op, check_like, check_tensor, launch, wp, declare_float_overloads

PADDINGS = ("zeros", "border")


@wp.func
def _sample_coord(c: Any, size: int, border: int):
    """The coordinate actually sampled along one axis, and its derivative w.r.t. ``c``.

    Border padding clamps into [0, size - 1]. As in grid_sample, the derivative is 0 where the
    coordinate is clamped and on the border itself (c <= 0 or c >= size - 1).
    """
    zero = type(c)(0.0)
    if border == 0:
        return c, type(c)(1.0)
    hi = type(c)(size - 1)
    if c <= zero:
        return zero, zero
    if c >= hi:
        return hi, zero
    return c, type(c)(1.0)


@wp.func
def _inside(i: Any, size: int):
    return i >= type(i)(0.0) and i <= type(i)(size - 1)


@wp.func
def _index(i: Any, size: int):
    # Clamp in floating point first: a far-off (or NaN) coordinate must not overflow the int cast.
    return int(wp.clamp(i, type(i)(0.0), type(i)(size - 1)))


@wp.kernel(enable_backward=False)
def warp_bilinear_fwd(
    image: wp.array4d(dtype=wp.Float),
    flow: wp.array4d(dtype=wp.Float),
    border: int,
    # outputs
    warped: wp.array4d(dtype=wp.Float),
    valid: wp.array4d(dtype=wp.Float),
):
    b, y, x = wp.tid()
    H = image.shape[2]
    W = image.shape[3]
    zero = image.dtype(0.0)
    one = image.dtype(1.0)
    sx = image.dtype(x) + flow[b, 0, y, x]
    sy = image.dtype(y) + flow[b, 1, y, x]
    valid[b, 0, y, x] = wp.where(_inside(sx, W) and _inside(sy, H), one, zero)
    if wp.isnan(sx) or wp.isnan(sy):
        # A NaN flow samples nowhere: propagate it (as grid_sample does) rather than read zeros.
        for c in range(image.shape[1]):
            warped[b, c, y, x] = sx + sy
        return

    cx, _dx = _sample_coord(sx, W, border)
    cy, _dy = _sample_coord(sy, H, border)
    x0 = wp.floor(cx)
    y0 = wp.floor(cy)
    wx1 = cx - x0
    wy1 = cy - y0
    wx0 = one - wx1
    wy0 = one - wy1
    in_x0 = _inside(x0, W)
    in_x1 = _inside(x0 + one, W)
    in_y0 = _inside(y0, H)
    in_y1 = _inside(y0 + one, H)
    ix0 = _index(x0, W)
    ix1 = _index(x0 + one, W)
    iy0 = _index(y0, H)
    iy1 = _index(y0 + one, H)
    for c in range(image.shape[1]):
        acc = zero
        if in_y0 and in_x0:
            acc += wy0 * wx0 * image[b, c, iy0, ix0]
        if in_y0 and in_x1:
            acc += wy0 * wx1 * image[b, c, iy0, ix1]
        if in_y1 and in_x0:
            acc += wy1 * wx0 * image[b, c, iy1, ix0]
        if in_y1 and in_x1:
            acc += wy1 * wx1 * image[b, c, iy1, ix1]
        warped[b, c, y, x] = acc


@wp.kernel(enable_backward=False)
def warp_bilinear_bwd(
    grad_warped: wp.array4d(dtype=wp.Float),
    image: wp.array4d(dtype=wp.Float),
    flow: wp.array4d(dtype=wp.Float),
    border: int,
    image_grad: int,
    # outputs
    grad_image: wp.array4d(dtype=wp.Float),
    grad_flow: wp.array4d(dtype=wp.Float),
):
    b, y, x = wp.tid()
    H = image.shape[2]
    W = image.shape[3]
    zero = image.dtype(0.0)
    one = image.dtype(1.0)
    sx = image.dtype(x) + flow[b, 0, y, x]
    sy = image.dtype(y) + flow[b, 1, y, x]
    if wp.isnan(sx) or wp.isnan(sy):
        grad_flow[b, 0, y, x] = sx + sy
        grad_flow[b, 1, y, x] = sx + sy
        return
    cx, dcx = _sample_coord(sx, W, border)
    cy, dcy = _sample_coord(sy, H, border)
    x0 = wp.floor(cx)
    y0 = wp.floor(cy)
    wx1 = cx - x0
    wy1 = cy - y0
    wx0 = one - wx1
    wy0 = one - wy1
    in_x0 = _inside(x0, W)
    in_x1 = _inside(x0 + one, W)
    in_y0 = _inside(y0, H)
    in_y1 = _inside(y0 + one, H)
    ix0 = _index(x0, W)
    ix1 = _index(x0 + one, W)
    iy0 = _index(y0, H)
    iy1 = _index(y0 + one, H)
    gx = zero
    gy = zero
    for c in range(image.shape[1]):
        g = grad_warped[b, c, y, x]
        # Corners outside the image read as zero (zeros padding; with border padding the clamped
        # coordinate can still put the +1 corner one past the edge, with weight 0).
        v00 = zero
        v01 = zero
        v10 = zero
        v11 = zero
        if in_y0 and in_x0:
            v00 = image[b, c, iy0, ix0]
            if image_grad != 0:
                wp.atomic_add(grad_image, b, c, iy0, ix0, wy0 * wx0 * g)
        if in_y0 and in_x1:
            v01 = image[b, c, iy0, ix1]
            if image_grad != 0:
                wp.atomic_add(grad_image, b, c, iy0, ix1, wy0 * wx1 * g)
        if in_y1 and in_x0:
            v10 = image[b, c, iy1, ix0]
            if image_grad != 0:
                wp.atomic_add(grad_image, b, c, iy1, ix0, wy1 * wx0 * g)
        if in_y1 and in_x1:
            v11 = image[b, c, iy1, ix1]
            if image_grad != 0:
                wp.atomic_add(grad_image, b, c, iy1, ix1, wy1 * wx1 * g)
        gx += g * (wy0 * (v01 - v00) + wy1 * (v11 - v10))
        gy += g * (wx0 * (v10 - v00) + wx1 * (v11 - v01))
    grad_flow[b, 0, y, x] = gx * dcx
    grad_flow[b, 1, y, x] = gy * dcy


@warp_op("bilinear_warp")
def _bilinear_warp(image: torch.Tensor, flow: torch.Tensor, border: bool) -> tuple[torch.Tensor, torch.Tensor]:
    B, C, H, W = image.shape
    warped = torch.empty_like(image)
    valid = image.new_empty((B, 1, H, W))
    launch(warp_bilinear_fwd, (B, H, W), [image, flow, int(border), warped, valid], image.device)
    return warped, valid


@_bilinear_warp.register_fake
def _(image, flow, border):
    B, C, H, W = image.shape
    return torch.empty_like(image), image.new_empty((B, 1, H, W))


@warp_op("bilinear_warp_bwd")
def _bilinear_warp_backward(
    grad_warped: torch.Tensor, image: torch.Tensor, flow: torch.Tensor, border: bool, image_grad: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    """(grad_image, grad_flow); without ``image_grad`` the scatter is skipped and grad_image is a
    (1, 1, 1, 1) placeholder (Warp cannot take an empty array)."""
    B, C, H, W = image.shape
    grad_image = torch.zeros_like(image) if image_grad else image.new_zeros((1, 1, 1, 1))
    grad_flow = torch.empty_like(flow)
    launch(
        warp_bilinear_bwd,
        (B, H, W),
        [grad_warped, image, flow, int(border), int(image_grad), grad_image, grad_flow],
        image.device,
    )
    return grad_image, grad_flow


@_bilinear_warp_backward.register_fake
def _(grad_warped, image, flow, border, image_grad):
    grad_image = torch.empty_like(image) if image_grad else image.new_empty((1, 1, 1, 1))
    return grad_image, torch.empty_like(flow)


def _bilinear_warp_setup(ctx, inputs, output):
    image, flow, border = inputs
    ctx.save_for_backward(image, flow)
    ctx.border = border
    ctx.mark_non_differentiable(output[1])


def _bilinear_warp_grad(ctx, grad_warped, _grad_valid):
    image, flow = ctx.saved_tensors
    image_grad = ctx.needs_input_grad[0]
    grad_image, grad_flow = _bilinear_warp_backward(grad_warped.contiguous(), image, flow, ctx.border, image_grad)
    return (grad_image if image_grad else None), grad_flow, None


_bilinear_warp.register_autograd(_bilinear_warp_grad, setup_context=_bilinear_warp_setup)


def bilinear_warp(
    image: torch.Tensor, flow: torch.Tensor, padding: str = "zeros"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample ``image`` bilinearly at every pixel displaced by ``flow``.

    warped(b, c, y, x) = bilinear(image[b, c], x + flow[b, 0, y, x], y + flow[b, 1, y, x]) with
    corners at floor(.) and floor(.) + 1, pixel centres at integer coordinates; equal to
    ``grid_sample(image, grid, mode="bilinear", align_corners=True, padding_mode=padding)``.
    ``padding="zeros"``: corners outside the image read 0. ``padding="border"``: the sample point
    is clamped into the image first, so its flow gradient is 0 where it is clamped (and on the
    border itself, as in grid_sample).

    valid(b, 0, y, x) = 1 where 0 <= x + u <= W - 1 and 0 <= y + v <= H - 1, else 0 (no gradient).

    Non-finite values are not scanned for (that would cost a sync) but propagate: a NaN flow gives
    a NaN ``warped`` (and flow gradient) at its pixel with ``valid`` 0; a NaN or Inf image pixel
    reaches exactly the outputs whose in-image corners include it (zeros padding never reads the
    clamped out-of-image corners); an infinite flow samples outside (0 with zeros padding, the
    edge with border padding).

    Args:
        image: (B, C, H, W) float32 or float64, the source image.
        flow: (B, 2, H, W) displacement in pixels, channel 0 = x, channel 1 = y
            (``flow_tgt_src``: target pixel -> its position in the source).
        padding: ``"zeros"`` or ``"border"``.

    Returns:
        ``(warped, valid)``: (B, C, H, W) and (B, 1, H, W) in ``image``'s dtype.

    Gradients flow to ``image`` and ``flow``. The flow gradient is per pixel and deterministic. The
    image gradient is a scatter with atomic adds: not bit-reproducible on the GPU (float32 above
    all). It is computed only when ``image`` requires grad.
    """
    image = check_tensor("image", image)
    flow = check_tensor("flow", flow, channels=2, layout="(B, 2, H, W)")
    check_like("flow", flow, "image", image)
    if not isinstance(padding, str) or padding not in PADDINGS:
        raise ValueError(f"padding must be one of {PADDINGS}, got {padding!r}")
    return _bilinear_warp(image, flow, padding == "border")


# One module build for both float dtypes (instead of one rebuild per first launch of each).
declare_float_overloads(warp_bilinear_fwd, warp_bilinear_bwd)
