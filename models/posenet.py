"""PoseNet: 6-DoF relative pose from an RGB pair (R-PoseNet) or from SF-Net's flow (F-PoseNet), section 3.3."""
from __future__ import annotations

import math
from typing import Sequence

import torch
import torch.nn as nn

from .layers import ConvAct, check_image, pixel_coords, xy_constant
from .transforms import pose_vec_to_mat

__all__ = ["PoseNet"]

# SfMLearner's pose encoder: seven stride-2 convs, widths base * these, kernel sizes below.
_WIDTHS = (1, 2, 4, 8, 16, 16, 16)
_KERNELS = (7, 5, 3, 3, 3, 3, 3)
_INPUTS = ("rgb", "flow")


def _stack(name: str, x, channels: int, n: int, like: torch.Tensor | None) -> torch.Tensor:
    """A (B, channels * n, H, W) tensor from one such tensor or a sequence of n (B, channels, H, W)."""
    if isinstance(x, (list, tuple)):
        if len(x) != n:
            raise ValueError(f"{name} must hold num_sources = {n} tensors, got {len(x)}")
        for j, t in enumerate(x):
            check_image(f"{name}[{j}]", t, channels, like=like if like is not None else x[0])
        return torch.cat(list(x), 1)
    check_image(name, x, channels * n, like=like)
    return x


class PoseNet(nn.Module):
    """Relative camera pose ``T_src_tgt`` of each source view with respect to the target view.

    ``input="rgb"`` (R-PoseNet): the target and source images stacked, 3 (1 + N) channels, [0, 1] RGB
    shifted by 0.45 and scaled by 1/0.225. ``input="flow"`` (F-PoseNet): each flow_tgt_src in the units
    of normalised coordinates, (2 fx / (W - 1), 2 fy / (H - 1)), times ``flow_scale``, plus the
    normalised pixel coordinates (x, y) in [-1, 1] (2 channels), 2 N + 2 channels: the coordinates
    tell the net where each flow vector is, which a translation- and rotation-induced flow field
    depends on.
    Encoder: seven stride-2 convs + ReLU (widths base * (1, 2, 4, 8, 16, 16, 16)), a 1x1 conv to 6 N
    channels, a global average; the 6-vector (axis-angle, translation) is scaled by ``pose_scale``
    (monodepth2's 0.01), so the initial pose is near the identity.

    Args:
        input: "rgb" or "flow".
        num_sources: N, the source views given at once (one pose each).
        base_channels: width of the first conv (16: SfMLearner's 16, 32, ..., 256).
        pose_scale: output multiplier.
        flow_scale: F-PoseNet's multiplier of the normalised-coordinate flow. Flows of a few pixels
            are 0.01-0.1 in those units, 10-100x smaller than the coordinate channels beside them,
            so with 1 the first convolution barely sees them and the pose is learned slowly
            (RESULTS.md section 0b: with 50 the translation direction is learned about twice as
            fast from the true flow). A finite number > 0.
    """

    def __init__(
        self,
        input: str = "rgb",
        num_sources: int = 1,
        base_channels: int = 16,
        pose_scale: float = 0.01,
        flow_scale: float = 50.0,
    ):
        super().__init__()
        if input not in _INPUTS:
            raise ValueError(f"input must be one of {_INPUTS}, got {input!r}")
        for name, v in (("flow_scale", flow_scale), ("pose_scale", pose_scale)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        if num_sources < 1 or base_channels < 1:
            raise ValueError(f"need num_sources >= 1 and base_channels >= 1, got {num_sources}, {base_channels}")
        self.input = input
        self.num_sources = int(num_sources)
        self.pose_scale = float(pose_scale)
        self.flow_scale = float(flow_scale)
        cin = 3 * (1 + num_sources) if input == "rgb" else 2 * num_sources + 2
        layers = []
        for m, k in zip(_WIDTHS, _KERNELS):
            layers.append(ConvAct(cin, base_channels * m, k, stride=2, act="relu"))
            cin = base_channels * m
        self.encoder = nn.Sequential(*layers)
        self.head = nn.Conv2d(cin, 6 * num_sources, 1)

    def forward(
        self,
        image_tgt: torch.Tensor | None = None,
        image_src: torch.Tensor | Sequence[torch.Tensor] | None = None,
        flow: torch.Tensor | Sequence[torch.Tensor] | None = None,
    ) -> dict[str, torch.Tensor]:
        """Pose of the source view(s).

        Only the inputs of the net's ``input`` mode are read (images for "rgb", flow for "flow"); the
        others may be given and are ignored, so one call serves both variants.

        Args:
            image_tgt: (B, 3, H, W), needed with ``input="rgb"``.
            image_src: (B, 3, H, W), N of them in a sequence or one (B, 3 N, H, W), needed with "rgb".
            flow: flow_tgt_src in pixels, (B, 2, H, W) per source, same forms, needed with "flow".

        Returns:
            dict with ``T_src_tgt`` (B, 4, 4) and ``pose_vec`` (B, 6) = (axis-angle, translation) when
            num_sources = 1, else (B, N, 4, 4) and (B, N, 6).
        """
        if self.input == "rgb":
            if image_tgt is None or image_src is None:
                raise ValueError("PoseNet(input='rgb') needs image_tgt and image_src")
            check_image("image_tgt", image_tgt, 3)
            x = torch.cat([image_tgt, _stack("image_src", image_src, 3, self.num_sources, image_tgt)], 1)
            x = (x - 0.45) / 0.225
        else:
            if flow is None:
                raise ValueError("PoseNet(input='flow') needs flow (SF-Net's flow_tgt_src)")
            f = _stack("flow", flow, 2, self.num_sources, None)
            B, _, H, W = f.shape
            s = self.flow_scale
            unit = xy_constant(2.0 * s / max(W - 1, 1), 2.0 * s / max(H - 1, 1), f, self.num_sources)
            x = torch.cat([f * unit, pixel_coords(B, H, W, f)], 1)
        vec = self.pose_scale * self.head(self.encoder(x)).mean(dim=(2, 3))
        vec = vec.view(-1, self.num_sources, 6)
        T = pose_vec_to_mat(vec[..., :3], vec[..., 3:])
        if self.num_sources == 1:
            return {"T_src_tgt": T[:, 0], "pose_vec": vec[:, 0]}
        return {"T_src_tgt": T, "pose_vec": vec}
