"""Pictures of flow and depth, and image grids saved as PNG (numpy + OpenCV, no matplotlib).

All functions return or take RGB ``uint8`` images (H, W, 3); :func:`to_rgb8` converts float
images in [0, 1] (H, W, 3), (3, H, W) or grey (H, W).
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

__all__ = ["to_rgb8", "flow_to_rgb", "depth_to_rgb", "image_grid", "save_grid"]


def to_rgb8(image) -> np.ndarray:
    """An image as RGB uint8 (H, W, 3).

    Accepts uint8 or float in [0, 1] (clipped), laid out (H, W, 3), (3, H, W), (H, W, 1), (1, H, W)
    or (H, W) (grey, repeated to three channels). Torch tensors are converted with ``.numpy()``.
    """
    a = np.asarray(image.detach().cpu().numpy() if hasattr(image, "detach") else image)
    if a.ndim == 3 and a.shape[0] in (1, 3) and a.shape[-1] not in (1, 3):
        a = np.moveaxis(a, 0, -1)
    if a.ndim == 3 and a.shape[-1] == 1:
        a = a[..., 0]
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=-1)
    if a.ndim != 3 or a.shape[-1] != 3:
        raise ValueError(f"image must be (H, W, 3), (3, H, W) or (H, W), got shape {a.shape}")
    if a.dtype == np.uint8:
        return np.ascontiguousarray(a)
    return np.ascontiguousarray((np.clip(np.nan_to_num(a.astype(np.float64)), 0, 1) * 255 + 0.5).astype(np.uint8))


def flow_to_rgb(flow, valid=None, max_magnitude: float | None = None) -> np.ndarray:
    """Colour-code a flow field: hue = direction, saturation = magnitude / max_magnitude.

    Zero flow is white; flow along +x (right) is red, +y (down) yellow-green, -x cyan, -y blue-violet
    (the HSV hue circle, angle = atan2(dy, dx)). Invalid pixels are black.

    Args:
        flow: (2, H, W) or (H, W, 2), channel 0 = x.
        valid: optional (H, W) or (1, H, W) mask; False / 0 pixels are drawn black.
        max_magnitude: the magnitude shown fully saturated; default the largest valid magnitude.

    Returns:
        RGB uint8 (H, W, 3).
    """
    f = np.asarray(flow.detach().cpu().numpy() if hasattr(flow, "detach") else flow, dtype=np.float64)
    if f.ndim == 3 and f.shape[0] != 2 and f.shape[-1] == 2:
        f = np.moveaxis(f, -1, 0)
    if f.ndim != 3 or f.shape[0] != 2:
        raise ValueError(f"flow must be (2, H, W) or (H, W, 2), got shape {f.shape}")
    H, W = f.shape[1:]
    ok = np.isfinite(f).all(0)
    if valid is not None:
        v = np.asarray(valid.detach().cpu().numpy() if hasattr(valid, "detach") else valid).reshape(H, W)
        ok &= v.astype(bool)
    f = np.where(ok, f, 0.0)
    mag = np.hypot(f[0], f[1])
    if max_magnitude is None:
        max_magnitude = float(mag[ok].max()) if ok.any() else 0.0
    sat = np.clip(mag / max_magnitude, 0, 1) if max_magnitude > 0 else np.zeros_like(mag)
    hue = (np.degrees(np.arctan2(f[1], f[0])) % 360.0) / 2.0  # OpenCV's 8-bit hue is 0..179
    hsv = np.stack([hue, sat * 255, np.full_like(hue, 255)], -1).round().astype(np.uint8)
    hsv[..., 0] %= 180
    rgb = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    rgb[~ok] = 0
    return rgb


def depth_to_rgb(depth, vmin: float | None = None, vmax: float | None = None, inverse: bool = True) -> np.ndarray:
    """Colour-map a depth map with OpenCV's TURBO map (near = red, far = blue); invalid is black.

    Args:
        depth: (H, W), (1, H, W) or (H, W, 1); values <= 0 or non-finite are invalid.
        vmin, vmax: the depth range mapped to the colour map; default the valid 2nd / 98th
            percentiles.
        inverse: map 1 / depth linearly (spreads the near range, like disparity pictures).

    Returns:
        RGB uint8 (H, W, 3).
    """
    d = np.asarray(depth.detach().cpu().numpy() if hasattr(depth, "detach") else depth, dtype=np.float64)
    if d.ndim == 3 and d.shape[0] == 1:
        d = d[0]
    elif d.ndim == 3 and d.shape[-1] == 1:
        d = d[..., 0]
    if d.ndim != 2:
        raise ValueError(f"depth must be (H, W), (1, H, W) or (H, W, 1), got shape {np.shape(depth)}")
    ok = np.isfinite(d) & (d > 0)
    if not ok.any():
        return np.zeros((*d.shape, 3), np.uint8)
    lo = float(np.percentile(d[ok], 2)) if vmin is None else vmin
    hi = float(np.percentile(d[ok], 98)) if vmax is None else vmax
    hi = max(hi, lo * (1 + 1e-6) + 1e-9)
    dc = np.clip(np.where(ok, d, hi), lo, hi)
    t = (1 / dc - 1 / hi) / (1 / lo - 1 / hi) if inverse else (hi - dc) / (hi - lo)
    bgr = cv2.applyColorMap((t * 255).round().astype(np.uint8), cv2.COLORMAP_TURBO)
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    rgb[~ok] = 0
    return rgb


def image_grid(rows, pad: int = 2, pad_value: int = 255) -> np.ndarray:
    """Tile rows of images into one RGB uint8 picture.

    Args:
        rows: a list of rows, each a list of images accepted by :func:`to_rgb8`. Every tile is
            resized (nearest neighbour) to the size of the first tile.
        pad: pixels between tiles and around the grid.
        pad_value: the grey level of the padding.

    Returns:
        RGB uint8 (rows * (h + pad) + pad, cols * (w + pad) + pad, 3); short rows are padded.
    """
    tiles = [[to_rgb8(im) for im in row] for row in rows]
    if not tiles or not any(tiles):
        raise ValueError("image_grid needs at least one image")
    h, w = next(t for row in tiles for t in row).shape[:2]
    cols = max(len(row) for row in tiles)
    out = np.full((len(tiles) * (h + pad) + pad, cols * (w + pad) + pad, 3), pad_value, np.uint8)
    for r, row in enumerate(tiles):
        for c, t in enumerate(row):
            if t.shape[:2] != (h, w):
                t = cv2.resize(t, (w, h), interpolation=cv2.INTER_NEAREST)
            y, x = pad + r * (h + pad), pad + c * (w + pad)
            out[y : y + h, x : x + w] = t
    return out


def save_grid(rows, path: str | Path, pad: int = 2) -> Path:
    """Write :func:`image_grid` of ``rows`` to ``path`` as PNG (folders are created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    grid = image_grid(rows, pad=pad)
    if not cv2.imwrite(str(path), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")
    return path
