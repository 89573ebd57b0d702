"""Surface normals of a depth map: the ``depth_normals`` op (forward and gather-form backward kernels,
its torch custom ops and the public function). Re-exported by :mod:`kernels.geometry`.
"""
from __future__ import annotations

import torch

from ._warp import warp_op, check_matrices, check_min_size, check_tensor, launch, scalar, wp, declare_float_overloads
from .camera import pixel_ray, point_at
from .reference import NORMAL_EPS


@wp.func
def tangents_at(depth: wp.array4d(dtype=wp.Float), K_inv: wp.array3d(dtype=wp.Float), b: int, y: int, x: int):
    """Forward-difference tangents (t_x, t_y) of the backprojected points; the last column / row
    reuses the difference before it."""
    x0 = wp.min(x, depth.shape[3] - 2)
    y0 = wp.min(y, depth.shape[2] - 2)
    tx = point_at(depth, K_inv, b, y, x0 + 1) - point_at(depth, K_inv, b, y, x0)
    ty = point_at(depth, K_inv, b, y0 + 1, x) - point_at(depth, K_inv, b, y0, x)
    return tx, ty


@wp.func
def tangent_grads_at(
    grad_normals: wp.array4d(dtype=wp.Float),
    depth: wp.array4d(dtype=wp.Float),
    K_inv: wp.array3d(dtype=wp.Float),
    eps: wp.Float,
    b: int,
    y: int,
    x: int,
):
    """(dL/dt_x, dL/dt_y) at pixel (y, x), recomputed from the depth."""
    tx, ty = tangents_at(depth, K_inv, b, y, x)
    n = wp.cross(ty, tx)
    length = wp.length(n)
    g = wp.vector(grad_normals[b, 0, y, x], grad_normals[b, 1, y, x], grad_normals[b, 2, y, x])
    # u = n / max(|n|, eps); like torch.clamp, the norm's gradient is open where |n| >= eps.
    gn = g / eps
    if length >= eps:
        u = n / length
        gn = (g - u * wp.dot(u, g)) / length
    # n = t_y x t_x  =>  dL/dt_x = gn x t_y, dL/dt_y = t_x x gn.
    return wp.cross(gn, ty), wp.cross(tx, gn)


@wp.kernel(enable_backward=False)
def depth_normals_fwd(
    depth: wp.array4d(dtype=wp.Float),
    K_inv: wp.array3d(dtype=wp.Float),
    eps: wp.Float,
    # outputs
    normals: wp.array4d(dtype=wp.Float),
):
    b, y, x = wp.tid()
    tx, ty = tangents_at(depth, K_inv, b, y, x)
    n = wp.cross(ty, tx)
    n = n / wp.max(wp.length(n), eps)
    for i in range(3):
        normals[b, i, y, x] = n[i]


@wp.kernel(enable_backward=False)
def depth_normals_bwd(
    grad_normals: wp.array4d(dtype=wp.Float),
    depth: wp.array4d(dtype=wp.Float),
    K_inv: wp.array3d(dtype=wp.Float),
    eps: wp.Float,
    # outputs
    grad_depth: wp.array4d(dtype=wp.Float),
):
    # Gather form: X(y, x) enters t_x of pixels (y, x-1) [+], (y, x) [- or, in the last column, +]
    # and, in column W-2, (y, W-1) [-]; the same along y for t_y.
    b, y, x = wp.tid()
    H = depth.shape[2]
    W = depth.shape[3]
    gtx, gty = tangent_grads_at(grad_normals, depth, K_inv, eps, b, y, x)
    gX = wp.where(x < W - 1, -gtx, gtx) + wp.where(y < H - 1, -gty, gty)
    if x >= 1:
        gl, _gy = tangent_grads_at(grad_normals, depth, K_inv, eps, b, y, x - 1)
        gX = gX + gl
    if x == W - 2:
        gr, _gy = tangent_grads_at(grad_normals, depth, K_inv, eps, b, y, W - 1)
        gX = gX - gr
    if y >= 1:
        _gx, gu = tangent_grads_at(grad_normals, depth, K_inv, eps, b, y - 1, x)
        gX = gX + gu
    if y == H - 2:
        _gx, gd = tangent_grads_at(grad_normals, depth, K_inv, eps, b, H - 1, x)
        gX = gX - gd
    grad_depth[b, 0, y, x] = wp.dot(gX, pixel_ray(K_inv, b, y, x))


@warp_op("depth_normals")
def _depth_normals(depth: torch.Tensor, K_inv: torch.Tensor) -> torch.Tensor:
    B, _, H, W = depth.shape
    normals = torch.empty((B, 3, H, W), dtype=depth.dtype, device=depth.device)
    eps = scalar(NORMAL_EPS, depth.dtype)
    launch(depth_normals_fwd, (B, H, W), [depth, K_inv, eps, normals], depth.device)
    return normals


@_depth_normals.register_fake
def _(depth, K_inv):
    B, _, H, W = depth.shape
    return depth.new_empty((B, 3, H, W))


@warp_op("depth_normals_bwd")
def _depth_normals_backward(grad_normals: torch.Tensor, depth: torch.Tensor, K_inv: torch.Tensor) -> torch.Tensor:
    B, _, H, W = depth.shape
    grad_depth = torch.empty_like(depth)
    eps = scalar(NORMAL_EPS, depth.dtype)
    launch(depth_normals_bwd, (B, H, W), [grad_normals, depth, K_inv, eps, grad_depth], depth.device)
    return grad_depth


@_depth_normals_backward.register_fake
def _(grad_normals, depth, K_inv):
    return torch.empty_like(depth)


def _depth_normals_setup(ctx, inputs, output):
    ctx.save_for_backward(*inputs)


def _depth_normals_grad(ctx, grad_normals):
    depth, K_inv = ctx.saved_tensors
    return _depth_normals_backward(grad_normals.contiguous(), depth, K_inv), None


_depth_normals.register_autograd(_depth_normals_grad, setup_context=_depth_normals_setup)


def depth_normals(depth: torch.Tensor, K_inv: torch.Tensor) -> torch.Tensor:
    """Unit surface normals of the backprojected depth map, facing the camera.

    X = backproject(depth, K_inv); t_x(y, x) = X(y, x+1) - X(y, x), t_y(y, x) = X(y+1, x) - X(y, x)
    (the last column / row reuses the difference before it); n = t_y x t_x / max(|t_y x t_x|, 1e-12).
    A fronto-parallel plane gives (0, 0, -1).

    The forward is one per-pixel kernel. The backward is one gather-form kernel: each depth pixel
    recomputes the tangent gradients of the (up to five) pixels whose tangents it enters and sums
    them; no atomics, bit-reproducible.

    Args:
        depth: (B, 1, H, W) depth, H and W >= 2.
        K_inv: (B, 3, 3) inverse intrinsics, finite.

    Returns:
        (B, 3, H, W) unit normals. Differentiable in ``depth`` only: ``K_inv`` gets no gradient
        (it is a camera constant in training).
    """
    depth = check_tensor("depth", depth, channels=1)
    check_min_size("depth", depth, 2, 2, "normals take forward differences along x and y")
    K_inv = check_matrices("K_inv", K_inv, 3, depth.shape[0], depth)
    return _depth_normals(depth, K_inv)


# One module build for both float dtypes (instead of one rebuild per first launch of each).
declare_float_overloads(depth_normals_fwd, depth_normals_bwd)
