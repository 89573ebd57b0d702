"""ScanNet scenes as exported by its SensReader: colour, depth, poses and intrinsics per scene.

Layout: ``ROOT/<scene>/`` (or ROOT itself) with ``color/<n>.jpg`` (1296x968), ``depth/<n>.png``
(uint16 mm, 640x480), ``pose/<n>.txt`` (4x4 camera-to-world), ``intrinsic/intrinsic_color.txt`` and
``intrinsic/intrinsic_depth.txt`` (4x4, upper-left 3x3 used). ScanNet marks failed tracking with
``-inf`` poses: those frames take part in no item.

Colour and depth share the camera centre but not the intrinsics, so items are produced in the depth
camera's geometry: colour is area-resized to the output size and then resampled (bilinear) through
the affine map K_color' K_depth'^-1 (both scaled to the output size), depth is nearest-resized, and
``K`` is the depth camera's, scaled. With size=None the output is the depth image's size.
"""
from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np

from data.image_io import png_size, read_rgb
from data.sequences import (
    Frame,
    Sequence,
    SequenceDataset,
    check_intrinsics,
    read_matrix,
    read_pose,
    require_root,
    resize_image,
    scale_intrinsics,
    sequence_split,
)

log = logging.getLogger(__name__)

__all__ = ["ScanNetDataset", "read_scannet_pose"]

SCANNET_LAYOUT = (
    "ROOT/<scene>/ (or ROOT) with color/<n>.jpg, depth/<n>.png (uint16 mm), pose/<n>.txt (4x4 camera-to-world), "
    "intrinsic/intrinsic_color.txt and intrinsic/intrinsic_depth.txt (4x4)"
)


def read_scannet_pose(path: Path) -> np.ndarray | None:
    """Camera-to-world (4, 4) from a pose file; None for ScanNet's -inf / nan "no pose" marker."""
    return read_pose(path, SCANNET_LAYOUT)


class ScanNetDataset(SequenceDataset):
    """ScanNet SensReader exports (layout: ``SCANNET_LAYOUT``) with depth and poses.

    Frames are the colour files in numeric order (``offsets`` count them; an export with
    ``frame_skip`` makes them coarser); the frame id of a key is the file number.

    Args:
        root: a scene folder or a folder of scene folders.
        size: output (H, W), or None for the depth size.
        offsets: source offsets in stored frames.
        split: None, "train" or "val": whole scenes per ``ROOT/splits.txt`` when it exists, else the
            first / last frames of each scene (:func:`data.sequences.frame_split`).
        keep: keys to keep, or None.
        val_fraction, val_gap: the frame split's held-out share and gap (see ``frame_split``).
    """

    depth_units_per_metre = 1000.0

    def __init__(self, root, size=None, offsets=(-1, 1), split=None, keep=None, val_fraction: float = 0.2,
                 val_gap: int = -1):
        root = require_root(root, "ScanNet", SCANNET_LAYOUT)
        is_scene = lambda d: (d / "color").is_dir() and (d / "pose").is_dir()  # noqa: E731
        scenes = [root] if is_scene(root) else sorted(d for d in root.iterdir() if d.is_dir() and is_scene(d))
        if not scenes:
            raise ValueError(f"ScanNet root {root} holds no scene with color/ and pose/; expected {SCANNET_LAYOUT}")
        chosen, frame_part = sequence_split(root, [d.name for d in scenes], split)
        scenes = [d for d in scenes if d.name in chosen]
        self.root = root
        self.invalid_poses = 0
        sequences = []
        for d in scenes:
            K_color, K_depth = (
                check_intrinsics(read_matrix(d / "intrinsic" / name, (4, 4), SCANNET_LAYOUT)[:3, :3],
                                 str(d / "intrinsic" / name))
                for name in ("intrinsic_color.txt", "intrinsic_depth.txt")
            )
            ids = sorted(int(p.stem) for p in (d / "color").iterdir() if p.suffix == ".jpg" and p.stem.isdigit())
            if not ids:
                raise ValueError(f"ScanNet scene {d} has no color/<n>.jpg; expected {SCANNET_LAYOUT}")
            frames = []
            for n in ids:
                T = read_scannet_pose(d / "pose" / f"{n}.txt")
                self.invalid_poses += T is None
                frames.append(Frame(str(n), d / "color" / f"{n}.jpg", d / "depth" / f"{n}.png", T))
            depth_hw = png_size(frames[0].depth)
            sequences.append(Sequence(d.name if d != root else root.name, frames, K_depth,
                                      extra={"K_color": K_color, "depth_hw": depth_hw}))
        if self.invalid_poses:
            log.info("ScanNet %s: %d frames with invalid (-inf) poses excluded from items", root, self.invalid_poses)
        super().__init__(sequences, size, offsets, keep, has_poses=True, has_depth=True, where=root,
                         split=frame_part, val_fraction=val_fraction, val_gap=val_gap)

    def _read_rgb(self, seq, frame, size):
        img = read_rgb(frame.rgb)
        hw = size or seq.extra["depth_hw"]
        K_c = scale_intrinsics(seq.extra["K_color"], img.shape[:2], hw)
        K_d = scale_intrinsics(seq.K, seq.extra["depth_hw"], hw)
        img = resize_image(img, hw)
        A = K_c @ np.linalg.inv(K_d)  # output (depth-camera) pixel -> colour pixel, both at hw
        if np.abs(A - np.eye(3)).max() > 1e-6:
            img = cv2.warpAffine(img, A[:2], (hw[1], hw[0]), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                 borderMode=cv2.BORDER_REPLICATE)
        return img, K_d
