"""Benchmark of kernels.ssim (ssim, photometric_error) against the plain-torch references."""
from __future__ import annotations

import torch


def make_inputs(B, C, H, W, dtype=torch.float32, device="cpu", noise=0.1, requires_grad=True, seed=0):
    """A target image in [0, 1] and a 'warped' image: the target plus ``noise`` (std), clipped to [0, 1]."""
    g = torch.Generator().manual_seed(seed)
    target = torch.rand(B, C, H, W, generator=g, dtype=dtype)
    warped = (target + noise * torch.randn(B, C, H, W, generator=g, dtype=dtype)).clamp(0, 1)
    return target.to(device).requires_grad_(requires_grad), warped.to(device).requires_grad_(requires_grad)
