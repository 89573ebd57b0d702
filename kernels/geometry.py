"""Camera geometry ops: depth backprojection, rigid flow, surface normals.

All backwards are per-pixel Warp kernels plus, for the small camera-parameter gradients, one
reduction over pixels done as a batched matmul in torch: no atomics, bit-reproducible.
"""
from __future__ import annotations

import torch

from ._warp import check_matrices, check_tensor, launch, wp

# ----------------------------------------------------------------------------------------------
# backproject


@wp.kernel(enable_backward=False)
def backproject_fwd(
    depth: wp.array4d(dtype=wp.Float),
    K_inv: wp.array3d(dtype=wp.Float),
    # outputs
    points: wp.array4d(dtype=wp.Float),
):
    b, y, x = wp.tid()
    d = depth[b, 0, y, x]
    fx = depth.dtype(x)
    fy = depth.dtype(y)
    for i in range(3):
        points[b, i, y, x] = d * (K_inv[b, i, 0] * fx + K_inv[b, i, 1] * fy + K_inv[b, i, 2])


@wp.kernel(enable_backward=False)
def backproject_bwd(
    grad_points: wp.array4d(dtype=wp.Float),
    K_inv: wp.array3d(dtype=wp.Float),
    # outputs
    grad_depth: wp.array4d(dtype=wp.Float),
):
    b, y, x = wp.tid()
    fx = grad_points.dtype(x)
    fy = grad_points.dtype(y)
    g = grad_points.dtype(0.0)
    for i in range(3):
        g += grad_points[b, i, y, x] * (K_inv[b, i, 0] * fx + K_inv[b, i, 1] * fy + K_inv[b, i, 2])
    grad_depth[b, 0, y, x] = g


def _homogeneous_grid(H: int, W: int, like: torch.Tensor) -> torch.Tensor:
    """(3, H*W) rows x, y, 1 of every pixel centre."""
    y, x = torch.meshgrid(
        torch.arange(H, dtype=like.dtype, device=like.device),
        torch.arange(W, dtype=like.dtype, device=like.device),
        indexing="ij",
    )
    return torch.stack([x.reshape(-1), y.reshape(-1), torch.ones(H * W, dtype=like.dtype, device=like.device)])


@torch.library.custom_op("movingindoor::backproject", mutates_args=())
def _backproject(depth: torch.Tensor, K_inv: torch.Tensor) -> torch.Tensor:
    B, _, H, W = depth.shape
    points = torch.empty((B, 3, H, W), dtype=depth.dtype, device=depth.device)
    launch(backproject_fwd, (B, H, W), [depth, K_inv, points], depth.device)
    return points


@_backproject.register_fake
def _(depth, K_inv):
    B, _, H, W = depth.shape
    return depth.new_empty((B, 3, H, W))


@torch.library.custom_op("movingindoor::backproject_bwd", mutates_args=())
def _backproject_backward(
    grad_points: torch.Tensor, depth: torch.Tensor, K_inv: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    B, _, H, W = depth.shape
    grad_depth = torch.empty_like(depth)
    launch(backproject_bwd, (B, H, W), [grad_points, K_inv, grad_depth], depth.device)
    # dL/dK_inv[b, i, j] = sum_p g_i(p) d(p) h_j(p): one batched matmul, deterministic.
    gd = (grad_points * depth).reshape(B, 3, H * W)
    grad_K_inv = gd @ _homogeneous_grid(H, W, depth).T
    return grad_depth, grad_K_inv


@_backproject_backward.register_fake
def _(grad_points, depth, K_inv):
    return torch.empty_like(depth), torch.empty_like(K_inv)


def _backproject_setup(ctx, inputs, output):
    ctx.save_for_backward(*inputs)


def _backproject_grad(ctx, grad_points):
    depth, K_inv = ctx.saved_tensors
    return _backproject_backward(grad_points.contiguous(), depth, K_inv)


_backproject.register_autograd(_backproject_grad, setup_context=_backproject_setup)


def backproject(depth: torch.Tensor, K_inv: torch.Tensor) -> torch.Tensor:
    """Backproject every pixel to a camera-frame 3-D point.

    X(p) = depth(p) * K_inv [x, y, 1]^T.

    Args:
        depth: (B, 1, H, W) depth along the optical axis.
        K_inv: (B, 3, 3) inverse intrinsics, finite.

    Returns:
        (B, 3, H, W) points. Differentiable in ``depth`` and ``K_inv``; deterministic.
    """
    depth = check_tensor("depth", depth, channels=1)
    K_inv = check_matrices("K_inv", K_inv, 3, depth.shape[0], depth)
    return _backproject(depth, K_inv)
