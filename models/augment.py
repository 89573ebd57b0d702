"""Training-time augmentation of a stage-3 batch (beyond the paper; monodepth2 uses the same two).

* :func:`color_jitter`: brightness, contrast, saturation and hue of the image DepthNet sees (the
  losses keep comparing the original frames), so the net cannot key the depth on a room's colours.
* :func:`flip_batch`: a left-right mirror of whole samples: every image, the teacher flows (x
  negated), the intrinsics (cx -> W - 1 - cx) and the poses (T -> M T M, M = diag(-1, 1, 1, 1)),
  i.e. the same scene seen in a mirror, so every loss term is unchanged in kind.

Random draws come from the global torch generator on the CPU (a run's checkpoint saves its state,
so a resumed run draws the same numbers) and are then moved to the batch's device.
"""
from __future__ import annotations

import torch

__all__ = ["color_jitter", "flip_batch"]

# RGB -> YIQ (NTSC); a hue shift is a rotation of the (I, Q) plane.
_YIQ = ((0.299, 0.587, 0.114), (0.596, -0.274, -0.322), (0.211, -0.523, 0.312))


def color_jitter(image: torch.Tensor, strength: float) -> torch.Tensor:
    """Per image: brightness and contrast factors in [1 - s, 1 + s], saturation in [1 - s, 1 + s],
    hue rotated by up to s / 2 of a half turn (monodepth2's 0.2 / 0.2 / 0.2 / 0.1 at s = 0.2);
    clamped to [0, 1].

    Args:
        image: (B, 3, H, W) RGB in [0, 1].
        strength: s in [0, 1); 0 returns ``image`` itself.
    """
    if strength <= 0:
        return image
    B = image.shape[0]
    u = (2 * torch.rand(B, 4) - 1).to(image.device, image.dtype)  # (brightness, contrast, saturation, hue)
    f = (1 + strength * u[:, :3]).view(B, 3, 1, 1)
    x = image * f[:, 0:1]
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    x = (x - mean) * f[:, 1:2] + mean
    yiq = torch.tensor(_YIQ, dtype=image.dtype, device=image.device)
    y = torch.einsum("ij,bjhw->bihw", yiq, x)
    a = u[:, 3] * strength * 0.5 * torch.pi
    c, s = torch.cos(a).view(B, 1, 1), torch.sin(a).view(B, 1, 1)
    i, q = y[:, 1], y[:, 2]
    sat = f[:, 2]
    y = torch.stack([y[:, 0], sat * (c * i - s * q), sat * (s * i + c * q)], 1)
    return torch.einsum("ij,bjhw->bihw", torch.linalg.inv(yiq), y).clamp(0, 1)


def _where(m: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.where(m.view(-1, *([1] * (a.ndim - 1))), a, b)


def flip_batch(batch: dict, flows: list[torch.Tensor] | None, valid: list[torch.Tensor] | None,
               p: float = 0.5) -> tuple[dict, list | None, list | None]:
    """Mirror each sample left-right with probability ``p`` (see the module docstring).

    Args:
        batch: a stage-3 batch (``image_tgt`` (B, 3, H, W), ``images_src`` (B, S, 3, H, W), ``K``
            (B, 3, 3), and where present ``depth_tgt``, ``T_src_tgt`` (B, S, 4, 4)).
        flows, valid: per source, the teacher's flow_tgt_src (B, 2, H, W) and its mask, or None.

    Returns:
        The batch (a new dict without the seeds, which are spent once the teacher has run, and with
        ``flipped``, (B,) bool, the samples mirrored), flows and valid, mirrored where drawn.
    """
    tgt = batch["image_tgt"]
    B, W = tgt.shape[0], tgt.shape[-1]
    drawn = torch.rand(B) < p  # on the host: ``flipped`` below is read there without a device sync
    m = drawn.to(tgt.device)
    out = {k: v for k, v in batch.items() if k not in ("seeds", "seed_mask")}
    for k in ("image_tgt", "images_src", "depth_tgt", "depths_src", "seed_mask"):
        if k in batch:
            out[k] = _where(m, batch[k].flip(-1), batch[k])
    K = batch["K"].clone()
    K[:, 0, 2] = torch.where(m, (W - 1) - K[:, 0, 2], K[:, 0, 2])
    K[:, 0, 1] = torch.where(m, -K[:, 0, 1], K[:, 0, 1])
    out["K"] = K
    out["flipped"] = drawn  # (B,) bool on the host: which samples are mirrored (training.caches.FlowPoseCache)
    if "T_src_tgt" in batch:
        M = torch.ones(4, dtype=K.dtype, device=K.device)
        M[0] = -1
        T = batch["T_src_tgt"]
        mirrored = M.view(1, 1, 4, 1) * T * M.view(1, 1, 1, 4)
        out["T_src_tgt"] = _where(m, mirrored, T)
    if flows is not None:
        sign = torch.ones(2, dtype=flows[0].dtype, device=flows[0].device)
        sign[0] = -1
        flows = [_where(m, f.flip(-1) * sign.view(1, 2, 1, 1), f) for f in flows]
    if valid is not None:
        valid = [_where(m, v.flip(-1), v) for v in valid]
    return out, flows, valid
