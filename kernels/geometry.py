"""Camera geometry ops: depth backprojection, rigid flow, surface normals.

``backproject`` and ``rigid_flow`` are defined here; ``depth_normals`` lives in :mod:`kernels.normals`
and the pinhole-camera device functions they share in :mod:`kernels.camera`, both re-exported here.

All backwards are per-pixel Warp kernels (gather form for the normals' stencil); the small
camera-parameter gradients are sums over pixels, reduced in the same kernels per block of pixels
(Warp's block reduction) and over the blocks by torch: no atomics, bit-reproducible.
"""
from __future__ import annotations

import torch

from ._warp import warp_op, checked_before, remember_checked, host_checks_allowed, check_matrices, check_tensor, launch, scalar, wp, declare_float_overloads
from .camera import load_mat33, pixel_ray, point_at  # pixel_ray, point_at: re-exported (their home was here)
from .reference import MIN_DEPTH_Z

# depth_normals and its pieces, re-exported by name: this module was their home.
from .normals import (
    _depth_normals,
    _depth_normals_backward,
    _depth_normals_grad,
    _depth_normals_setup,
    depth_normals,
    depth_normals_bwd,
    depth_normals_fwd,
    tangent_grads_at,
    tangents_at,
)

# Camera-parameter gradients are sums over pixels: each block of RED_BLOCK threads reduces
# RED_PIXELS pixels of one image (thread lane takes pixels lane, lane + block_dim, ... of the block's
# range: coalesced) with Warp's block reduction, and torch sums the blocks' partials; a fixed order
# everywhere, so deterministic. On the CPU a block is one thread (without wp.config.enable_cpu_blocks)
# that then takes all the block's pixels: the same sums in another order.
RED_BLOCK = 256
RED_PIXELS = 8 * RED_BLOCK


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


@wp.kernel(enable_backward=False, module="unique", module_options={"block_dim": RED_BLOCK})
def backproject_bwd(
    grad_points: wp.array4d(dtype=wp.Float),
    depth: wp.array4d(dtype=wp.Float),
    K_inv: wp.array3d(dtype=wp.Float),
    # outputs
    grad_depth: wp.array4d(dtype=wp.Float),
    part_K_inv: wp.array3d(dtype=wp.Float),
):
    """dL/ddepth per pixel, and per block of pixels the partial sums of dL/dK_inv[i, j] =
    sum_p g_i(p) d(p) h_j(p), h = (x, y, 1), into ``part_K_inv[b, block]`` (row-major 3 x 3).
    Grid (B, ceil(H W / RED_PIXELS)) blocks."""
    b, blk, lane = wp.tid()
    H = depth.shape[2]
    W = depth.shape[3]
    Ki = load_mat33(K_inv, b)
    acc = wp.matrix(shape=(3, 3), dtype=depth.dtype)
    for k in range(RED_PIXELS / wp.block_dim()):
        p = blk * RED_PIXELS + k * wp.block_dim() + lane
        if p < H * W:
            y = p / W
            x = p % W
            h = wp.vector(depth.dtype(x), depth.dtype(y), depth.dtype(1.0))
            ray = Ki @ h
            d = depth[b, 0, y, x]
            g = grad_points.dtype(0.0)
            for i in range(3):
                gi = grad_points[b, i, y, x]
                g += gi * ray[i]
                for j in range(3):
                    acc[i, j] = acc[i, j] + gi * d * h[j]
            grad_depth[b, 0, y, x] = g
    for i in range(3):
        for j in range(3):
            total = wp.tile_sum(wp.tile(acc[i, j]))
            if lane == 0:
                part_K_inv[b, blk, i * 3 + j] = total[0]


@warp_op("backproject")
def _backproject(depth: torch.Tensor, K_inv: torch.Tensor) -> torch.Tensor:
    B, _, H, W = depth.shape
    points = torch.empty((B, 3, H, W), dtype=depth.dtype, device=depth.device)
    launch(backproject_fwd, (B, H, W), [depth, K_inv, points], depth.device)
    return points


@_backproject.register_fake
def _(depth, K_inv):
    B, _, H, W = depth.shape
    return depth.new_empty((B, 3, H, W))


@warp_op("backproject_bwd")
def _backproject_backward(
    grad_points: torch.Tensor, depth: torch.Tensor, K_inv: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    B, _, H, W = depth.shape
    grad_depth = torch.empty_like(depth)
    n_blocks = -(-H * W // RED_PIXELS)
    part_K_inv = depth.new_empty((B, n_blocks, 9))
    launch(backproject_bwd, (B, n_blocks), [grad_points, depth, K_inv, grad_depth, part_K_inv], depth.device,
           block_dim=RED_BLOCK)  # fmt: skip
    return grad_depth, part_K_inv.sum(1).view(B, 3, 3)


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


# ----------------------------------------------------------------------------------------------
# rigid_flow


@wp.func
def clamp_min(v: wp.Float, lo: wp.Float):
    """max(v, lo) keeping a NaN ``v`` NaN, as ``torch.clamp`` does (``wp.max(NaN, lo)`` is ``lo``)."""
    return wp.where(v < lo, lo, v)


@wp.func
def source_point(
    depth: wp.array4d(dtype=wp.Float),
    Km: wp.types.matrix(shape=(3, 3), dtype=wp.Float),
    T_src_tgt: wp.array3d(dtype=wp.Float),
    b: int,
    y: int,
    x: int,
):
    """(ray, X_s): the ray K^-1 [x, y, 1]^T and the backprojected point in the source camera."""
    # K^-1 per thread: 3x3 arithmetic is free next to the memory traffic, and it keeps the op
    # clear of torch's linalg (whose CUDA paths may not be capturable in a CUDA graph).
    ray = wp.inverse(Km) @ wp.vector(depth.dtype(x), depth.dtype(y), depth.dtype(1.0))
    R = load_mat33(T_src_tgt, b)  # the upper-left 3x3 block
    t = wp.vector(T_src_tgt[b, 0, 3], T_src_tgt[b, 1, 3], T_src_tgt[b, 2, 3])
    return ray, R @ (depth[b, 0, y, x] * ray) + t


@wp.kernel(enable_backward=False)
def rigid_flow_fwd(
    depth: wp.array4d(dtype=wp.Float),
    K: wp.array3d(dtype=wp.Float),
    T_src_tgt: wp.array3d(dtype=wp.Float),
    min_z: wp.Float,
    # outputs
    flow: wp.array4d(dtype=wp.Float),
    valid: wp.array4d(dtype=wp.Float),
):
    b, y, x = wp.tid()
    Km = load_mat33(K, b)
    _ray, Xs = source_point(depth, Km, T_src_tgt, b, y, x)
    z = Xs[2]
    num = Km @ Xs
    zc = clamp_min(z, min_z)
    flow[b, 0, y, x] = num[0] / zc - depth.dtype(x)
    flow[b, 1, y, x] = num[1] / zc - depth.dtype(y)
    valid[b, 0, y, x] = wp.where(z > min_z, depth.dtype(1.0), depth.dtype(0.0))


@wp.kernel(enable_backward=False, module="unique", module_options={"block_dim": RED_BLOCK})
def rigid_flow_bwd(
    grad_flow: wp.array4d(dtype=wp.Float),
    depth: wp.array4d(dtype=wp.Float),
    K: wp.array3d(dtype=wp.Float),
    T_src_tgt: wp.array3d(dtype=wp.Float),
    min_z: wp.Float,
    # outputs
    grad_depth: wp.array4d(dtype=wp.Float),
    part_Rt: wp.array3d(dtype=wp.Float),
):
    """dL/ddepth per pixel, and per block of pixels the partial sums of dL/d[R | t] = sum_p g(p)
    [X(p); 1]^T (g = dL/dX_s), 12 values into ``part_Rt[b, block]`` (row-major 3 x 4).
    Grid (B, ceil(H W / RED_PIXELS)) blocks."""
    b, blk, lane = wp.tid()
    H = depth.shape[2]
    W = depth.shape[3]
    zero = depth.dtype(0.0)
    Km = load_mat33(K, b)
    R = load_mat33(T_src_tgt, b)
    acc = wp.matrix(shape=(3, 4), dtype=depth.dtype)
    for k in range(RED_PIXELS / wp.block_dim()):
        p = blk * RED_PIXELS + k * wp.block_dim() + lane
        if p < H * W:
            y = p / W
            x = p % W
            ray, Xs = source_point(depth, Km, T_src_tgt, b, y, x)
            z = Xs[2]
            num = Km @ Xs
            zc = clamp_min(z, min_z)
            g0 = grad_flow[b, 0, y, x]
            g1 = grad_flow[b, 1, y, x]
            # flow_i = num_i / zc with num = K X_s: the numerator path, then the denominator path, which
            # (as torch.clamp's gradient) is open where z >= min_z.
            g = wp.transpose(Km) @ wp.vector(g0 / zc, g1 / zc, zero)
            gz = wp.where(z >= min_z, -(g0 * num[0] + g1 * num[1]) / (zc * zc), zero)
            g = g + wp.vector(zero, zero, gz)
            X = depth[b, 0, y, x] * ray
            for i in range(3):
                for j in range(3):
                    acc[i, j] = acc[i, j] + g[i] * X[j]
                acc[i, 3] = acc[i, 3] + g[i]
            grad_depth[b, 0, y, x] = wp.dot(wp.transpose(R) @ g, ray)
    for i in range(3):
        for j in range(4):
            total = wp.tile_sum(wp.tile(acc[i, j]))
            if lane == 0:
                part_Rt[b, blk, i * 4 + j] = total[0]


@warp_op("rigid_flow")
def _rigid_flow(depth: torch.Tensor, K: torch.Tensor, T_src_tgt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    B, _, H, W = depth.shape
    flow = torch.empty((B, 2, H, W), dtype=depth.dtype, device=depth.device)
    valid = torch.empty_like(depth)
    min_z = scalar(MIN_DEPTH_Z, depth.dtype)
    launch(rigid_flow_fwd, (B, H, W), [depth, K, T_src_tgt, min_z, flow, valid], depth.device)
    return flow, valid


@_rigid_flow.register_fake
def _(depth, K, T_src_tgt):
    B, _, H, W = depth.shape
    return depth.new_empty((B, 2, H, W)), depth.new_empty((B, 1, H, W))


@warp_op("rigid_flow_bwd")
def _rigid_flow_backward(
    grad_flow: torch.Tensor, depth: torch.Tensor, K: torch.Tensor, T_src_tgt: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    B, _, H, W = depth.shape
    grad_depth = torch.empty_like(depth)
    n_blocks = -(-H * W // RED_PIXELS)
    part_Rt = depth.new_empty((B, n_blocks, 12))
    min_z = scalar(MIN_DEPTH_Z, depth.dtype)
    args = [grad_flow, depth, K, T_src_tgt, min_z, grad_depth, part_Rt]
    launch(rigid_flow_bwd, (B, n_blocks), args, depth.device, block_dim=RED_BLOCK)
    # X_s = R X + t: [dL/dR | dL/dt], the blocks' partials summed; the last row of dL/dT is 0.
    grad_Rt = part_Rt.sum(1).view(B, 3, 4)
    return grad_depth, torch.nn.functional.pad(grad_Rt, (0, 0, 0, 1))


@_rigid_flow_backward.register_fake
def _(grad_flow, depth, K, T_src_tgt):
    return torch.empty_like(depth), torch.empty_like(T_src_tgt)


def _rigid_flow_setup(ctx, inputs, output):
    ctx.save_for_backward(*inputs)
    ctx.mark_non_differentiable(output[1])


def _rigid_flow_grad(ctx, grad_flow, grad_valid):
    depth, K, T_src_tgt = ctx.saved_tensors
    grad_depth, grad_T = _rigid_flow_backward(grad_flow.contiguous(), depth, K, T_src_tgt)
    return grad_depth, None, grad_T


_rigid_flow.register_autograd(_rigid_flow_grad, setup_context=_rigid_flow_setup)


def _det3(M: torch.Tensor) -> torch.Tensor:
    """Determinants of (B, 3, 3) matrices, elementwise (no linalg solver)."""
    return (M[:, 0] * torch.linalg.cross(M[:, 1], M[:, 2])).sum(-1)


def _check_invertible(name: str, M: torch.Tensor) -> None:
    """Refuse a singular (B, 3, 3) matrix, where the kernel's ``wp.inverse`` would silently give
    zeros. A host check like check_matrices' finiteness one, skipped where a sync is illegal."""
    if not host_checks_allowed(M):
        return
    if not bool((_det3(M) != 0).all()):
        det = _det3(M)
        bad = (det == 0).nonzero().flatten().tolist()
        raise ValueError(f"{name} must be invertible, got a singular matrix (determinant 0) at batch index "
                         f"{bad} of shape {tuple(M.shape)}, dtype {M.dtype}, device {M.device}")


def rigid_flow(
    depth: torch.Tensor, K: torch.Tensor, T_src_tgt: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Optical flow of the target pixels into the source view induced by depth and camera motion.

    X = depth(p) K^-1 [x, y, 1]^T; X_s = R X + t (R, t from ``T_src_tgt``);
    p_s = K X_s / max(z_s, 1e-3); flow = p_s - p; valid = z_s > 1e-3.

    Backprojection, transform and projection are one per-pixel Warp kernel (K is inverted in the
    kernel, a 3x3 per thread). The backward is one per-pixel kernel (dL/ddepth and dL/dX_s) plus a
    batched matmul reduction over pixels in torch for dL/dT_src_tgt: no atomics, deterministic. At
    the clamp the gradient follows ``torch.clamp``'s convention (it flows through z_s where
    z_s >= 1e-3).

    Args:
        depth: (B, 1, H, W) target depth along the optical axis.
        K: (B, 3, 3) intrinsics in pixels, finite and invertible (else ``ValueError``).
        T_src_tgt: (B, 4, 4) pose mapping target-camera points to source-camera points, finite
            (only its top 3x4 block is read).

    Returns:
        flow (B, 2, H, W) with channel 0 = x, and valid (B, 1, H, W) in {0, 1} (not
        differentiable). Gradients flow to ``depth`` and ``T_src_tgt``; ``K`` gets none.
    """
    depth = check_tensor("depth", depth, channels=1)
    K0, T0 = K, T_src_tgt  # as given: .contiguous() can make new tensors every call
    K = check_matrices("K", K, 3, depth.shape[0], depth, finite=False)
    T_src_tgt = check_matrices("T_src_tgt", T_src_tgt, 4, depth.shape[0], depth, finite=False)
    # One host sync for all value checks (this op runs per scale and source in every training step),
    # none for tensors checked before and unchanged since (the scales of a step share K and the
    # pose); only when it fails do the per-argument checks say which is wrong.
    if host_checks_allowed(K) and not (checked_before(K0, "invertible") and checked_before(T0, "finite")):
        if not bool(torch.isfinite(K).all() & torch.isfinite(T_src_tgt).all() & (_det3(K) != 0).all()):
            check_matrices("K", K, 3, depth.shape[0], depth)
            _check_invertible("K", K)
            check_matrices("T_src_tgt", T_src_tgt, 4, depth.shape[0], depth)
        remember_checked(K0, "invertible")
        remember_checked(T0, "finite")
    return _rigid_flow(depth, K, T_src_tgt)


# One module build for both float dtypes (instead of one rebuild per first launch of each).
declare_float_overloads(backproject_fwd, backproject_bwd, rigid_flow_fwd, rigid_flow_bwd)
