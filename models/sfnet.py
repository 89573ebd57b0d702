"""SF-Net: sparse-to-dense optical flow by an encoder-decoder and CSPN propagation (paper section 3.2)."""
from __future__ import annotations

import torch
import torch.nn.functional as F
import torch.nn as nn

import kernels

from .layers import ConvAct, check_image, upsample_to, xy_constant

__all__ = ["SFNet"]

# Channel multipliers of the encoder levels (full resolution, then strides 2, 4, 8, 16, 32).
_WIDTHS = (1, 2, 4, 8, 8, 8)
# Init scale of the flow head, so the initial coarse flow is ~1e-3 of max_flow (near zero)
# while every layer still receives a gradient through it.
_FLOW_INIT_SCALE = 0.01
_AFFINITY_CHANNELS = 8


def homography_flow(seeds: torch.Tensor, seed_mask: torch.Tensor, iters: int = 5, huber_px: float = 1.0) -> torch.Tensor:
    """The flow (B, 2, H, W) of the homography that best fits the seeds, zeros where fewer than 8.

    A weighted DLT in coordinates centred on the image and scaled by half its larger side (float64),
    refitted ``iters`` times with Huber weights on the transfer error (``huber_px``; none beyond four
    times it, but never fewer than 8 points weighted). A homography is
    what a rotation or one plane makes exactly, so it extends the seeds' flow to the image borders
    where a smooth interpolation of them would flatten it; the parallax it leaves is small.
    """
    B, _, H, W = seeds.shape
    dt = torch.float64
    m = (seed_mask[:, 0] > 0.5).reshape(B, -1).to(dt)
    c, sc = torch.tensor([(W - 1) / 2, (H - 1) / 2], dtype=dt, device=seeds.device), max(H, W) / 2
    ys, xs = torch.meshgrid(torch.arange(H, dtype=dt, device=seeds.device), torch.arange(W, dtype=dt, device=seeds.device), indexing="ij")
    p = (torch.stack([xs.reshape(-1), ys.reshape(-1)], -1) - c) / sc  # (N, 2)
    q = p + torch.where(m[..., None] > 0, seeds.to(dt).reshape(B, 2, -1).transpose(1, 2), torch.zeros((), dtype=dt, device=seeds.device)) / sc
    one = torch.ones_like(p[:, :1])
    ph = torch.cat([p, one], -1).expand(B, -1, -1)  # (B, N, 3)
    rows_u = torch.cat([ph, torch.zeros_like(ph), -q[..., :1] * ph], -1)  # (B, N, 9)
    rows_v = torch.cat([torch.zeros_like(ph), ph, -q[..., 1:] * ph], -1)
    w = m
    for _ in range(max(iters, 1)):
        A = torch.einsum("bn,bni,bnj->bij", w, rows_u, rows_u) + torch.einsum("bn,bni,bnj->bij", w, rows_v, rows_v)
        Hm = torch.linalg.eigh(A).eigenvectors[..., 0].reshape(B, 3, 3)
        P = ph @ Hm.transpose(1, 2)
        proj = P[..., :2] / torch.where(P[..., 2:].abs() > 1e-9, P[..., 2:], torch.full_like(P[..., 2:], 1e-9))
        err = (proj - q).norm(dim=-1) * sc
        hub = m * torch.where(err <= huber_px, torch.ones_like(err), huber_px / err.clamp_min(1e-12))
        cut = hub * (err <= 4 * huber_px)
        w = torch.where(((cut > 0).sum(1, keepdim=True) >= 8), cut, hub)
    flow = ((proj - p) * sc).transpose(1, 2).reshape(B, 2, H, W)
    enough = (m.sum(1) >= 8) & torch.isfinite(flow).flatten(1).all(1)
    return torch.where(enough[:, None, None, None], flow, torch.zeros((), dtype=dt, device=seeds.device)).to(seeds.dtype)


def densify_seeds(seeds: torch.Tensor, seed_mask: torch.Tensor, levels: int = 7) -> torch.Tensor:
    """Dense flow (B, 2, H, W) from sparse seeds by normalised convolution on an image pyramid.

    Level l averages the seeds in cells of 2^l x 2^l pixels (sum of seeds / number of seeds). From
    the coarsest level down, each level's cell mean is blended with the upsampled coarser fill by
    its seed count n as n / (n + 1), so dense seeds are kept and empty regions take the smooth
    interpolation from further away. No seeds at all gives zeros. No parameters; differentiable
    (but the seeds carry no gradient in training).
    """
    num, den = seeds * seed_mask, seed_mask
    nums, dens = [num], [den]
    for _ in range(levels):
        nums.append(F.avg_pool2d(nums[-1], 2, ceil_mode=True))
        dens.append(F.avg_pool2d(dens[-1], 2, ceil_mode=True))
    fill = torch.zeros_like(nums[-1])
    for lvl in reversed(range(levels + 1)):
        if lvl < levels:
            fill = F.interpolate(fill, size=nums[lvl].shape[-2:], mode="bilinear", align_corners=False)
        count = dens[lvl] * 4**lvl  # seeds per cell (the pooled mask is a fraction of the cell)
        mean = nums[lvl] / dens[lvl].clamp(min=1e-12)
        w = count / (count + 1)
        fill = w * mean + (1 - w) * fill
    return fill


def seed_prior(seeds: torch.Tensor, seed_mask: torch.Tensor, fill_base: str = "none") -> torch.Tensor:
    """SF-Net's prior flow (B, 2, H, W) from the seeds: their fill (``fill_base`` "none"), or the seeds'
    homography flow plus the fill of what it leaves (``"homography"``)."""
    if fill_base == "homography":
        base = homography_flow(seeds, seed_mask)
        return base + densify_seeds(seeds - base, seed_mask)
    return densify_seeds(seeds, seed_mask)


class SFNet(nn.Module):
    """U-Net predicting the target-to-source flow from an RGB pair and sparse seed matches.

    Input: the stacked pair (6 ch, [0, 1] RGB, shifted by 0.45 and scaled by 1/0.225), and with
    propagation the seed flow normalised by the image size, (sx / W, sy / H), times its mask (2 ch) and the
    mask (1 ch). Encoder: a full-resolution stem, then five levels of (stride-2 conv, conv), down to 1/32;
    decoder: conv, upsample to the skip's size (so any H, W works), concat the skip, conv; LeakyReLU(0.1).
    Head: 2 flow channels, coarse = max_flow * (W, H) * tanh(raw), and 8 CSPN affinity channels. The
    refined flow is ``cspn_propagate(coarse, affinity, seeds, seed_mask, cspn_steps)``, which equals the
    seeds where seed_mask = 1.

    With ``propagation=False`` (the paper's "without propagation" ablation) the input is the RGB pair
    only, the head has 2 channels and flow = coarse.

    Args:
        base_channels: width of the full-resolution level; deeper levels use base * (2, 4, 8, 8, 8).
        propagation: seeds as input, affinity output and CSPN refinement.
        cspn_steps: CSPN iterations (the paper: 16).
        max_flow: largest coarse flow as a fraction of the image width (x) and height (y).
        seed_fill: the coarse flow is a residual on a dense fill of the seeds (off = the paper's head).
        fill_base: "none" (the fill interpolates the seeds) or "homography" (it interpolates what the
            seeds' homography flow leaves, on top of that flow; :func:`homography_flow`).
        ops: kernel backend of the propagation, "warp" or "torch" (see ``kernels.ops``).
    """

    def __init__(
        self,
        base_channels: int = 32,
        propagation: bool = True,
        cspn_steps: int = 16,
        max_flow: float = 0.5,
        ops: str = "warp",
        seed_fill: bool = True,
        fill_base: str = "none",
    ):
        super().__init__()
        if ops not in ("warp", "torch"):
            raise ValueError(f"ops must be 'warp' or 'torch', got {ops!r}")
        if base_channels < 1 or cspn_steps < 0 or not max_flow > 0:
            raise ValueError(
                f"need base_channels >= 1, cspn_steps >= 0, max_flow > 0; got {base_channels}, {cspn_steps}, {max_flow}"
            )
        self.propagation = bool(propagation)
        self.seed_fill = bool(seed_fill) and self.propagation
        if fill_base not in ("none", "homography"):
            raise ValueError(f"fill_base must be 'none' or 'homography'; got {fill_base!r}")
        self.fill_base = fill_base
        self.cspn_steps = int(cspn_steps)
        self.max_flow = float(max_flow)
        self.ops = ops
        w = [base_channels * m for m in _WIDTHS]
        cin = 6 + (3 if self.propagation else 0)
        self.encoder = nn.ModuleList(
            [nn.Sequential(ConvAct(cin, w[0], act="lrelu"), ConvAct(w[0], w[0], act="lrelu"))]
            + [
                nn.Sequential(ConvAct(w[i - 1], w[i], stride=2, act="lrelu"), ConvAct(w[i], w[i], act="lrelu"))
                for i in range(1, len(w))
            ]
        )
        self.up = nn.ModuleList([ConvAct(w[i + 1], w[i], act="lrelu") for i in range(len(w) - 1)])
        self.fuse = nn.ModuleList([ConvAct(2 * w[i], w[i], act="lrelu") for i in range(len(w) - 1)])
        self.head = nn.Conv2d(w[0], 2 + (_AFFINITY_CHANNELS if self.propagation else 0), 3, padding=1)
        with torch.no_grad():
            self.head.weight[:2] *= _FLOW_INIT_SCALE
            self.head.bias[:2].zero_()

    def forward(
        self,
        image_tgt: torch.Tensor,
        image_src: torch.Tensor,
        seeds: torch.Tensor | None = None,
        seed_mask: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor | None]:
        """Flow from the target to the source image.

        Args:
            image_tgt, image_src: (B, 3, H, W) RGB in [0, 1].
            seeds: (B, 2, H, W) sparse flow_tgt_src in pixels (any finite value where seed_mask = 0).
            seed_mask: (B, 1, H, W), 1 at seed pixels, else 0. Both required with propagation, ignored
                without it.

        Returns:
            dict with ``flow`` (B, 2, H, W) flow_tgt_src in pixels (x, y): target pixel p matches source
            pixel p + flow(p); ``coarse`` (B, 2, H, W) the flow before propagation; ``affinity``
            (B, 8, H, W) raw CSPN affinities, or None without propagation.
        """
        check_image("image_tgt", image_tgt, 3)
        check_image("image_src", image_src, 3, like=image_tgt)
        B, _, H, W = image_tgt.shape
        size = xy_constant(W, H, image_tgt)
        x = (torch.cat([image_tgt, image_src], 1) - 0.45) / 0.225
        if self.propagation:
            if seeds is None or seed_mask is None:
                raise ValueError("SFNet(propagation=True) needs seeds (B, 2, H, W) and seed_mask (B, 1, H, W)")
            check_image("seeds", seeds, 2, like=image_tgt)
            check_image("seed_mask", seed_mask, 1, like=image_tgt)
            x = torch.cat([x, seeds * seed_mask / size, seed_mask], 1)
        feats = []
        for level in self.encoder:
            x = level(x)
            feats.append(x)
        for i in reversed(range(len(self.up))):
            x = upsample_to(self.up[i](x), feats[i].shape[-2:])
            x = self.fuse[i](torch.cat([x, feats[i]], 1))
        out = self.head(x)
        coarse = torch.tanh(out[:, :2]) * (self.max_flow * size)
        if self.seed_fill:
            # The net predicts a residual on a dense interpolation of the seeds: photometric
            # gradients vanish on textureless walls, so without a prior there the coarse flow
            # stays at its initial zero and 16 CSPN steps spread the seeds only 16 pixels.
            coarse = coarse + seed_prior(seeds, seed_mask, self.fill_base)
        if not self.propagation:
            return {"flow": coarse, "coarse": coarse, "affinity": None}
        affinity = out[:, 2:]
        cspn = kernels.ops(self.ops).cspn_propagate
        flow = cspn(coarse, affinity, seeds, seed_mask, steps=self.cspn_steps)
        return {"flow": flow, "coarse": coarse, "affinity": affinity}
