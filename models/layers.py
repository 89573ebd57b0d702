"""Building blocks shared by the networks, input checks, and checkpoint loading."""
from __future__ import annotations

import logging
import os
from typing import Mapping

import torch
import torch.nn as nn
import torch.nn.functional as F

logger = logging.getLogger(__name__)

__all__ = ["ConvAct", "upsample_to", "check_image", "pixel_coords", "load_state"]


class ConvAct(nn.Sequential):
    """Conv2d (k x k, 'same' padding for stride 1) followed by an activation.

    ``act``: "elu", "lrelu" (slope 0.1), "relu" or "none". ``pad``: a ``Conv2d`` padding_mode
    ("zeros", "replicate", "reflect"); decoders of dense outputs avoid "zeros", which darkens borders.
    """

    def __init__(self, cin: int, cout: int, k: int = 3, stride: int = 1, act: str = "elu", pad: str = "zeros"):
        acts = {"elu": nn.ELU, "lrelu": lambda: nn.LeakyReLU(0.1), "relu": nn.ReLU, "none": nn.Identity}
        if act not in acts:
            raise ValueError(f"act must be one of {sorted(acts)}, got {act!r}")
        super().__init__(nn.Conv2d(cin, cout, k, stride, k // 2, padding_mode=pad), acts[act]())


def upsample_to(x: torch.Tensor, size: tuple[int, int], mode: str = "nearest") -> torch.Tensor:
    """Resize (B, C, h, w) to (B, C, *size); works for any size, so inputs need not be divisible by 2^k."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    if mode == "nearest":
        return F.interpolate(x, size=size, mode="nearest")
    return F.interpolate(x, size=size, mode=mode, align_corners=False)


def _describe(t) -> str:
    if not isinstance(t, torch.Tensor):
        return f"a {type(t).__name__}"
    return f"shape {tuple(t.shape)}, dtype {t.dtype}, device {t.device}"


def check_image(name: str, t, channels: int, like: torch.Tensor | None = None) -> None:
    """Raise a clear error unless ``t`` is a float (B, channels, H, W) tensor (matching ``like``'s B, H, W)."""
    ok = isinstance(t, torch.Tensor) and t.is_floating_point() and t.ndim == 4 and t.shape[1] == channels
    if ok and like is not None:
        ok = (t.shape[0], *t.shape[2:]) == (like.shape[0], *like.shape[2:]) and t.device == like.device
    if not ok:
        want = f"a float tensor (B, {channels}, H, W)"
        if like is not None:
            want += f" with B, H, W = {like.shape[0]}, {like.shape[2]}, {like.shape[3]} on {like.device}"
        raise ValueError(f"{name} must be {want}, got {_describe(t)}")


def xy_constant(x: float, y: float, like: torch.Tensor, repeat: int = 1) -> torch.Tensor:
    """(1, 2 * repeat, 1, 1) tensor [x, y, x, y, ...] in ``like``'s dtype and device.

    Made by fill kernels, not copied from the host (``torch.tensor([...], device=...)`` is a
    host-to-device copy, which a CUDA-graph capture of a training step cannot contain).
    """
    xy = torch.cat([like.new_full((1,), float(x)), like.new_full((1,), float(y))])
    return xy.repeat(repeat).view(1, 2 * repeat, 1, 1)


def pixel_coords(B: int, H: int, W: int, like: torch.Tensor) -> torch.Tensor:
    """Pixel centres normalised to [-1, 1] (x = 2 col / (W - 1) - 1, y alike), (B, 2, H, W)."""
    y = torch.linspace(-1, 1, H, dtype=like.dtype, device=like.device) if H > 1 else like.new_zeros(1)
    x = torch.linspace(-1, 1, W, dtype=like.dtype, device=like.device) if W > 1 else like.new_zeros(1)
    gy, gx = torch.meshgrid(y, x, indexing="ij")
    return torch.stack([gx, gy], 0).expand(B, 2, H, W)


def _select(state, key: str | None, path: str):
    """Walk a dotted ``key`` ("models.depth") into a loaded checkpoint dict."""
    if key:
        for part in key.split("."):
            if not isinstance(state, Mapping) or part not in state:
                have = sorted(state) if isinstance(state, Mapping) else type(state).__name__
                raise KeyError(f"checkpoint {path}: no entry {part!r} on the way to {key!r}; it has {have}")
            state = state[part]
    if not isinstance(state, Mapping) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise TypeError(f"checkpoint {path} (key {key!r}) is not a state_dict of tensors; pass key= to pick one")
    return state


def load_state(
    module: nn.Module,
    source: str | os.PathLike | Mapping[str, torch.Tensor],
    key: str | None = None,
    strict: bool = True,
    ignore: tuple[str, ...] = (),
) -> tuple[list[str], list[str]]:
    """Load a state_dict into ``module`` from a file (``torch.load(weights_only=True)``) or a dict.

    Args:
        module: the network to fill.
        source: a checkpoint path, or a state_dict already in memory.
        key: dotted path of the state_dict inside the checkpoint dict, e.g. ``"models.depth"``;
            None when the file is the state_dict itself.
        strict: raise if any key is missing or unexpected (after ``ignore``).
        ignore: key prefixes of the checkpoint to drop, e.g. ``("fc.",)`` for a torchvision ResNet.

    Returns:
        (missing, unexpected) key lists. Both are logged. Shape mismatches always raise, naming the keys.
    """
    path = str(source) if isinstance(source, (str, os.PathLike)) else "<state_dict>"
    if isinstance(source, (str, os.PathLike)):
        if not os.path.isfile(source):
            raise FileNotFoundError(f"checkpoint {path} does not exist")
        source = torch.load(source, map_location="cpu", weights_only=True)
    state = {k: v for k, v in _select(source, key, path).items() if not k.startswith(tuple(ignore))}
    own = module.state_dict()
    bad = [f"{k}: checkpoint {tuple(v.shape)} vs model {tuple(own[k].shape)}"
           for k, v in state.items() if k in own and v.shape != own[k].shape]
    if bad:
        raise ValueError(f"checkpoint {path}: shape mismatch for {len(bad)} keys: " + "; ".join(bad))
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    if missing:
        logger.warning("checkpoint %s: %d missing keys: %s", path, len(missing), ", ".join(missing))
    if unexpected:
        logger.warning("checkpoint %s: %d unexpected keys: %s", path, len(unexpected), ", ".join(unexpected))
    if strict and (missing or unexpected):
        raise KeyError(
            f"checkpoint {path} does not match {type(module).__name__}: missing {missing}, unexpected {unexpected}"
        )
    module.load_state_dict(state, strict=False)
    logger.info("loaded %d tensors into %s from %s", len(state) - len(unexpected), type(module).__name__, path)
    return missing, unexpected
