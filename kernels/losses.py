"""Losses: reverse Huber (berHu) regression and edge-aware smoothness.

``berhu`` is defined here; ``edge_aware_smoothness`` lives in :mod:`kernels.smoothness`, re-exported
here with its kernels.

Per-element / per-pixel Warp kernels; every reduction over elements (max, sums) runs in a fixed
order (berHu: per thread, then per block with tile reductions, then over the blocks in one block;
smoothness: per-pixel terms summed by torch), and the backwards are written in gather form, so
forward and backward are deterministic. Neither op synchronises with the host, so both can be
captured in a CUDA graph.
"""
from __future__ import annotations

import math

import torch

from ._funcs import signum
from ._warp import warp_op, _describe, check_like, check_tensor, launch, scalar, wp, declare_float_overloads

# edge_aware_smoothness and its pieces, re-exported by name: this module was their home.
from .smoothness import (
    _edge_aware_smoothness,
    _edge_aware_smoothness_backward,
    _inverse_counts,
    _smoothness_grad,
    _smoothness_setup,
    edge_aware_smoothness,
    edge_weight,
    smoothness_bwd,
    smoothness_fwd,
)


# ----------------------------------------------------------------------------------------------
# berhu


BERHU_BLOCK = 256  # threads per block of the berHu forward's kernels
BERHU_EPT = 16  # elements per thread of the forward's reading kernels
BERHU_BLOCK_ELEMS = BERHU_EPT * BERHU_BLOCK  # elements per block


@wp.func
def _berhu_residual(
    pred: wp.array1d(dtype=wp.Float),
    target: wp.array1d(dtype=wp.Float),
    mask: wp.array1d(dtype=wp.Float),
    has_mask: int,
    C: int,
    HW: int,
    i: int,
):
    """|pred - target| of flat element i, and 1 if it counts (0 and 0 where the mask excludes it)."""
    d = wp.abs(pred[i] - target[i])
    inside = 1
    if has_mask != 0:
        # A one-channel mask broadcasts over the channels (mask channels Cm = 1 or C); written as
        # not (m > 0.5) so that a NaN mask value excludes, as in the reference.
        Cm = mask.shape[0] / (pred.shape[0] / C)
        b = i / (C * HW)
        j = (b * Cm + wp.min((i / HW) % C, Cm - 1)) * HW + i % HW
        if not (mask[j] > pred.dtype(0.5)):
            d = pred.dtype(0.0)
            inside = 0
    return d, inside


@wp.func
def _nan_max(m: wp.Float, d: wp.Float):
    """max(m, d) where a NaN, once taken, sticks (d > NaN is false), as torch.amax propagates it."""
    return wp.where(d > m or d != d, d, m)


@wp.func
def _block_nan_max(m: wp.Float):
    """The block's max of the lanes' ``m``, NaN if any lane's is (tile_max alone need not say)."""
    nans = wp.tile_sum(wp.tile(wp.where(m != m, 1, 0)))
    top = wp.tile_max(wp.tile(wp.where(m != m, type(m)(0.0), m)))
    return wp.where(nans[0] > 0, type(m)(wp.nan), top[0])


@wp.func
def _berhu_totals(part_max: wp.array1d(dtype=wp.Float), part_count: wp.array1d(dtype=wp.int32), lane: int):
    """(max |d|, masked count) of the whole input from the per-block partials, reduced by the block
    in a fixed order (the same in every block that calls it)."""
    m = part_max.dtype(0.0)
    count = int(0)
    i = lane
    while i < part_max.shape[0]:
        m = _nan_max(m, part_max[i])
        count += part_count[i]
        i += wp.block_dim()
    total = wp.tile_sum(wp.tile(count))
    return _block_nan_max(m), total[0]


@wp.kernel(enable_backward=False, module="unique", module_options={"block_dim": BERHU_BLOCK})
def berhu_max_count(
    pred: wp.array1d(dtype=wp.Float),
    target: wp.array1d(dtype=wp.Float),
    mask: wp.array1d(dtype=wp.Float),
    has_mask: int,
    C: int,
    HW: int,
    # outputs
    part_max: wp.array1d(dtype=wp.Float),
    part_count: wp.array1d(dtype=wp.int32),
):
    """Block blk: the largest masked residual and the masked count of its BERHU_BLOCK_ELEMS
    elements (lane l reads blk * BERHU_BLOCK_ELEMS + k * block_dim + l: coalesced)."""
    blk, lane = wp.tid()
    m = pred.dtype(0.0)
    count = int(0)
    for k in range(BERHU_BLOCK_ELEMS / wp.block_dim()):
        i = blk * BERHU_BLOCK_ELEMS + k * wp.block_dim() + lane
        if i < pred.shape[0]:
            d, inside = _berhu_residual(pred, target, mask, has_mask, C, HW, i)
            m = _nan_max(m, d)
            count += inside
    top = _block_nan_max(m)
    total = wp.tile_sum(wp.tile(count))
    if lane == 0:
        part_max[blk] = top
        part_count[blk] = total[0]


@wp.kernel(enable_backward=False, module="unique", module_options={"block_dim": BERHU_BLOCK})
def berhu_sum(
    pred: wp.array1d(dtype=wp.Float),
    target: wp.array1d(dtype=wp.Float),
    mask: wp.array1d(dtype=wp.Float),
    has_mask: int,
    C: int,
    HW: int,
    part_max: wp.array1d(dtype=wp.Float),
    part_count: wp.array1d(dtype=wp.int32),
    threshold: wp.Float,
    # outputs
    part_sum: wp.array1d(dtype=wp.Float),
):
    """Block blk: c = threshold * max |d| from all blocks' partials, then the sum of the per-element
    losses of its elements (as in berhu_max_count)."""
    blk, lane = wp.tid()
    top, _count = _berhu_totals(part_max, part_count, lane)
    cc = threshold * top
    s = pred.dtype(0.0)
    # c == 0: the loss is 0; a NaN c (a NaN residual) falls through and propagates.
    if cc != pred.dtype(0.0):
        for k in range(BERHU_BLOCK_ELEMS / wp.block_dim()):
            i = blk * BERHU_BLOCK_ELEMS + k * wp.block_dim() + lane
            if i < pred.shape[0]:
                d, _inside = _berhu_residual(pred, target, mask, has_mask, C, HW, i)
                s += wp.where(d <= cc, d, (d * d + cc * cc) / (pred.dtype(2.0) * cc))
    total = wp.tile_sum(wp.tile(s))
    if lane == 0:
        part_sum[blk] = total[0]


@wp.kernel(enable_backward=False, module="unique", module_options={"block_dim": BERHU_BLOCK})
def berhu_finish(
    part_max: wp.array1d(dtype=wp.Float),
    part_count: wp.array1d(dtype=wp.int32),
    part_sum: wp.array1d(dtype=wp.Float),
    threshold: wp.Float,
    has_mask: int,
    n: int,
    # outputs
    loss: wp.array1d(dtype=wp.Float),
    c: wp.array1d(dtype=wp.Float),
    count: wp.array1d(dtype=wp.Float),
):
    """One block: the loss (sum / count), c and the count (n without a mask, else the masked count,
    at least 1), from the blocks' partials."""
    _blk, lane = wp.tid()
    top, masked = _berhu_totals(part_max, part_count, lane)
    s = part_sum.dtype(0.0)
    i = lane
    while i < part_sum.shape[0]:
        s += part_sum[i]
        i += wp.block_dim()
    total = wp.tile_sum(wp.tile(s))
    if lane == 0:
        cnt = part_sum.dtype(n)
        if has_mask != 0:
            cnt = part_sum.dtype(wp.max(masked, 1))
        loss[0] = total[0] / cnt
        c[0] = threshold * top
        count[0] = cnt


@wp.kernel(enable_backward=False)
def berhu_bwd(
    pred: wp.array4d(dtype=wp.Float),
    target: wp.array4d(dtype=wp.Float),
    mask: wp.array4d(dtype=wp.Float),
    has_mask: int,
    c: wp.array1d(dtype=wp.Float),
    grad_loss: wp.array1d(dtype=wp.Float),
    count: wp.array1d(dtype=wp.Float),
    # outputs
    grad_pred: wp.array4d(dtype=wp.Float),
    grad_target: wp.array4d(dtype=wp.Float),
):
    b, ch, y, x = wp.tid()
    zero = pred.dtype(0.0)
    cc = c[0]
    e = pred[b, ch, y, x] - target[b, ch, y, x]
    d = wp.abs(e)
    g = zero
    if cc != zero:
        # d/dd of the loss: 1 on the L1 branch, d / c on the L2 branch (c is a constant).
        g = signum(e) * wp.where(d <= cc, pred.dtype(1.0), d / cc) * (grad_loss[0] / count[0])
    if has_mask != 0:
        if not (mask[b, wp.min(ch, mask.shape[1] - 1), y, x] > pred.dtype(0.5)):
            g = zero
    grad_pred[b, ch, y, x] = g
    grad_target[b, ch, y, x] = -g


def _mask_arg(mask: torch.Tensor | None, pred: torch.Tensor) -> tuple[torch.Tensor, int]:
    # Without a mask the kernels get pred as a placeholder they never read.
    return (pred, 0) if mask is None else (mask, 1)


@warp_op("berhu")
def _berhu(
    pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None, threshold: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Returns (loss, c, count) with c and count (>= 1 for a non-empty pred) shape (1,), kept for
    the backward."""
    B, C, H, W = pred.shape
    # The kernels read flat views, so the shapes are checked here too (a direct op call skips
    # berhu()'s checks; a smaller target or mask would be read past its end).
    if target.shape != pred.shape:
        raise ValueError(f"berhu: target must have pred's shape {tuple(pred.shape)}, got {_describe(target)}")
    if mask is not None and (mask.dim() != 4 or mask.shape[0] != B or mask.shape[1] not in (1, C)
                             or mask.shape[2:] != pred.shape[2:]):  # fmt: skip
        raise ValueError(
            f"berhu takes a 4-D array for mask, (B, 1 or C, H, W) with pred's B, H, W, got {_describe(mask)}"
        )
    m, has_mask = _mask_arg(mask, pred)
    n = pred.numel()
    nb = max(1, -(-n // BERHU_BLOCK_ELEMS))
    flat = [pred.reshape(-1), target.reshape(-1), m.reshape(-1), has_mask, C, H * W]
    part_max = pred.new_empty((nb,))
    part_count = torch.empty((nb,), dtype=torch.int32, device=pred.device)
    part_sum = pred.new_empty((nb,))
    dev, dt = pred.device, pred.dtype
    t = scalar(threshold, dt)
    launch(berhu_max_count, (nb,), [*flat, part_max, part_count], dev, dtype=dt, block_dim=BERHU_BLOCK)
    launch(berhu_sum, (nb,), [*flat, part_max, part_count, t, part_sum], dev, dtype=dt, block_dim=BERHU_BLOCK)
    loss, c, count = pred.new_empty(()), pred.new_empty((1,)), pred.new_empty((1,))
    outputs = [loss.view(1), c, count]
    launch(berhu_finish, (1,), [part_max, part_count, part_sum, t, has_mask, n, *outputs], dev, block_dim=BERHU_BLOCK)
    return loss, c, count


@_berhu.register_fake
def _(pred, target, mask, threshold):
    return pred.new_empty(()), pred.new_empty((1,)), pred.new_empty((1,))


@warp_op("berhu_bwd")
def _berhu_backward(
    grad_loss: torch.Tensor,
    pred: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor | None,
    c: torch.Tensor,
    count: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    B, C, H, W = pred.shape
    m, has_mask = _mask_arg(mask, pred)
    grad_pred = torch.empty_like(pred)
    grad_target = torch.empty_like(pred)
    inputs = [pred, target, m, has_mask, c, grad_loss.reshape(1), count, grad_pred, grad_target]
    launch(berhu_bwd, (B, C, H, W), inputs, pred.device)
    return grad_pred, grad_target


@_berhu_backward.register_fake
def _(grad_loss, pred, target, mask, c, count):
    return torch.empty_like(pred), torch.empty_like(pred)


def _berhu_setup(ctx, inputs, output):
    pred, target, mask, _ = inputs
    _, c, count = output
    ctx.mark_non_differentiable(c, count)
    ctx.save_for_backward(pred, target, mask, c, count)


def _berhu_grad(ctx, grad_loss, grad_c, grad_count):
    pred, target, mask, c, count = ctx.saved_tensors
    grad_pred, grad_target = _berhu_backward(grad_loss.contiguous(), pred, target, mask, c, count)
    return grad_pred, grad_target, None, None


_berhu.register_autograd(_berhu_grad, setup_context=_berhu_setup)


def berhu(
    pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None, threshold: float = 0.2
) -> torch.Tensor:
    """Reverse Huber (berHu) loss, the mean over the masked elements.

    d = |pred - target|; c = threshold * max d over the masked elements (no gradient through c);
    loss = mean over masked elements of (d if d <= c else (d^2 + c^2) / (2 c)); 0 when c = 0 or
    nothing is masked.

    Four Warp kernels and no torch op between them: the forward's two read pred, target and mask
    (the largest residual and the masked count, then the loss sum; each thread reduces BERHU_EPT
    elements, each block its threads' with tile reductions), the second and a one-block third
    reduce the blocks' partials (c, the count, the loss); the backward is per element. Every
    reduction has a fixed order, so the op is deterministic, and it never synchronises with the
    host (c = 0 and the empty mask are handled on the device), so it can be captured in a CUDA graph.

    Args:
        pred: (B, C, H, W) prediction.
        target: (B, C, H, W) target, same dtype and device.
        mask: optional (B, 1 or C, H, W); elements where it is > 0.5 count (bool or any real dtype;
            a one-channel mask broadcasts over the channels).
        threshold: c as a fraction of the largest residual, > 0.

    Returns:
        Scalar loss. Gradients flow to ``pred`` and ``target`` (``mask`` gets none).
    """
    pred = check_tensor("pred", pred)
    target = check_tensor("target", target)
    check_like("target", target, "pred", pred, dims=())
    if target.shape != pred.shape:
        raise ValueError(f"target must have pred's shape {tuple(pred.shape)}, got {_describe(target)}")
    if not torch.compiler.is_compiling() and (
        not isinstance(threshold, (int, float)) or not math.isfinite(threshold) or threshold <= 0
    ):
        raise ValueError(f"threshold must be a finite number > 0, got {threshold!r}")
    if mask is not None:
        mask = check_tensor("mask", mask, channels=(1, pred.shape[1]), float_only=False)
        check_like("mask", mask.to(pred.dtype), "pred", pred)
        mask = mask.to(pred.dtype)
    return _berhu(pred, target, mask, float(threshold))[0]


# One module build for both float dtypes (instead of one rebuild per first launch of each).
declare_float_overloads(berhu_max_count, berhu_sum, berhu_finish, berhu_bwd)
