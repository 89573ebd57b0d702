"""KITTI raw drives: left colour camera (image 2) with velodyne ground-truth depth.

Layout: ``ROOT/<date>/<date>_drive_<nnnn>_sync/image_02/data/<n>.png`` and
``.../velodyne_points/data/<n>.bin`` (float32 x, y, z, reflectance), with ``calib_cam_to_cam.txt``
and ``calib_velo_to_cam.txt`` in ``ROOT/<date>/``. ROOT may also be a date folder.

Ground-truth depth (the usual monodepth procedure): velodyne points X are mapped to image 2 by
P = P_rect_02 R_rect_00 [R|T]_velo->cam0 (R_rect_00 padded to 4x4); u = P0 X / P2 X, v = P1 X / P2 X,
depth = P2 X; points with depth <= 0 or outside the image are dropped; the pixel is
(floor(u + 0.5), floor(v + 0.5)) under this project's pixel-centre convention (monodepth's code
subtracts one more pixel, a MATLAB leftover); where several points hit one pixel the nearest wins.
The projection is done directly at the output size with P scaled like the intrinsics, so no sparse
map is ever resized. ``K`` is P_rect_02[:, :3], scaled. OXTS poses are not loaded.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from data.image_io import UnreadableFileError
from data.sequences import Frame, Sequence, SequenceDataset, require_root, sequence_split

log = logging.getLogger(__name__)

__all__ = ["KITTIRawDataset", "read_calib_file", "velo_to_image_matrix", "velodyne_depth", "read_velodyne"]

KITTI_LAYOUT = (
    "ROOT/<date>/<date>_drive_<nnnn>_sync/{image_02/data/<n>.png, velodyne_points/data/<n>.bin} with "
    "ROOT/<date>/calib_cam_to_cam.txt and calib_velo_to_cam.txt"
)


def read_calib_file(path: Path) -> dict[str, np.ndarray]:
    """``key: numbers`` lines of a KITTI calibration file; non-numeric entries (calib_time) are skipped."""
    if not path.is_file():
        raise FileNotFoundError(f"KITTI calibration {path} is missing; expected {KITTI_LAYOUT}")
    out = {}
    for line in path.read_text().splitlines():
        if ":" not in line:
            continue
        key, val = line.split(":", 1)
        try:
            out[key.strip()] = np.array([float(v) for v in val.split()], dtype=np.float64)
        except ValueError:
            continue
    return out


def _need(calib: dict, key: str, n: int, path: Path) -> np.ndarray:
    if key not in calib or calib[key].size != n:
        raise ValueError(f"{path}: needs {key} with {n} numbers")
    return calib[key]


def velo_to_image_matrix(date_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """(P_velo_to_img2 (3, 4), P_rect_02 (3, 4)) from a date folder's two calibration files."""
    c2c = read_calib_file(date_dir / "calib_cam_to_cam.txt")
    v2c = read_calib_file(date_dir / "calib_velo_to_cam.txt")
    P_rect = _need(c2c, "P_rect_02", 12, date_dir / "calib_cam_to_cam.txt").reshape(3, 4)
    R_rect = np.eye(4)
    R_rect[:3, :3] = _need(c2c, "R_rect_00", 9, date_dir / "calib_cam_to_cam.txt").reshape(3, 3)
    T_velo = np.eye(4)
    T_velo[:3, :3] = _need(v2c, "R", 9, date_dir / "calib_velo_to_cam.txt").reshape(3, 3)
    T_velo[:3, 3] = _need(v2c, "T", 3, date_dir / "calib_velo_to_cam.txt")
    return P_rect @ R_rect @ T_velo, P_rect


def read_velodyne(path: Path) -> np.ndarray:
    """(N, 4) float32 points x, y, z, reflectance of a velodyne ``.bin`` scan."""
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise UnreadableFileError(path, f"{type(e).__name__}: {e}") from None
    if len(raw) % 16:
        raise UnreadableFileError(path, f"truncated velodyne scan ({len(raw)} bytes, not a multiple of 16)")
    return np.frombuffer(raw, dtype=np.float32).reshape(-1, 4)


def velodyne_depth(points: np.ndarray, P: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Sparse depth (H, W) float32 (0 = none) of points (N, >=3) through a 3x4 projection P.

    depth = P2 [x y z 1]; pixel (floor(u + 0.5), floor(v + 0.5)); keeps depth > 0 inside the image;
    the nearest point wins a shared pixel.
    """
    H, W = hw
    X = np.concatenate([points[:, :3].astype(np.float64), np.ones((len(points), 1))], 1)
    uvz = X @ P.T
    z = uvz[:, 2]
    front = z > 0
    u = np.floor(uvz[front, 0] / z[front] + 0.5).astype(np.int64)
    v = np.floor(uvz[front, 1] / z[front] + 0.5).astype(np.int64)
    z = z[front]
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    depth = np.full(H * W, np.inf)
    np.minimum.at(depth, v[inside] * W + u[inside], z[inside])
    depth[np.isinf(depth)] = 0
    return depth.reshape(H, W).astype(np.float32)


class KITTIRawDataset(SequenceDataset):
    """KITTI raw synced drives (layout: ``KITTI_LAYOUT``), image 2 with velodyne depth, no poses.

    Frames are ``image_02/data/*.png`` in order (``offsets`` count them); the key is
    ``<drive>/<frame number>``.

    Args:
        root: raw-data folder (date folders inside) or one date folder.
        size: training (H, W), or None for the native size.
        offsets: source offsets in frames.
        split: None, "train" or "val": whole drives (names such as 2011_09_26_drive_0001_sync) per
            ``ROOT/splits.txt`` when it exists, else the first / last frames of each drive
            (:func:`data.sequences.frame_split`).
        keep: keys to keep, or None.
        val_fraction, val_gap: the frame split's held-out share and gap (see ``frame_split``).
        depth: project velodyne depth into ``depth_tgt``.
    """

    def __init__(self, root, size=None, offsets=(-1, 1), split=None, keep=None, val_fraction: float = 0.2,
                 val_gap: int = -1, depth: bool = True):
        root = require_root(root, "KITTI raw", KITTI_LAYOUT)
        drives = sorted(root.glob("*_drive_*_sync")) + sorted(root.glob("*/*_drive_*_sync"))
        drives = [d for d in drives if (d / "image_02" / "data").is_dir()]
        if not drives:
            raise ValueError(f"KITTI raw root {root} holds no drive with image_02/data; expected {KITTI_LAYOUT}")
        chosen, frame_part = sequence_split(root, [d.name for d in drives], split)
        drives = [d for d in drives if d.name in chosen]
        self.root = root
        sequences = []
        for d in drives:
            P_velo, P_rect = velo_to_image_matrix(d.parent)
            images = sorted(p for p in (d / "image_02" / "data").iterdir() if p.suffix == ".png")
            frames = [Frame(p.stem, p, None, extra={"velo": d / "velodyne_points" / "data" / f"{p.stem}.bin"})
                      for p in images]
            sequences.append(Sequence(d.name, frames, P_rect[:, :3].copy(), extra={"P_velo": P_velo}))
        super().__init__(sequences, size, offsets, keep, has_poses=False, has_depth=depth, where=root,
                         split=frame_part, val_fraction=val_fraction, val_gap=val_gap)

    def _read_depth(self, seq, frame, hw, K):
        # P at the output size is A P with A = K K_native^-1 (the same map that scaled K).
        P = K @ np.linalg.inv(seq.K) @ seq.extra["P_velo"]
        return velodyne_depth(read_velodyne(frame.extra["velo"]), P, hw)
