"""Microsoft 7-Scenes, and 3DMatch / SUN3D sequences in the same layout.

Layout (``SEVENSCENES_LAYOUT``): a sequence folder holds ``frame-XXXXXX.color.png`` (or
``.color.jpg``), ``frame-XXXXXX.depth.png`` (uint16 millimetres; 0 and 65535 are invalid),
``frame-XXXXXX.pose.txt`` (4x4 camera-to-world) and ``camera-intrinsics.txt`` (3x3); 3DMatch keeps
the intrinsics in the scene folder above its ``seq-XX/`` folders, where they are looked up next. ROOT
is one sequence folder or a folder of them.

Frames are indexed by their number: a number missing between the first and the last is a pose-less
placeholder, so ``offsets`` count frame numbers and never bridge a gap (the SUN3D sample holds frames
0, 1, 2, 116 and 422). A pose with a non-finite entry (3DMatch's mark of a bad frame) or a missing
pose file leaves its frame pose-less too: it takes part in no item.

7-Scenes' colour and depth cameras are not registered (a few pixels apart); depth is used as it is,
with the intrinsics of ``camera-intrinsics.txt`` (7-Scenes: the depth camera's, fx = fy = 585, cx =
320, cy = 240 at 640x480), for the colour images too. They fit the colour images only roughly: on the
chess sample at 240x320, +-4 frames, the ground-truth warp's photometric error is 0.109 with f = 585
and 0.088 with f = 525 (the usual focal length of the Kinect's colour camera), against
0.202 without a warp. SUN3D's colour and depth are registered.
"""
from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

from data.image_io import read_depth_png
from data.sequences import (
    Frame,
    Sequence,
    SequenceDataset,
    check_intrinsics,
    read_matrix,
    read_pose,
    require_root,
    resize_depth_nearest,
    sequence_split,
)

log = logging.getLogger(__name__)

__all__ = ["SevenScenesDataset", "SEVENSCENES_LAYOUT"]

SEVENSCENES_LAYOUT = (
    "ROOT (or ROOT/<sequence>/) with frame-XXXXXX.color.png|.color.jpg, frame-XXXXXX.depth.png (uint16 mm), "
    "frame-XXXXXX.pose.txt (4x4 camera-to-world) and camera-intrinsics.txt (3x3; in the sequence folder or "
    "the one above it)"
)
_COLOR = re.compile(r"^frame-(\d+)\.color\.(png|jpg)$")
INVALID_DEPTH = 65535  # 7-Scenes' "no reading"


def _colour_files(d: Path) -> dict[int, Path]:
    """{frame number: colour file} of a folder (PNG preferred where both exist)."""
    out: dict[int, Path] = {}
    for p in sorted(d.iterdir(), key=lambda p: p.name.endswith(".png")):
        m = _COLOR.match(p.name)
        if m:
            out[int(m.group(1))] = p
    return out


class SevenScenesDataset(SequenceDataset):
    """7-Scenes / 3DMatch / SUN3D sequences (layout: ``SEVENSCENES_LAYOUT``) with depth and poses.

    The key is ``<sequence>/<frame number, 6 digits>``; ``invalid_poses`` counts the frames present
    whose pose is missing or non-finite.

    Args:
        root: a sequence folder, or a folder of sequence folders.
        size: training (H, W), or None for the native size.
        offsets: source offsets in frame numbers (7-Scenes moves ~0.5 cm and 1.35 deg per frame: use
            several).
        split: None, "train" or "val": whole sequences per ``ROOT/splits.txt`` when it exists, else the
            first / last frames of each sequence (:func:`data.sequences.frame_split`).
        keep: keys to keep, or None.
        val_fraction, val_gap: the frame split's held-out share and gap (see ``frame_split``).
    """

    depth_units_per_metre = 1000.0

    def __init__(self, root, size=None, offsets=(-4, 4), split=None, keep=None, val_fraction: float = 0.2,
                 val_gap: int = -1):
        root = require_root(root, "7-Scenes / 3DMatch", SEVENSCENES_LAYOUT)
        dirs = [root] if _colour_files(root) else sorted(d for d in root.iterdir() if d.is_dir() and _colour_files(d))
        if not dirs:
            raise ValueError(f"7-Scenes / 3DMatch root {root} holds no frame-XXXXXX.color.png|jpg; "
                             f"expected {SEVENSCENES_LAYOUT}")
        chosen, frame_part = sequence_split(root, [d.name for d in dirs], split)
        self.root = root
        self.invalid_poses = 0
        sequences = []
        for d in (d for d in dirs if d.name in chosen):
            intr = next((p for p in (d / "camera-intrinsics.txt", d.parent / "camera-intrinsics.txt") if p.is_file()),
                        None)
            if intr is None:
                raise FileNotFoundError(
                    f"7-Scenes / 3DMatch sequence {d}: camera-intrinsics.txt is missing (looked in {d} and {d.parent}); "
                    f"write the 3x3 matrix there (7-Scenes' own download has none: its depth camera is "
                    f"'585 0 320 / 0 585 240 / 0 0 1' at 640x480)"
                )
            K = check_intrinsics(read_matrix(intr, (3, 3), SEVENSCENES_LAYOUT), str(intr))
            colour = _colour_files(d)
            frames = []
            for n in range(min(colour), max(colour) + 1):
                stem = d / f"frame-{n:06d}"
                pose_file = stem.with_name(stem.name + ".pose.txt")
                T = read_pose(pose_file, SEVENSCENES_LAYOUT) if n in colour and pose_file.is_file() else None
                self.invalid_poses += n in colour and T is None
                frames.append(Frame(f"{n:06d}", colour.get(n, stem.with_name(stem.name + ".color.png")),
                                    stem.with_name(stem.name + ".depth.png"), T))
            sequences.append(Sequence(d.name, frames, K))
        if self.invalid_poses:
            log.info("7-Scenes / 3DMatch %s: %d frames without a (finite) pose excluded from items", root,
                     self.invalid_poses)
        super().__init__(sequences, size, offsets, keep, has_poses=True, has_depth=True, where=root,
                         split=frame_part, val_fraction=val_fraction, val_gap=val_gap)

    def _read_depth(self, seq, frame, hw, K):
        raw = read_depth_png(frame.depth, 1.0)  # the stored uint16 values, exactly
        return resize_depth_nearest(np.where(raw == INVALID_DEPTH, 0, raw) / np.float32(self.depth_units_per_metre), hw)
