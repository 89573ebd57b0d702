"""Reading a generated synthetic set (the format of :mod:`data.synthetic`), and the ground-truth flow of a pair.

:func:`load_sequence` reads one sequence folder, :func:`read_splits` the split file, :func:`pair_kind`
says whether a pair of frames is a pure rotation, and :func:`gt_flow` gives the occlusion-tested
flow between two frames from their depth and poses. NumPy and OpenCV only (no Warp).
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

SEGMENT_KINDS = ("general", "pure_rotation")


def read_rgb(path: str | Path) -> np.ndarray:
    """An RGB uint8 (H, W, 3) image."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise OSError(f"cannot read image {path}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_depth(path: str | Path) -> np.ndarray:
    """A depth PNG (uint16 millimetres) as float32 metres (H, W), 0 = invalid."""
    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if d is None or d.dtype != np.uint16 or d.ndim != 2:
        raise OSError(f"cannot read {path} as a uint16 single-channel depth PNG")
    return d.astype(np.float32) / 1000.0


def read_splits(root: str | Path) -> dict[str, list[str]]:
    """``ROOT/splits.txt`` as {"train": [names], "val": [names]}."""
    out: dict[str, list[str]] = {"train": [], "val": []}
    for line in (Path(root) / "splits.txt").read_text().splitlines():
        if line.strip():
            name, split = line.split()
            out.setdefault(split, []).append(name)
    return out


def load_sequence(folder: str | Path) -> dict:
    """One sequence folder of the format above.

    Returns:
        dict with ``name`` (str), ``rgb`` and ``depth`` (lists of N paths), ``poses`` (N, 4, 4)
        float64 camera-to-world, ``K`` (3, 3) float64, ``segments`` (list of (first, last, kind)),
        ``height``, ``width``, and two loaders: ``load_rgb(i)`` -> uint8 (H, W, 3) and
        ``load_depth(i)`` -> float32 metres (H, W).
    """
    folder = Path(folder)
    if not (folder / "poses.txt").is_file():
        raise FileNotFoundError(f"{folder} is not a synthetic sequence folder (no poses.txt)")
    poses = np.loadtxt(folder / "poses.txt", ndmin=2).reshape(-1, 4, 4)
    K = np.loadtxt(folder / "intrinsics.txt").reshape(3, 3)
    segments = []
    for line in (folder / "segments.txt").read_text().splitlines():
        if line.strip():
            a, b, kind = line.split()
            if kind not in SEGMENT_KINDS:
                raise ValueError(f"{folder}/segments.txt: unknown kind {kind!r}, expected one of {SEGMENT_KINDS}")
            segments.append((int(a), int(b), kind))
    n = len(poses)
    rgb = [folder / "rgb" / f"{i:06d}.png" for i in range(n)]
    depth = [folder / "depth" / f"{i:06d}.png" for i in range(n)]
    missing = [str(p) for p in rgb + depth if not p.is_file()]
    if missing:
        raise FileNotFoundError(f"{folder}: {len(missing)} frame files missing, e.g. {missing[0]}")
    h, w = cv2.imread(str(depth[0]), cv2.IMREAD_UNCHANGED).shape[:2]
    return {
        "name": folder.name,
        "rgb": rgb,
        "depth": depth,
        "poses": poses,
        "K": K,
        "segments": segments,
        "height": h,
        "width": w,
        "load_rgb": lambda i: read_rgb(rgb[i]),
        "load_depth": lambda i: read_depth(depth[i]),
    }


def pair_kind(segments, i: int, j: int) -> str:
    """"pure_rotation" when frames i and j lie in one pure-rotation segment, else "general"."""
    for a, b, kind in segments:
        if kind == "pure_rotation" and a <= min(i, j) and max(i, j) <= b:
            return "pure_rotation"
    return "general"


# ----------------------------------------------------------------------------------------------
# Ground-truth flow


def _as_depth(name: str, d) -> np.ndarray:
    d = np.asarray(d, dtype=np.float64)
    if d.ndim == 3 and d.shape[0] == 1:
        d = d[0]
    if d.ndim != 2:
        raise ValueError(f"{name} must be (H, W) or (1, H, W) metres, got shape {d.shape}")
    return d


def _as_matrix(name: str, m, n: int) -> np.ndarray:
    m = np.asarray(m, dtype=np.float64)
    if m.shape != (n, n) or not np.isfinite(m).all():
        raise ValueError(f"{name} must be a finite ({n}, {n}) matrix, got shape {m.shape}")
    return m


def gt_flow(depth_i, depth_j, K, T_wc_i, T_wc_j, rel_tol: float = 0.03) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth flow from frame i to frame j of a static scene, with an occlusion test.

    X = depth_i(p) K^-1 [p, 1];  X_j = R X + t with [R | t] = inv(T_wc_j) @ T_wc_i;
    p_j = (K X_j)_xy / z_j;  flow_i_j(p) = p_j - p (channel 0 = x).

    valid(p) needs depth_i(p) > 0, z_j > 1e-3, p_j inside [0, W-1] x [0, H-1], and visibility in
    frame j: the bilinear interpolation of depth_j at p_j (all four neighbours > 0) equals z_j within
    ``rel_tol * z_j``. Points near a depth edge of frame j are flagged too (conservative).

    Args:
        depth_i, depth_j: (H, W) or (1, H, W) metres, 0 = invalid.
        K: (3, 3) intrinsics. T_wc_i, T_wc_j: (4, 4) camera-to-world poses.
        rel_tol: relative depth tolerance of the visibility test.

    Returns:
        flow_i_j (2, H, W) float32 (0 where depth_i is invalid or the point is behind camera j) and
        valid (1, H, W) bool.
    """
    di, dj = _as_depth("depth_i", depth_i), _as_depth("depth_j", depth_j)
    if di.shape != dj.shape:
        raise ValueError(f"depth_i and depth_j must have one shape, got {di.shape} and {dj.shape}")
    K = _as_matrix("K", K, 3)
    T = np.linalg.inv(_as_matrix("T_wc_j", T_wc_j, 4)) @ _as_matrix("T_wc_i", T_wc_i, 4)
    H, W = di.shape
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    X = (np.linalg.inv(K) @ np.stack([x, y, np.ones_like(x)]).reshape(3, -1)) * di.reshape(1, -1)
    Xj = T[:3, :3] @ X + T[:3, 3:]
    z = Xj[2].reshape(H, W)
    front = (di > 0) & (z > 1e-3)
    pj = (K @ Xj)[:2].reshape(2, H, W) / np.where(front, z, 1.0)
    flow = np.where(front, pj - np.stack([x, y]), 0.0)
    u, v = pj
    inside = front & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    # Bilinear depth_j at p_j; the top-left neighbour is clamped so that u = W - 1 is sampled too.
    x0 = np.clip(np.floor(np.where(inside, u, 0)), 0, max(W - 2, 0)).astype(int)
    y0 = np.clip(np.floor(np.where(inside, v, 0)), 0, max(H - 2, 0)).astype(int)
    x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
    wx, wy = np.where(inside, u, 0) - x0, np.where(inside, v, 0) - y0
    n00, n01, n10, n11 = dj[y0, x0], dj[y0, x1], dj[y1, x0], dj[y1, x1]
    d_at = (n00 * (1 - wx) + n01 * wx) * (1 - wy) + (n10 * (1 - wx) + n11 * wx) * wy
    neighbours = (n00 > 0) & (n01 > 0) & (n10 > 0) & (n11 > 0)
    visible = neighbours & (np.abs(d_at - z) <= rel_tol * z)
    valid = inside & visible
    return flow.astype(np.float32), valid[None]
