"""Edge-aware first-order smoothness: the ``edge_aware_smoothness`` op (a per-pixel forward kernel, a
gather-form backward kernel, its torch custom ops and the public function). Re-exported by
:mod:`kernels.losses`.
"""
from __future__ import annotations

import torch

from ._funcs import signum
from ._warp import warp_op, check_like, check_tensor, launch, scalar, wp, declare_float_overloads


@wp.func
def edge_weight(image: wp.array4d(dtype=wp.Float), b: int, y: int, x: int, dy: int, dx: int):
    """exp(-mean_c |I(y + dy, x + dx) - I(y, x)|)."""
    s = image.dtype(0.0)
    for c in range(image.shape[1]):
        s += wp.abs(image[b, c, y + dy, x + dx] - image[b, c, y, x])
    return wp.exp(-s / image.dtype(image.shape[1]))


@wp.kernel(enable_backward=False)
def smoothness_fwd(
    field: wp.array4d(dtype=wp.Float),
    image: wp.array4d(dtype=wp.Float),
    inv_nx: wp.Float,
    inv_ny: wp.Float,
    # outputs
    terms: wp.array4d(dtype=wp.Float),
):
    # terms(y, x): the weighted differences starting at (y, x), pre-divided by their counts, so
    # that their sum is the loss.
    b, y, x = wp.tid()
    H = field.shape[2]
    W = field.shape[3]
    out = field.dtype(0.0)
    if x < W - 1:
        s = field.dtype(0.0)
        for c in range(field.shape[1]):
            s += wp.abs(field[b, c, y, x + 1] - field[b, c, y, x])
        out += s * edge_weight(image, b, y, x, 0, 1) * inv_nx
    if y < H - 1:
        s = field.dtype(0.0)
        for c in range(field.shape[1]):
            s += wp.abs(field[b, c, y + 1, x] - field[b, c, y, x])
        out += s * edge_weight(image, b, y, x, 1, 0) * inv_ny
    terms[b, 0, y, x] = out


@wp.kernel(enable_backward=False)
def smoothness_bwd(
    grad_loss: wp.array1d(dtype=wp.Float),
    field: wp.array4d(dtype=wp.Float),
    image: wp.array4d(dtype=wp.Float),
    inv_nx: wp.Float,
    inv_ny: wp.Float,
    # outputs
    grad_field: wp.array4d(dtype=wp.Float),
):
    # Gather form: F(y, x) enters the differences (x-1 -> x), (x -> x+1), (y-1 -> y), (y -> y+1).
    b, y, x = wp.tid()
    H = field.shape[2]
    W = field.shape[3]
    zero = field.dtype(0.0)
    g = grad_loss[0]
    w_left = zero
    w_right = zero
    w_up = zero
    w_down = zero
    if x >= 1:
        w_left = edge_weight(image, b, y, x - 1, 0, 1) * inv_nx * g
    if x < W - 1:
        w_right = edge_weight(image, b, y, x, 0, 1) * inv_nx * g
    if y >= 1:
        w_up = edge_weight(image, b, y - 1, x, 1, 0) * inv_ny * g
    if y < H - 1:
        w_down = edge_weight(image, b, y, x, 1, 0) * inv_ny * g
    for c in range(field.shape[1]):
        f = field[b, c, y, x]
        acc = zero
        if x >= 1:
            acc += signum(f - field[b, c, y, x - 1]) * w_left
        if x < W - 1:
            acc -= signum(field[b, c, y, x + 1] - f) * w_right
        if y >= 1:
            acc += signum(f - field[b, c, y - 1, x]) * w_up
        if y < H - 1:
            acc -= signum(field[b, c, y + 1, x] - f) * w_down
        grad_field[b, c, y, x] = acc


def _inverse_counts(field: torch.Tensor) -> tuple[float, float]:
    """1 / (number of x differences), 1 / (number of y differences); 0 where there are none."""
    B, C, H, W = field.shape
    nx = B * C * H * (W - 1)
    ny = B * C * (H - 1) * W
    return (1.0 / nx if nx else 0.0), (1.0 / ny if ny else 0.0)


@warp_op("edge_aware_smoothness")
def _edge_aware_smoothness(field: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    B, _, H, W = field.shape
    inv_nx, inv_ny = _inverse_counts(field)
    terms = torch.empty((B, 1, H, W), dtype=field.dtype, device=field.device)
    args = [field, image, scalar(inv_nx, field.dtype), scalar(inv_ny, field.dtype), terms]
    launch(smoothness_fwd, (B, H, W), args, field.device)
    return terms.sum()


@_edge_aware_smoothness.register_fake
def _(field, image):
    return field.new_empty(())


@warp_op("edge_aware_smoothness_bwd")
def _edge_aware_smoothness_backward(grad_loss: torch.Tensor, field: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    B, _, H, W = field.shape
    inv_nx, inv_ny = _inverse_counts(field)
    grad_field = torch.empty_like(field)
    args = [grad_loss.reshape(1), field, image, scalar(inv_nx, field.dtype), scalar(inv_ny, field.dtype), grad_field]
    launch(smoothness_bwd, (B, H, W), args, field.device)
    return grad_field


@_edge_aware_smoothness_backward.register_fake
def _(grad_loss, field, image):
    return torch.empty_like(field)


def _smoothness_setup(ctx, inputs, output):
    ctx.save_for_backward(*inputs)


def _smoothness_grad(ctx, grad_loss):
    field, image = ctx.saved_tensors
    return _edge_aware_smoothness_backward(grad_loss.contiguous(), field, image), None


_edge_aware_smoothness.register_autograd(_smoothness_grad, setup_context=_smoothness_setup)


def edge_aware_smoothness(field: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """Edge-aware first-order smoothness of a field (depth, disparity, flow) guided by an image.

    loss = mean |d_x F| exp(-mean_c |d_x I|) + mean |d_y F| exp(-mean_c |d_y I|), forward
    differences, the means over all (B, C_F) and difference positions; an axis of size 1 adds 0.

    One per-pixel forward kernel (weighted terms, summed in torch) and one gather-form backward
    kernel (each field pixel gathers from the two differences it enters per axis): no atomics,
    deterministic.

    Args:
        field: (B, C_F, H, W) field to smooth.
        image: (B, C_I, H, W) guide image, same dtype and device.

    Returns:
        Scalar loss. Differentiable in ``field`` only: ``image`` is treated as data and gets no
        gradient (its gradient is None even if it requires one).
    """
    field = check_tensor("field", field)
    image = check_tensor("image", image)
    check_like("image", image, "field", field)
    return _edge_aware_smoothness(field, image)


# One module build for both float dtypes (instead of one rebuild per first launch of each).
declare_float_overloads(smoothness_fwd, smoothness_bwd)
