"""TUM RGB-D sequences (``rgb.txt``, ``depth.txt``, ``groundtruth.txt``, ``rgb/``, ``depth/``).

Association: each RGB frame takes the nearest depth frame by timestamp and is dropped when that is
more than ``max_depth_dt`` (20 ms) away. Its pose is interpolated at the RGB timestamp between the
two ground-truth samples around it (translation linearly, rotation by slerp) when they are at most
``max_pose_gap`` apart, else the frame is dropped. Depth is uint16 / 5000 = metres, already
registered to the colour camera. ``groundtruth.txt`` lines are ``t tx ty tz qx qy qz qw``,
camera-to-world, OpenCV camera axes. Default intrinsics are TUM's for registered data at 640x480
(fx = fy = 525, cx = 319.5, cy = 239.5); lens distortion (fr1/fr2) is ignored.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from data.sequences import Frame, Sequence, SequenceDataset, require_root, sequence_split

log = logging.getLogger(__name__)

__all__ = ["TUMDataset", "read_tum_list", "associate_nearest", "interpolate_poses", "quat_to_rot"]

TUM_LAYOUT = "ROOT (or ROOT/<sequence>/) with rgb.txt, depth.txt, groundtruth.txt, rgb/*.png, depth/*.png"
TUM_INTRINSICS = (525.0, 525.0, 319.5, 239.5)


def read_tum_list(path: Path, min_fields: int = 2) -> list[list[str]]:
    """Non-comment lines of a TUM list file, split on whitespace; ValueError on short lines."""
    rows = []
    for ln, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) < min_fields:
            raise ValueError(f"{path}:{ln}: expected at least {min_fields} fields, got {line!r}")
        rows.append(parts)
    return rows


def associate_nearest(t_query: np.ndarray, t_ref: np.ndarray, max_dt: float) -> np.ndarray:
    """Index into sorted ``t_ref`` of the nearest stamp to each query, -1 where farther than max_dt."""
    if len(t_ref) == 0:
        return np.full(len(t_query), -1)
    j = np.searchsorted(t_ref, t_query)
    lo = np.clip(j - 1, 0, len(t_ref) - 1)
    hi = np.clip(j, 0, len(t_ref) - 1)
    best = np.where(np.abs(t_ref[lo] - t_query) <= np.abs(t_ref[hi] - t_query), lo, hi)
    return np.where(np.abs(t_ref[best] - t_query) <= max_dt, best, -1)


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of a Hamilton quaternion (qx, qy, qz, qw), normalised first."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _slerp(q0: np.ndarray, q1: np.ndarray, a: float) -> np.ndarray:
    q0 = q0 / np.linalg.norm(q0)
    q1 = q1 / np.linalg.norm(q1)
    d = float(q0 @ q1)
    if d < 0:  # q and -q are the same rotation; take the short way round
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + a * (q1 - q0)
    else:
        th = np.arccos(d)
        q = (np.sin((1 - a) * th) * q0 + np.sin(a * th) * q1) / np.sin(th)
    return q / np.linalg.norm(q)


def interpolate_poses(gt: np.ndarray, t: np.ndarray, max_gap: float) -> list[np.ndarray | None]:
    """Camera-to-world (4, 4) at times ``t`` from ground truth rows (t, tx, ty, tz, qx, qy, qz, qw).

    Linear in translation and slerp in rotation between the bracketing samples; None outside the
    trajectory or where the bracketing samples are more than ``max_gap`` seconds apart.
    """
    ts = gt[:, 0]
    out: list[np.ndarray | None] = []
    for tq in t:
        j = int(np.searchsorted(ts, tq))
        if j < len(ts) and ts[j] == tq:
            i0 = i1 = j
        elif 0 < j < len(ts) and ts[j] - ts[j - 1] <= max_gap:
            i0, i1 = j - 1, j
        else:
            out.append(None)
            continue
        a = 0.0 if i0 == i1 else (tq - ts[i0]) / (ts[i1] - ts[i0])
        T = np.eye(4)
        T[:3, :3] = quat_to_rot(_slerp(gt[i0, 4:8], gt[i1, 4:8], a))
        T[:3, 3] = (1 - a) * gt[i0, 1:4] + a * gt[i1, 1:4]
        out.append(T)
    return out


class TUMDataset(SequenceDataset):
    """TUM RGB-D video (layout: ``TUM_LAYOUT``) with registered depth and ground-truth poses.

    Frames are the associated RGB frames in time order (``offsets`` count them); the frame id of a
    key is the RGB timestamp string. ``association[name]`` keeps (rgb time, depth time) per frame.

    Args:
        root: a sequence folder, or a folder of sequence folders.
        size: training (H, W), or None for 480x640.
        offsets: source offsets in associated frames.
        split: None, "train" or "val": whole sequences per ``ROOT/splits.txt`` when it exists, else
            the first / last frames of each sequence (:func:`data.sequences.frame_split`).
        keep: keys to keep, or None.
        val_fraction, val_gap: the frame split's held-out share and gap (see ``frame_split``).
        intrinsics: (fx, fy, cx, cy) at 640x480; TUM's registered-data values by default.
        max_depth_dt: largest RGB-depth time difference in seconds.
        max_pose_gap: largest spacing of the ground-truth samples interpolated between, seconds.
    """

    depth_units_per_metre = 5000.0

    def __init__(self, root, size=None, offsets=(-1, 1), split=None, keep=None, val_fraction: float = 0.2,
                 val_gap: int = -1, intrinsics=TUM_INTRINSICS, max_depth_dt: float = 0.02, max_pose_gap: float = 0.05):
        root = require_root(root, "TUM RGB-D", TUM_LAYOUT)
        if (root / "rgb.txt").is_file():
            dirs = [root]
        else:
            dirs = sorted(d for d in root.iterdir() if (d / "rgb.txt").is_file())
        if not dirs:
            raise ValueError(f"TUM RGB-D root {root} holds no rgb.txt; expected {TUM_LAYOUT}")
        chosen, frame_part = sequence_split(root, [d.name for d in dirs], split)
        dirs = [d for d in dirs if d.name in chosen]
        fx, fy, cx, cy = intrinsics
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
        self.root = root
        self.association: dict[str, list[tuple[float, float]]] = {}
        has_gt = all((d / "groundtruth.txt").is_file() for d in dirs)
        sequences = []
        for d in dirs:
            name = d.name
            if not (d / "depth.txt").is_file():
                raise FileNotFoundError(f"TUM sequence {d}: depth.txt is missing; expected {TUM_LAYOUT}")
            rgb = sorted(read_tum_list(d / "rgb.txt"), key=lambda r: float(r[0]))
            dep = sorted(read_tum_list(d / "depth.txt"), key=lambda r: float(r[0]))
            t_rgb = np.array([float(r[0]) for r in rgb])
            t_dep = np.array([float(r[0]) for r in dep])
            jd = associate_nearest(t_rgb, t_dep, max_depth_dt)
            poses = [None] * len(rgb)
            if has_gt:
                gt = np.array([[float(v) for v in r[:8]] for r in read_tum_list(d / "groundtruth.txt", 8)])
                gt = gt[np.argsort(gt[:, 0])]
                poses = interpolate_poses(gt, t_rgb, max_pose_gap)
            frames, assoc = [], []
            for i, r in enumerate(rgb):
                if jd[i] < 0 or (has_gt and poses[i] is None):
                    continue
                frames.append(Frame(r[0], d / r[1], d / dep[jd[i]][1], poses[i]))
                assoc.append((t_rgb[i], t_dep[jd[i]]))
            dropped = len(rgb) - len(frames)
            if dropped:
                log.info("TUM %s: %d of %d RGB frames without depth (<= %g s) or pose dropped",
                         name, dropped, len(rgb), max_depth_dt)
            self.association[name] = assoc
            sequences.append(Sequence(name, frames, K))
        super().__init__(sequences, size, offsets, keep, has_poses=has_gt, has_depth=True, where=root,
                         split=frame_part, val_fraction=val_fraction, val_gap=val_gap)
