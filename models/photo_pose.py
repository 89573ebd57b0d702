"""A relative pose refined by direct image alignment: the T_src_tgt whose warp of the source image best
matches the target given the target's depth.

For target pixels p with depth d(p), X = d K^-1 [p, 1], X_s = R X + t and q = pi(K X_s); the residual is
r = I_src(q) - I_tgt(p). Gauss-Newton (Levenberg-damped, Huber-weighted) on a left
increment exp(delta) T, delta = (w, v): dX_s/d(w, v) = [-[X_s]_x, I], dq/dX_s = (K[:2] - q e_3^T) / z_s,
and dI_src/dq the source's central-difference gradient sampled at q; on the grey images (the
mean of the channels), every ``stride``-th pixel. Coarse to fine: the images are
blurred with each of ``sigmas`` in turn.

Unlike models/flow_pose.py, which fits the teacher flow, this fits the images' own intensities, so
the teacher's structured error does not enter. On the synthetic ``quick`` set's translating training
pairs (148, seed 1's SF-Net; from the flow's pose, its length given the depth; 3 steps at each of the
default levels): the rotation / direction error 1.0 / 31.7 deg (median) becomes 0.15 / 4.2 with the
true depth, 0.16 / 3.9 with that depth blurred (sigma 6 px), 0.94 / 28.1 with one constant depth per
image: it needs the depth's layout, not its detail. Everything runs under ``no_grad``.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from .transforms import pose_vec_to_mat, projection_jacobian

__all__ = ["photo_refine"]


def _blur(x: torch.Tensor, sigma: float) -> torch.Tensor:
    if sigma <= 0:
        return x
    r = max(1, int(3 * sigma + 0.5))
    k = torch.exp(-torch.arange(-r, r + 1, dtype=x.dtype, device=x.device) ** 2 / (2 * sigma * sigma))
    k = (k / k.sum()).repeat(x.shape[1], 1, 1, 1)
    x = F.conv2d(F.pad(x, (r, r, 0, 0), mode="replicate"), k.view(-1, 1, 1, 2 * r + 1), groups=x.shape[1])
    return F.conv2d(F.pad(x, (0, 0, r, r), mode="replicate"), k.view(-1, 1, 2 * r + 1, 1), groups=x.shape[1])


def _gradients(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    p = F.pad(x, (1, 1, 1, 1), mode="replicate")
    return (p[..., 1:-1, 2:] - p[..., 1:-1, :-2]) / 2, (p[..., 2:, 1:-1] - p[..., :-2, 1:-1]) / 2


def _sample(images: torch.Tensor, q: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """images (B, C, H, W) at q (B, 2, P) in pixels -> (B, C, P), bilinear, align_corners."""
    grid = torch.stack([q[:, 0] / max(W - 1, 1) * 2 - 1, q[:, 1] / max(H - 1, 1) * 2 - 1], -1)
    return F.grid_sample(images, grid[:, None], align_corners=True, padding_mode="border")[:, :, 0]


def _check(name: str, t, shape: tuple, like: torch.Tensor | None = None) -> None:
    if not isinstance(t, torch.Tensor) or not t.is_floating_point():
        raise TypeError(f"photo_refine: {name} must be a float tensor, got {type(t).__name__}"
                        + (f" of dtype {t.dtype}" if isinstance(t, torch.Tensor) else ""))
    if t.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, t.shape)):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"photo_refine: {name} must have shape {want}, got {tuple(t.shape)} ({t.dtype})")
    if like is not None and t.device != like.device:
        raise ValueError(f"photo_refine: {name} is on {t.device}, the pose on {like.device}")


@torch.no_grad()
def photo_refine(T: torch.Tensor, depth: torch.Tensor, K: torch.Tensor, image_tgt: torch.Tensor,
                 image_src: torch.Tensor, iters: int = 5, sigmas: tuple[float, ...] = (2.0, 1.0),
                 huber: float = 0.02, damping: float = 1e-3, stride: int = 2, min_points: int = 64) -> torch.Tensor:
    """T_src_tgt (B, 4, 4) refined to align ``image_src`` onto ``image_tgt`` given ``depth``.

    Args:
        T: (B, 4, 4) the starting T_src_tgt (its translation in the depth's units).
        depth: (B, 1, H, W) the target's depth; pixels with depth <= 0 are not used.
        K: (B, 3, 3) intrinsics in pixels.
        image_tgt, image_src: (B, C, H, W) images in [0, 1].
        iters: Gauss-Newton steps per blur level.
        sigmas: the blur of each level, pixels (0 = none), coarse to fine.
        huber: the residuals' Huber threshold, in intensity.
        damping: Levenberg's damping, a multiple of the mean diagonal of the normal matrix.
        stride: every ``stride``-th pixel in x and y is aligned.
        min_points: a pair with fewer usable pixels keeps its pose.
        A pair whose final Huber cost (the finest level, on the pixels both poses see) is above its
        starting pose's keeps the starting pose.
    Returns:
        (B, 4, 4) in T's dtype.
    """
    _check("T", T, (None, 4, 4))
    B = T.shape[0]
    _check("depth", depth, (B, 1, None, None), T)
    H, W = depth.shape[-2:]
    _check("K", K, (B, 3, 3), T)
    _check("image_tgt", image_tgt, (B, None, H, W), T)
    _check("image_src", image_src, tuple(image_tgt.shape), T)
    dt, out_dtype = torch.float32, T.dtype
    if not sigmas or iters <= 0:
        return T.clone()
    T, depth, K = T.to(dt).clone(), depth.to(dt), K.to(dt)
    ys, xs = torch.meshgrid(torch.arange(H, dtype=dt, device=T.device), torch.arange(W, dtype=dt, device=T.device),
                            indexing="ij")
    pix = torch.stack([xs, ys, torch.ones_like(xs)])[:, ::stride, ::stride].reshape(1, 3, -1)
    d = depth[..., ::stride, ::stride].reshape(B, 1, -1)
    X = (torch.linalg.inv(K) @ pix) * d  # (B, 3, P); a singular K is refused here
    has_depth = d[:, 0] > 0
    eye = torch.eye(6, dtype=dt, device=T.device)

    def project(T):
        Xs = T[:, :3, :3] @ X + T[:, :3, 3:]
        z = Xs[:, 2]
        q = (K[:, :2] @ Xs) / z.clamp_min(1e-3)[:, None]
        ok = has_depth & (z > 1e-3) & (q[:, 0] >= 0) & (q[:, 0] <= W - 1) & (q[:, 1] >= 0) & (q[:, 1] <= H - 1)
        return Xs, q, ok

    def cost(T, It, Is):
        """Per pair: the Huber cost of the residual of every pixel, and which pixels count."""
        _, q, ok = project(T)
        a = (_sample(Is, q, H, W)[:, 0] - It).abs()
        return torch.where(a <= huber, a * a / 2, huber * (a - huber / 2)), ok

    start = T.clone()
    for sigma in sigmas:
        It = _blur(image_tgt.to(dt).mean(1, keepdim=True), sigma)[..., ::stride, ::stride].reshape(B, -1)
        Is = _blur(image_src.to(dt).mean(1, keepdim=True), sigma)
        gx, gy = _gradients(Is)
        stacked = torch.cat([Is, gx, gy], 1)  # sampled together: the grey source and its gradients
        for _ in range(iters):
            Xs, q, ok = project(T)
            s = _sample(stacked, q, H, W)  # (B, 3, P)
            r = s[:, 0] - It  # (B, P)
            J = torch.einsum("bpk,bpkj->bpj", s[:, 1:].transpose(1, 2), projection_jacobian(Xs.transpose(1, 2), K))  # (B, P, 6)
            w = (huber / r.abs().clamp_min(1e-12)).clamp(max=1) * ok
            Hn = torch.einsum("bpi,bp,bpj->bij", J, w, J)
            gn = torch.einsum("bpi,bp,bp->bi", J, w, r)
            lam = damping * Hn.diagonal(dim1=1, dim2=2).mean(-1).clamp_min(1e-12)
            # solve_ex: no host sync on a GPU; a degenerate pair's step is caught by the final cost test
            delta = -torch.linalg.solve_ex(Hn + lam[:, None, None] * eye, gn[..., None]).result[..., 0]
            delta = torch.where((ok.sum(1) >= min_points)[:, None], delta, torch.zeros_like(delta))
            T = pose_vec_to_mat(delta[:, :3], delta[:, 3:]) @ T
    # A pair whose alignment did not lower the finest level's cost (on the pixels both poses see) keeps
    # its starting pose: Gauss-Newton can wander off where the images hold too little texture.
    (c0, ok0), (c1, ok1) = cost(start, It, Is), cost(T, It, Is)
    both = (ok0 & ok1).to(dt)
    worse = ~((c1 * both).sum(1) <= (c0 * both).sum(1))  # a pose gone non-finite counts as worse
    T = torch.where(worse[:, None, None], start, T)
    return T.to(out_dtype)
