"""Benchmark of kernels.warping.bilinear_warp against grid_sample and the plain-torch reference."""
from __future__ import annotations

import torch


def make_inputs(B, C, H, W, dtype=torch.float32, device="cpu", flow_scale=4.0, requires_grad=True, seed=0):
    """Random image in [0, 1] and flow of ``flow_scale`` pixels (std), as leaves requiring grad."""
    g = torch.Generator().manual_seed(seed)
    image = torch.rand(B, C, H, W, generator=g, dtype=dtype).to(device)
    flow = (flow_scale * torch.randn(B, 2, H, W, generator=g, dtype=dtype)).to(device)
    return image.requires_grad_(requires_grad), flow.requires_grad_(requires_grad)
