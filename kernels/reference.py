"""Plain-torch twins of every op in :mod:`kernels`, with the same signatures.

They are the definitions the Warp kernels are tested against, the baselines the benchmarks time,
and the fallback selected with ``ops: torch`` in a training config. They are written for clarity and
autograd-correctness, not speed. Conventions are those of the package docstring (:mod:`kernels`).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = [
    "pixel_grid",
    "bilinear_warp_ref",
    "ssim_ref",
    "photometric_error_ref",
    "berhu_ref",
    "backproject_ref",
    "rigid_flow_ref",
    "cspn_propagate_ref",
    "edge_aware_smoothness_ref",
    "depth_normals_ref",
]

SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2
MIN_DEPTH_Z = 1e-3
CSPN_EPS = 1e-8
NORMAL_EPS = 1e-12
# Neighbour offsets (dy, dx) of the 8 CSPN affinity channels, row-major around the centre.
CSPN_OFFSETS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))


def pixel_grid(H: int, W: int, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixel centres ``(x, y)``, each (H, W), in ``like``'s dtype and device."""
    y, x = torch.meshgrid(
        torch.arange(H, dtype=like.dtype, device=like.device),
        torch.arange(W, dtype=like.dtype, device=like.device),
        indexing="ij",
    )
    return x, y


def bilinear_warp_ref(
    image: torch.Tensor, flow: torch.Tensor, padding: str = "zeros"
) -> tuple[torch.Tensor, torch.Tensor]:
    """warped(p) = image sampled bilinearly at p + flow(p); valid = sample point inside the image.

    Equals ``grid_sample(image, grid, align_corners=True, padding_mode=padding)`` (for H, W > 1).
    Written with explicit gathers so that H or W of 1 follows the same definition.

    Non-finite values, as in the Warp op: a NaN flow samples nowhere (warped NaN at its pixel, its
    flow gradient NaN, no image gradient); corners outside the image read 0 whatever the pixel the
    clamped index lands on holds (a NaN border pixel reaches only samples that include it).
    """
    B, C, H, W = image.shape
    gx, gy = pixel_grid(H, W, image)
    x = gx + flow[:, 0]
    y = gy + flow[:, 1]
    valid = ((x >= 0) & (x <= W - 1) & (y >= 0) & (y <= H - 1)).to(image.dtype).unsqueeze(1)
    # floor(NaN) is no index: sample a NaN-flow pixel at (0, 0) and put the NaN back at the end.
    nan = torch.isnan(x) | torch.isnan(y)
    x = torch.where(nan, 0, x)
    y = torch.where(nan, 0, y)
    if padding == "border":
        x = x.clamp(0, W - 1)
        y = y.clamp(0, H - 1)
    elif padding == "zeros":
        # Every corner of a sample beyond this reads 0 anyway; the clamp keeps an infinite flow's
        # corner an index (and its weights finite).
        x = x.clamp(-2, W + 1)
        y = y.clamp(-2, H + 1)
    else:
        raise ValueError(f"padding must be 'zeros' or 'border', got {padding!r}")
    x0 = torch.floor(x)
    y0 = torch.floor(y)
    wx1 = x - x0
    wy1 = y - y0
    flat = image.reshape(B, C, H * W)
    out = torch.zeros_like(image)
    for dy, wy in ((0, 1 - wy1), (1, wy1)):
        for dx, wx in ((0, 1 - wx1), (1, wx1)):
            xi = x0 + dx
            yi = y0 + dy
            inside = (xi >= 0) & (xi <= W - 1) & (yi >= 0) & (yi <= H - 1)
            idx = (yi.clamp(0, H - 1) * W + xi.clamp(0, W - 1)).long().reshape(B, 1, H * W)
            vals = torch.gather(flat, 2, idx.expand(B, C, H * W)).reshape(B, C, H, W)
            # where, not a product with inside: NaN * 0 is NaN (and the gradient would be too).
            vals = torch.where(inside.unsqueeze(1), vals, 0)
            out = out + vals * (wx * wy).unsqueeze(1)
    # s * s is NaN there, with a NaN derivative in both flow channels (as the op's backward).
    s = torch.where(nan, flow[:, 0] + flow[:, 1], 0).unsqueeze(1)
    return torch.where(nan.unsqueeze(1), s * s, out), valid


def ssim_ref(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """SSIM dissimilarity clamp((1 - SSIM) / 2, 0, 1) over 3x3 windows with reflection padding.

    SSIM = (2 mu_x mu_y + C1)(2 s_xy + C2) / ((mu_x^2 + mu_y^2 + C1)(s_x + s_y + C2)), C1 = 0.01^2,
    C2 = 0.03^2, means and (biased) variances over the 3x3 window (monodepth2's definition).
    """
    xp = F.pad(x, (1, 1, 1, 1), mode="reflect")
    yp = F.pad(y, (1, 1, 1, 1), mode="reflect")
    pool = lambda t: F.avg_pool2d(t, 3, 1)  # noqa: E731
    mu_x, mu_y = pool(xp), pool(yp)
    s_x = pool(xp * xp) - mu_x**2
    s_y = pool(yp * yp) - mu_y**2
    s_xy = pool(xp * yp) - mu_x * mu_y
    n = (2 * mu_x * mu_y + SSIM_C1) * (2 * s_xy + SSIM_C2)
    d = (mu_x**2 + mu_y**2 + SSIM_C1) * (s_x + s_y + SSIM_C2)
    return torch.clamp((1 - n / d) / 2, 0, 1)


def photometric_error_ref(target: torch.Tensor, warped: torch.Tensor, alpha: float = 0.85) -> torch.Tensor:
    """alpha * mean_c ssim(target, warped) + (1 - alpha) * mean_c |target - warped|, (B, 1, H, W)."""
    l1 = (target - warped).abs().mean(1, keepdim=True)
    return alpha * ssim_ref(target, warped).mean(1, keepdim=True) + (1 - alpha) * l1


def berhu_ref(
    pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None, threshold: float = 0.2
) -> torch.Tensor:
    """Reverse Huber loss, mean over the masked elements.

    d = |pred - target|; c = threshold * max(d) (no gradient through c);
    loss = mean(d if d <= c else (d^2 + c^2) / (2c)); zero when c = 0 or nothing is masked.
    ``mask`` (B, 1 or C, H, W) selects elements where it is > 0.5, broadcast over channels.
    """
    d = (pred - target).abs()
    if mask is None:
        sel = torch.ones_like(d, dtype=torch.bool)
    else:
        sel = (mask > 0.5).expand_as(d)
    # Written without host syncs (no int(n) == 0 / float(c) == 0 branches), so that it can be
    # captured in a CUDA graph: nothing masked gives 0 / 1, and c = 0 (every masked d is 0) takes
    # the d branch everywhere it counts; c_safe keeps the unused branch (and its gradient) finite.
    n = sel.sum()
    c = (threshold * d.masked_fill(~sel, 0).max()).detach()
    c_safe = torch.where(c == 0, torch.ones_like(c), c)  # (a NaN c stays NaN, as before)
    l2 = (d * d + c * c) / (2 * c_safe)
    per = torch.where(d <= c, d, l2)
    loss = per.masked_fill(~sel, 0).sum() / n.clamp_min(1)
    return torch.where(c == 0, torch.zeros_like(loss), loss)  # c = 0 (threshold 0 too): 0, no gradient


def backproject_ref(depth: torch.Tensor, K_inv: torch.Tensor) -> torch.Tensor:
    """X(p) = depth(p) * K_inv [x, y, 1]^T; depth (B, 1, H, W), K_inv (B, 3, 3) -> (B, 3, H, W)."""
    B, _, H, W = depth.shape
    x, y = pixel_grid(H, W, depth)
    homog = torch.stack([x, y, torch.ones_like(x)], 0).reshape(1, 3, H * W)
    rays = K_inv @ homog  # (B, 3, HW)
    return rays.reshape(B, 3, H, W) * depth


def rigid_flow_ref(
    depth: torch.Tensor, K: torch.Tensor, T_src_tgt: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rigid flow of the target pixels into the source view.

    X = backproject(depth, K^-1); X_s = R X + t; p_s = K X_s / max(z_s, 1e-3); flow = p_s - p;
    valid = z_s > 1e-3. Returns flow (B, 2, H, W) and valid (B, 1, H, W).
    """
    B, _, H, W = depth.shape
    # torch.linalg.inv refuses a singular K (LinAlgError) by reading its result on the host, which a
    # CUDA-graph capture or a compiled graph cannot do: there, inv_ex (no check).
    tracing = torch.compiler.is_compiling() or (K.is_cuda and torch.cuda.is_current_stream_capturing())
    K_inv = torch.linalg.inv_ex(K).inverse if tracing else torch.linalg.inv(K)
    X = backproject_ref(depth, K_inv).reshape(B, 3, H * W)
    R = T_src_tgt[:, :3, :3]
    t = T_src_tgt[:, :3, 3:]
    Xs = R @ X + t
    z = Xs[:, 2:3]
    valid = (z > MIN_DEPTH_Z).to(depth.dtype)
    ps = (K[:, :2] @ Xs) / torch.clamp(z, min=MIN_DEPTH_Z)
    x, y = pixel_grid(H, W, depth)
    grid = torch.stack([x, y], 0).reshape(1, 2, H * W)
    return (ps - grid).reshape(B, 2, H, W), valid.reshape(B, 1, H, W)


def cspn_weights_ref(affinity: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalised neighbour weights w (B, 8, H, W) and centre weight (B, 1, H, W)."""
    norm = torch.clamp(affinity.abs().sum(1, keepdim=True), min=CSPN_EPS)
    w = affinity / norm
    return w, 1 - w.sum(1, keepdim=True)


def cspn_propagate_ref(
    flow0: torch.Tensor,
    affinity: torch.Tensor,
    seeds: torch.Tensor,
    seed_mask: torch.Tensor,
    steps: int = 16,
) -> torch.Tensor:
    """CSPN propagation (3x3, replicate padding) with the seeds re-imposed before every step.

    w_n = a_n / max(sum_m |a_m|, 1e-8), w_c = 1 - sum_n w_n;
    F'(y, x) = w_c F(y, x) + sum_n w_n F(y + dy_n, x + dx_n); F <- (1 - m) F + m seeds before each
    step and on the output.
    """
    B, C, H, W = flow0.shape
    w, wc = cspn_weights_ref(affinity)
    m = seed_mask
    f = flow0
    for _ in range(steps):
        f = (1 - m) * f + m * seeds
        fp = F.pad(f, (1, 1, 1, 1), mode="replicate")
        nxt = wc * f
        for n, (dy, dx) in enumerate(CSPN_OFFSETS):
            nxt = nxt + w[:, n : n + 1] * fp[:, :, 1 + dy : 1 + dy + H, 1 + dx : 1 + dx + W]
        f = nxt
    return (1 - m) * f + m * seeds


def edge_aware_smoothness_ref(field: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """mean |dx F| exp(-mean_c |dx I|) + mean |dy F| exp(-mean_c |dy I|), forward differences."""
    dfx = (field[..., :, 1:] - field[..., :, :-1]).abs()
    dfy = (field[..., 1:, :] - field[..., :-1, :]).abs()
    dix = (image[..., :, 1:] - image[..., :, :-1]).abs().mean(1, keepdim=True)
    diy = (image[..., 1:, :] - image[..., :-1, :]).abs().mean(1, keepdim=True)
    zero = field.sum() * 0
    sx = (dfx * torch.exp(-dix)).mean() if field.shape[-1] > 1 else zero
    sy = (dfy * torch.exp(-diy)).mean() if field.shape[-2] > 1 else zero
    return sx + sy


def depth_normals_ref(depth: torch.Tensor, K_inv: torch.Tensor) -> torch.Tensor:
    """Unit surface normals (B, 3, H, W) of the backprojected points, facing the camera.

    Tangents are forward differences of X along x and y (the last column / row reuses the
    difference before it); n = (t_y x t_x) / max(|t_y x t_x|, 1e-12), so a fronto-parallel plane
    gives (0, 0, -1). Needs H, W >= 2.
    """
    X = backproject_ref(depth, K_inv)
    tx = X[..., :, 1:] - X[..., :, :-1]
    tx = torch.cat([tx, tx[..., :, -1:]], -1)
    ty = X[..., 1:, :] - X[..., :-1, :]
    ty = torch.cat([ty, ty[..., -1:, :]], -2)
    n = torch.cross(ty, tx, dim=1)
    return n / torch.clamp(n.norm(dim=1, keepdim=True), min=NORMAL_EPS)
