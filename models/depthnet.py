"""DepthNet: a ResNet encoder (torchvision parameter names) and a monodepth2-like multi-scale decoder."""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn as nn

from .layers import ConvAct, check_image, load_state, pixel_coords, upsample_to

__all__ = ["BasicBlock", "ResNetEncoder", "DepthNet", "disp_to_depth"]

_BLOCKS = {18: (2, 2, 2, 2), 34: (3, 4, 6, 3)}
_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)
_NORMALIZE = ("mean", "mean_disp", "none")


def disp_to_depth(disp: torch.Tensor, min_depth: float, max_depth: float) -> torch.Tensor:
    """depth = 1 / (1/max + (1/min - 1/max) * disp), mapping disp in [0, 1] onto depth in [min, max]."""
    return 1.0 / (1.0 / max_depth + (1.0 / min_depth - 1.0 / max_depth) * disp)


_NORMS = ("batch", "group")


def norm_layer(kind: str, channels: int) -> nn.Module:
    """BatchNorm2d (``"batch"``, torchvision's) or GroupNorm with 8 channels a group (``"group"``: the
    statistics of each image alone, the same in training and evaluation)."""
    if kind == "batch":
        return nn.BatchNorm2d(channels)
    if kind == "group":
        return nn.GroupNorm(max(1, channels // 8), channels)
    raise ValueError(f"norm must be one of {_NORMS}, got {kind!r}")


class BasicBlock(nn.Module):
    """ResNet basic block with torchvision's attribute names (conv1, bn1, conv2, bn2, downsample)."""

    def __init__(self, cin: int, planes: int, stride: int = 1, norm: str = "batch"):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, planes, 3, stride, 1, bias=False)
        self.bn1 = norm_layer(norm, planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = norm_layer(norm, planes)
        self.downsample = None
        if stride != 1 or cin != planes:
            self.downsample = nn.Sequential(nn.Conv2d(cin, planes, 1, stride, bias=False), norm_layer(norm, planes))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + (x if self.downsample is None else self.downsample(x)))


class ResNetEncoder(nn.Module):
    """ResNet-18/34 without the classifier; its state_dict is torchvision's minus ``fc.*``.

    Returns five feature maps of strides 2, 4, 8, 16, 32 with ``width * (1, 1, 2, 4, 8)`` channels
    (the stem after ReLU, then layer1..layer4); spatial sizes are ceil-divided, so any H, W works.
    ``width=64`` is torchvision's ResNet (required to load its weights); smaller widths are for CPU runs.
    """

    def __init__(self, num_layers: int = 18, width: int = 64, norm: str = "batch"):
        super().__init__()
        if num_layers not in _BLOCKS:
            raise ValueError(f"num_layers must be one of {sorted(_BLOCKS)}, got {num_layers!r}")
        self.channels = [width, width, 2 * width, 4 * width, 8 * width]
        self.conv1 = nn.Conv2d(3, width, 7, 2, 3, bias=False)
        self.bn1 = norm_layer(norm, width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        cin = width
        for i, n in enumerate(_BLOCKS[num_layers]):
            planes = width * 2**i
            blocks = [BasicBlock(cin if j == 0 else planes, planes, 2 if (i > 0 and j == 0) else 1, norm)
                      for j in range(n)]
            setattr(self, f"layer{i + 1}", nn.Sequential(*blocks))
            cin = planes
        for m in self.modules():  # torchvision's initialisation
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        f0 = self.relu(self.bn1(self.conv1(x)))
        f1 = self.layer1(self.maxpool(f0))
        f2 = self.layer2(f1)
        f3 = self.layer3(f2)
        return [f0, f1, f2, f3, self.layer4(f3)]


class DepthNet(nn.Module):
    """Monocular depth: ResNet encoder, U-Net decoder, sigmoid disparity at several scales.

    Decoder stage i = 4..0 (monodepth2's layout): conv + ELU, nearest upsampling to the size of the
    stride-2^i encoder feature (the input size for i = 0), concat that skip, conv + ELU; at the scales
    in ``scales`` a 3x3 conv + sigmoid gives disp_i. Convs pad by replication (monodepth2 reflects, which
    fails on the 1x1 maps of small inputs; either avoids the dark borders of zero padding). Each disp_i is
    upsampled bilinearly to the input resolution (``upsample=True``, monodepth2's choice, so every scale
    is compared at full resolution), or left at its native size H / 2^i (``upsample=False``).
    depth = 1 / (1/max + (1/min - 1/max) disp) lies in [min_depth, max_depth]; then per image and scale,

    * ``normalize="mean_disp"`` (default): inverse depth divided by its mean, Wang et al. 2018's
      scale normalisation (depth = 1 / that): the mean parallax a translation makes is then set by
      the translation alone, the depth cannot shrink to 0, and a collapsed net predicts 1 everywhere;
    * ``"mean"``: depth / mean(depth) (mean depth 1). Here a few far pixels can carry the mean and
      leave every other pixel near, which inflates the parallax of a too-small early translation:
      training runs into that state (RESULTS.md section 0);
    * ``"none"``: depth in [min_depth, max_depth].

    ``center_logits`` (default; with a normalisation only): the disparity logits are centred per image and
    scale before the sigmoid. Under a normalisation their common offset sets no scale; what it still
    sets is where the sigmoid works, and at either end the depth map flattens and the gradient
    vanishes. Left free, training can run that offset into an end (every disparity > 0.99 or a
    few far pixels against near ones): the depth collapses and cannot come back (RESULTS.md
    section 0). Centred, the offset has no effect and gets no gradient.

    Args:
        num_layers: 18 or 34 (ResNet depth).
        min_depth, max_depth: range of the depth before normalisation.
        scales: output scales, each in 0..4 (disp_i has stride 2^i before upsampling).
        normalize: "mean_disp", "mean" or "none".
        pretrained_path: a torchvision-format ResNet state_dict file (``fc.*`` ignored) for the encoder.
        encoder_width: ResNet base width; 64 is torchvision's (needed for ``pretrained_path``).
        decoder_channels: decoder width at full resolution; stage i has decoder_channels * 2^i
            (16 is monodepth2's 16, 32, 64, 128, 256).
        upsample: return every scale at the input resolution (True) or at its own (False).
        center_logits: centre the disparity logits per image and scale (needs a normalisation).
        coords: give every decoder stage the normalised pixel coordinates (x, y) in [-1, 1] as two
            more input channels (CoordConv). A convolutional net otherwise has to infer where in the
            image it is from the padding; indoors the depth depends strongly on that (the floor is
            near at the bottom, the ceiling at the top): a fixed per-pixel template of the training
            depths beats the net without coordinates on held-out rooms (RESULTS.md).
        norm: the encoder's normalisation, "batch" (torchvision's; needed for ``pretrained_path``) or
            "group" (GroupNorm: per image, so evaluation sees the statistics training saw; with batch
            statistics a held-out room's colours meet the training rooms' running means).
        prior: (h, w) of a learned disparity-logit map added at every scale (upsampled
            bilinearly), the layout all images share; None for none.
    """

    def __init__(
        self,
        num_layers: int = 18,
        min_depth: float = 0.1,
        max_depth: float = 10.0,
        scales: Sequence[int] = (0, 1, 2, 3),
        normalize: str = "mean_disp",
        pretrained_path: str | None = None,
        encoder_width: int = 64,
        decoder_channels: int = 16,
        upsample: bool = True,
        center_logits: bool = True,
        coords: bool = False,
        prior: tuple[int, int] | None = None,
        norm: str = "batch",
    ):
        super().__init__()
        if not 0 < min_depth < max_depth:
            raise ValueError(f"need 0 < min_depth < max_depth, got {min_depth}, {max_depth}")
        self.scales = tuple(int(s) for s in scales)
        if not self.scales or any(s not in range(5) for s in self.scales) or len(set(self.scales)) != len(self.scales):
            raise ValueError(f"scales must be distinct ints in 0..4, got {scales!r}")
        if normalize not in _NORMALIZE:
            raise ValueError(f"normalize must be one of {_NORMALIZE}, got {normalize!r}")
        self.min_depth, self.max_depth = float(min_depth), float(max_depth)
        self.normalize = normalize
        self.upsample = bool(upsample)
        if center_logits and normalize == "none":
            raise ValueError("center_logits=True needs normalize='mean' or 'mean_disp' (centred logits "
                             "fix the depth's scale), got normalize='none'")
        self.center_logits = bool(center_logits)
        self.coords = bool(coords)
        # A learned per-position disparity logit (the layout every image shares), at a coarse grid
        # upsampled to each scale: the net then learns only each image's departure from it.
        self.prior = nn.Parameter(torch.zeros(1, 1, *prior)) if prior else None
        self.register_buffer("img_mean", torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("img_std", torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

        self.encoder = ResNetEncoder(num_layers, encoder_width, norm)
        enc = self.encoder.channels
        dec = [decoder_channels * 2**i for i in range(5)]
        self.upconv0 = nn.ModuleList(
            [ConvAct(enc[4] if i == 4 else dec[i + 1], dec[i], pad="replicate") for i in range(5)]
        )
        self.upconv1 = nn.ModuleList(
            [ConvAct(dec[i] + (enc[i - 1] if i > 0 else 0) + 2 * self.coords, dec[i], pad="replicate")
             for i in range(5)]
        )
        self.dispconv = nn.ModuleDict(
            {str(s): nn.Conv2d(dec[s], 1, 3, padding=1, padding_mode="replicate") for s in self.scales}
        )
        if pretrained_path is not None:
            if encoder_width != 64:
                raise ValueError(f"pretrained_path needs encoder_width=64 (torchvision's), got {encoder_width}")
            load_state(self.encoder, pretrained_path, ignore=("fc.",))

    def forward(self, image: torch.Tensor) -> dict[str, list[torch.Tensor]]:
        """Depth of an RGB image.

        Args:
            image: (B, 3, H, W) RGB in [0, 1] (ImageNet normalisation happens inside).

        Returns:
            dict with ``depth`` and ``disp``: lists in the order of ``scales``, each (B, 1, H, W) with
            ``upsample`` (else (B, 1, h_i, w_i), the stride-2^i size). ``disp`` is the sigmoid output,
            ``depth`` the normalised depth.
        """
        check_image("image", image, 3)
        H, W = image.shape[-2:]
        feats = self.encoder((image - self.img_mean) / self.img_std)
        x = feats[4]
        disps = {}
        for i in range(4, -1, -1):
            x = upsample_to(self.upconv0[i](x), feats[i - 1].shape[-2:] if i > 0 else (H, W))
            parts = [x, feats[i - 1]] if i > 0 else [x]
            if self.coords:
                parts.append(pixel_coords(x.shape[0], *x.shape[-2:], x))
            x = self.upconv1[i](torch.cat(parts, 1) if len(parts) > 1 else x)
            if str(i) in self.dispconv:
                logit = self.dispconv[str(i)](x)
                if self.prior is not None:
                    logit = logit + upsample_to(self.prior, logit.shape[-2:], mode="bilinear")
                if self.center_logits:  # per image: no common offset to run the sigmoid into an end
                    logit = logit - logit.mean(dim=(1, 2, 3), keepdim=True)
                disps[i] = torch.sigmoid(logit)
        out = {"depth": [], "disp": []}
        for s in self.scales:
            disp = upsample_to(disps[s], (H, W), mode="bilinear") if self.upsample else disps[s]
            out["disp"].append(disp)
            out["depth"].append(self._depth(disp))
        return out

    def _depth(self, disp: torch.Tensor) -> torch.Tensor:
        depth = disp_to_depth(disp, self.min_depth, self.max_depth)
        if self.normalize == "mean":
            return depth / depth.mean(dim=(1, 2, 3), keepdim=True)
        if self.normalize == "mean_disp":
            inv = 1.0 / depth
            return depth * inv.mean(dim=(1, 2, 3), keepdim=True)  # = 1 / (inv / mean(inv))
        return depth
