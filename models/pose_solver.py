"""The relative pose that best explains a flow given a depth: robust Gauss-Newton on the rigid flow.

For a target depth d and flow F (flow_tgt_src, pixels), find T_src_tgt minimising

    sum_p  rho( || pi(K T X_p) - p - F(p) || ),     X_p = d(p) K^-1 [p, 1]

(rho: Huber with ``huber_px``), by ``iters`` Gauss-Newton steps on a left perturbation
T <- exp([w, v]) T. The Jacobian of a pixel's flow with respect to (w, v) is
dpi/dX' [-[X']_x | I], X' = R X + t. A step is damped (Levenberg-Marquardt, ``damping`` times the
mean diagonal). Given every pixel's depth, the pose has six unknowns against thousands of flow
vectors: far better posed than an essential matrix from the flow alone, whose translation the
small parallax of adjacent indoor frames barely fixes (RESULTS.md).

Everything runs in torch under ``no_grad``: the solved pose is a constant for the losses.
"""
from __future__ import annotations

import torch

from .transforms import pose_vec_to_mat, projection_jacobian

__all__ = ["solve_pose"]


@torch.no_grad()
def solve_pose(
    depth: torch.Tensor,
    flow: torch.Tensor,
    K: torch.Tensor,
    T_init: torch.Tensor,
    valid: torch.Tensor | None = None,
    iters: int = 3,
    huber_px: float = 1.0,
    damping: float = 1e-4,
    stride: int = 2,
    dof: str = "all",
) -> torch.Tensor:
    """T_src_tgt (B, 4, 4) refined from ``T_init`` so that the rigid flow of ``depth`` fits ``flow``.

    Args:
        depth: (B, 1, H, W) target depth (any scale: the translation comes out in its units).
        flow: (B, 2, H, W) flow_tgt_src in pixels.
        K: (B, 3, 3) intrinsics.
        T_init: (B, 4, 4) starting pose.
        valid: optional (B, 1, H, W) mask of pixels to use (> 0.5).
        iters: Gauss-Newton steps.
        huber_px: residual (pixels) above which a pixel's weight falls as huber_px / |r|.
        damping: Levenberg-Marquardt damping relative to the mean diagonal of J^T W J.
        stride: use every ``stride``-th pixel in each direction (the pose needs far fewer than all).
        dof: ``"all"`` (rotation and translation); ``"translation"``: the rotation of ``T_init`` is
            kept and only the translation is fitted (given the rotation and the depth, the flow is
            linear in the translation's direction up to the projection: a 3x3 system per step);
            ``"rotation"``: only a turn of the source camera about its centre is fitted (``T_init``'s
            camera centre is kept); ``"length"``: only the translation's length (its factor, kept within
            [1/4, 4] of ``T_init``'s), the rotation and the direction kept.
    """
    if dof not in ("all", "translation", "rotation", "length"):
        raise ValueError(f"dof must be 'all', 'translation', 'rotation' or 'length', got {dof!r}")
    B, _, H, W = depth.shape
    dt = torch.float64
    d = depth[:, 0, ::stride, ::stride].to(dt)
    F = flow[:, :, ::stride, ::stride].to(dt)
    ys, xs = torch.meshgrid(torch.arange(0, H, stride, device=depth.device, dtype=dt),
                            torch.arange(0, W, stride, device=depth.device, dtype=dt), indexing="ij")
    Kd = K.to(dt)
    fx, fy, cx, cy, s = Kd[:, 0, 0], Kd[:, 1, 1], Kd[:, 0, 2], Kd[:, 1, 2], Kd[:, 0, 1]
    # X = d K^-1 [x, y, 1] for an upper-triangular K
    yn = (ys[None] - cy[:, None, None]) / fy[:, None, None]
    xn = (xs[None] - cx[:, None, None] - s[:, None, None] * yn) / fx[:, None, None]
    X = torch.stack([xn * d, yn * d, d], -1).reshape(B, -1, 3)  # (B, N, 3)
    target = torch.stack([xs[None] + F[:, 0], ys[None] + F[:, 1]], -1).reshape(B, -1, 2)
    w_valid = (d > 0).reshape(B, -1).to(dt)
    if valid is not None:
        w_valid = w_valid * (valid[:, 0, ::stride, ::stride].reshape(B, -1) > 0.5).to(dt)
    T = T_init.to(dt).clone()
    eye = torch.eye({"all": 6, "length": 1}.get(dof, 3), dtype=dt, device=depth.device)
    t0 = T[:, :3, 3].clone()  # dof "length": t = factor * t0
    factor = torch.ones(B, dtype=dt, device=depth.device)
    for _ in range(iters):
        Xp = X @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]  # (B, N, 3)
        z = Xp[..., 2].clamp(min=1e-3)
        u = fx[:, None] * Xp[..., 0] / z + s[:, None] * Xp[..., 1] / z + cx[:, None]
        v = fy[:, None] * Xp[..., 1] / z + cy[:, None]
        r = torch.stack([u, v], -1) - target  # (B, N, 2)
        J = projection_jacobian(Xp, Kd)  # (B, N, 2, 6)
        if dof == "translation":
            J = J[..., 3:]
        elif dof == "rotation":
            J = J[..., :3]
        elif dof == "length":  # d flow / d factor = d flow / d t . t0
            J = J[..., 3:] @ t0[:, None, :, None]
        norm = r.norm(dim=-1)
        w = w_valid * torch.where(norm > huber_px, huber_px / norm.clamp(min=1e-12), torch.ones_like(norm))
        w = w * (z > 1e-3).to(dt)
        Jw = J * w[..., None, None]
        A = torch.einsum("bnki,bnkj->bij", Jw, J)
        g = torch.einsum("bnki,bnk->bi", Jw, r)
        lam = damping * A.diagonal(dim1=1, dim2=2).mean(-1).clamp(min=1e-12)
        xi = -torch.linalg.solve(A + lam[:, None, None] * eye, g)
        if dof == "translation":  # exp([0, v]) T = [R, t + v]: the rotation stays exactly
            T = T.clone()
            T[:, :3, 3] = T[:, :3, 3] + xi
        elif dof == "length":
            factor = (factor + xi[:, 0]).clamp(0.25, 4.0)
            T = T.clone()
            T[:, :3, 3] = t0 * factor[:, None]
        elif dof == "rotation":  # exp([w, 0]) T: the source camera turns about its centre
            T = pose_vec_to_mat(xi, torch.zeros_like(xi)) @ T
        else:
            T = pose_vec_to_mat(xi[:, :3], xi[:, 3:]) @ T
    return T.to(T_init.dtype)
