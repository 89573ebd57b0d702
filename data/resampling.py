"""Resizing a frame for training: images, depth and the intrinsics that go with them.

A pixel's centre is at integer coordinates, so a resize from W0 to W1 maps x -> (x + 0.5) W1 / W0 - 0.5
(the half-pixel rule of ``cv2.resize`` and ``F.interpolate(align_corners=False)``). Images are
resized with area averaging when shrinking and bilinearly otherwise; depth only with nearest
neighbour, so no value is ever interpolated across an invalid pixel.
"""
from __future__ import annotations

from typing import Sequence as Seq

import cv2
import numpy as np
import torch


def scale_intrinsics(K, from_hw: Seq[int], to_hw: Seq[int]):
    """Intrinsics (or a 3xN projection matrix) for an image resized from ``from_hw`` to ``to_hw``.

    With pixel centres at integer coordinates a resize maps x -> x' = (x + 0.5) s - 0.5, s = W1 / W0
    (and likewise y with s = H1 / H0), so fx' = s fx, cx' = (cx + 0.5) s - 0.5. As a matrix,
    K' = A K with A = [[sx, 0, sx/2 - 1/2], [0, sy, sy/2 - 1/2], [0, 0, 1]]; this also scales a 3x4
    projection matrix P.

    Args:
        K: (..., 3, N) numpy array or torch tensor.
        from_hw: (H0, W0) of the image K belongs to.
        to_hw: (H1, W1) of the resized image.

    Returns:
        The scaled matrix, same type and shape (numpy integer input becomes float64).
    """
    sy = to_hw[0] / from_hw[0]
    sx = to_hw[1] / from_hw[1]
    out = K.clone() if isinstance(K, torch.Tensor) else np.array(K, dtype=np.result_type(K, np.float64))
    out[..., 0, :] = sx * K[..., 0, :] + (0.5 * sx - 0.5) * K[..., 2, :]
    out[..., 1, :] = sy * K[..., 1, :] + (0.5 * sy - 0.5) * K[..., 2, :]
    return out


def resize_image(img: np.ndarray, hw: Seq[int]) -> np.ndarray:
    """(H0, W0, C) float32 -> (H, W, C): area averaging when shrinking both sides, else bilinear."""
    H, W = hw
    if img.shape[:2] == (H, W):
        return img
    shrink = H <= img.shape[0] and W <= img.shape[1]
    out = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    return out.reshape(H, W, *img.shape[2:])


def resize_depth_nearest(depth: np.ndarray, hw: Seq[int]) -> np.ndarray:
    """(H0, W0) -> (H, W) by nearest neighbour under the pixel-centre convention.

    Output pixel y takes source row floor((y + 0.5) H0 / H) (the source pixel containing its centre);
    never blends values, so invalid zeros stay zeros and edges do not get phantom depths.
    """
    H, W = hw
    H0, W0 = depth.shape
    rows = np.minimum(((np.arange(H) + 0.5) * (H0 / H)).astype(np.int64), H0 - 1)
    cols = np.minimum(((np.arange(W) + 0.5) * (W0 / W)).astype(np.int64), W0 - 1)
    return depth[rows[:, None], cols[None, :]]
