"""The common base of the video datasets, and the loader of the project's synthetic format.

Every dataset yields dicts (shapes for a training resolution ``size = (H, W)``)::

    key         str, "<sequence>/<frame id>", unique and stable (a cache key)
    image_tgt   (3, H, W) float32 in [0, 1]
    images_src  (S, 3, H, W) float32, the frames at ``offsets`` from the target, same sequence
    K           (3, 3) float32 intrinsics at (H, W) (see :func:`scale_intrinsics`)
    depth_tgt   (1, H, W) float32 metres, 0 = invalid          (datasets with depth)
    T_src_tgt   (S, 4, 4) float32, maps target-camera points    (datasets with poses)
                to source-camera points: inv(T_wc_src) @ T_wc_tgt

Conventions: OpenCV cameras (x right, y down, z forward); a pixel's centre is at integer
coordinates; ``offsets`` count the stored frames of a sequence (after any association), and an item
exists only where every source frame exists in the same sequence (and has a pose, where the dataset
has poses). Images are resized with area averaging when shrinking and bilinearly otherwise; depth
only with nearest neighbour, so no value is ever interpolated across an invalid pixel.

Held-out frames (``split``, :func:`frame_split`): "val" takes the last frames of each sequence,
"train" its first frames, with a gap between them that neither uses; items are formed inside one part
only (target and every source), so the two never share a frame. ``split=None`` takes every frame.

Unreadable files: a frame whose file is missing, truncated or corrupt is never zero-filled. The item
is marked bad, ``dataset.skipped`` is incremented, a warning is logged, and ``__getitem__`` returns
the next valid item (index + 1, + 2, ... cyclically), so batches keep their size and the default
collate works. The choice is deterministic for given files; with DataLoader workers each worker
keeps its own counter and bad set.

The helpers live one floor down, each re-exported here: :mod:`data.resampling` (resizing images,
depth and intrinsics), :mod:`data.calibration` (pose and intrinsics checks, matrix files) and
:mod:`data.splits` (held-out sequences and frames). This module holds the datasets.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence as Seq

import numpy as np
import torch
from torch.utils.data import Dataset

from cli import UserError
# The helpers live one floor down and are re-exported by name, so every loader may import them from here.
from data.calibration import check_intrinsics, check_pose, read_matrix, read_pose, relative_pose  # noqa: F401
from data.image_io import UnreadableFileError, read_depth_png, read_rgb
from data.resampling import resize_depth_nearest, resize_image, scale_intrinsics
from data.splits import check_split, frame_split, read_splits, select_split, sequence_split  # noqa: F401

log = logging.getLogger(__name__)

__all__ = [
    "scale_intrinsics",
    "resize_image",
    "resize_depth_nearest",
    "relative_pose",
    "Frame",
    "Sequence",
    "SkippingDataset",
    "SequenceDataset",
    "SyntheticSequences",
    "SEGMENT_KINDS",
    "select_split",
    "sequence_split",
    "frame_split",
]

SEGMENT_KINDS = ("general", "pure_rotation")


def require_root(root: str | Path, name: str, layout: str) -> Path:
    """``root`` as a Path, or FileNotFoundError naming it and the layout the loader expects."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{name} root {root} does not exist or is not a folder; expected {layout}")
    return root


# ----------------------------------------------------------------------------------------------
# Base classes
# ----------------------------------------------------------------------------------------------


@dataclass(eq=False)
class Frame:
    """One stored frame: its files, pose and (if it differs from the sequence's) intrinsics.

    Attributes:
        id: frame id within its sequence (the second part of the key).
        rgb: colour image path.
        depth: depth file path, or None.
        T_wc: (4, 4) float64 camera-to-world pose, or None (no pose / invalid pose).
        extra: loader-specific data (e.g. a velodyne file).
    """

    id: str
    rgb: Path
    depth: Path | None = None
    T_wc: np.ndarray | None = None
    extra: dict = field(default_factory=dict)


@dataclass(eq=False)
class Sequence:
    """Frames of one recording in stored order, with the intrinsics K (3, 3) at the native colour size."""

    name: str
    frames: list[Frame]
    K: np.ndarray
    extra: dict = field(default_factory=dict)


class UnreadableDatasetError(UserError, RuntimeError):
    """Every item of a dataset is unreadable: nothing is left to skip to."""


class SkippingDataset(Dataset):
    """Base of every loader: ``samples``, ``skipped`` and the skip-unreadable policy of the module docstring.

    Subclasses fill ``self.samples`` with (key, target path, source paths) and implement ``_load(i)``,
    which raises :class:`UnreadableFileError` for a bad file.
    """

    samples: list[tuple[str, Path, tuple[Path, ...]]]

    def __init__(self):
        self.skipped = 0
        self._bad: set[int] = set()

    def __len__(self) -> int:
        return len(self.samples)

    def _load(self, i: int) -> dict:
        raise NotImplementedError

    def __getitem__(self, index: int) -> dict:
        n = len(self.samples)
        if not -n <= index < n:
            raise IndexError(f"index {index} out of range for a dataset of {n} items")
        for step in range(n):
            i = (index + step) % n
            if i in self._bad:
                continue
            try:
                return self._load(i)
            except UnreadableFileError as e:
                self._bad.add(i)
                self.skipped += 1
                log.warning("skipping item %s (%d skipped so far): %s", self.samples[i][0], self.skipped, e)
        raise UnreadableDatasetError(f"every one of the {n} items of this {type(self).__name__} is unreadable "
                                     "(the warnings above name each file and why); repair or replace the frames")


def check_size(size) -> tuple[int, int] | None:
    if size is None:
        return None
    if len(size) != 2 or any(int(s) != s or s <= 0 for s in size):
        raise ValueError(f"size must be (H, W) of positive ints or None, got {size!r}")
    return int(size[0]), int(size[1])


class SequenceDataset(SkippingDataset):
    """Target/source frame tuples from a list of :class:`Sequence` (see the module docstring).

    Subclasses parse their layout into sequences and may override ``_read_rgb`` and ``_read_depth``.

    Args:
        sequences: the parsed recordings.
        size: training resolution (H, W), or None for each frame's native size.
        offsets: source frame offsets, in stored frames, relative to the target.
        keep: keys to keep (all others are excluded), or None for all.
        has_poses: items carry ``T_src_tgt``; frames without a pose cannot be part of an item.
        has_depth: items carry ``depth_tgt``.
        where: root path, for error messages.
        split: None (every frame), "train" (the first frames of each sequence) or "val" (the last);
            see :func:`frame_split`.
        val_fraction: share of each sequence's frames that "val" takes.
        val_gap: frames between the two parts, -1 for the largest |offset|.
    """

    depth_units_per_metre = 1000.0
    # Set True to also yield ``depths_src`` (S, 1, H, W): the evaluation's occlusion test needs it.
    with_source_depth = False

    def __init__(
        self,
        sequences: list[Sequence],
        size=None,
        offsets: Seq[int] = (-1, 1),
        keep: Iterable[str] | None = None,
        has_poses: bool = False,
        has_depth: bool = True,
        where: str | Path = "",
        split: str | None = None,
        val_fraction: float = 0.2,
        val_gap: int = -1,
    ):
        super().__init__()
        self.size = check_size(size)
        if any(not isinstance(o, (int, np.integer)) or isinstance(o, bool) for o in offsets):
            raise ValueError(f"offsets must be ints, got {offsets!r}")
        self.offsets = tuple(int(o) for o in offsets)
        self.sequences = sequences
        self.has_poses = has_poses
        self.has_depth = has_depth
        self.split = split
        self._index: list[tuple[int, int, tuple[int, ...]]] = []
        for si, seq in enumerate(sequences):
            part = frame_split(len(seq.frames), self.offsets, split, val_fraction, val_gap, seq.name)
            for t in part:
                src = tuple(t + o for o in self.offsets)
                if any(s not in part for s in src):
                    continue
                if has_poses and any(seq.frames[j].T_wc is None for j in (t, *src)):
                    continue
                self._index.append((si, t, src))
        self.samples = [
            (f"{sequences[si].name}/{sequences[si].frames[t].id}", sequences[si].frames[t].rgb,
             tuple(sequences[si].frames[j].rgb for j in src))
            for si, t, src in self._index
        ]
        if keep is not None:
            keep = set(keep)
            pairs = [(ix, s) for ix, s in zip(self._index, self.samples) if s[0] in keep]
            self._index = [p[0] for p in pairs]
            self.samples = [p[1] for p in pairs]
        if not self.samples:
            raise ValueError(
                f"{type(self).__name__} at {where}: no items ({len(sequences)} sequences, "
                f"{sum(len(s.frames) for s in sequences)} frames, offsets {self.offsets}"
                f"{', keep filter applied' if keep is not None else ''}"
                f"{', frames need a valid pose' if has_poses else ''}"
                f"{f', split {split!r}' if split is not None else ''}); an item needs a target and every source "
                f"frame in one sequence: use smaller offsets or more frames"
            )
        self.keys = [s[0] for s in self.samples]

    # Hooks --------------------------------------------------------------------------------------

    def _read_rgb(self, seq: Sequence, frame: Frame, size) -> tuple[np.ndarray, np.ndarray]:
        """(image (H, W, 3) float32 at ``size`` or native, K (3, 3) float64 of that image)."""
        img = read_rgb(frame.rgb)
        hw0 = img.shape[:2]
        if size is None:
            return img, seq.K
        return resize_image(img, size), scale_intrinsics(seq.K, hw0, size)

    def _read_depth(self, seq: Sequence, frame: Frame, hw, K: np.ndarray) -> np.ndarray:
        """(H, W) float32 metres at the image size ``hw`` (whose intrinsics are ``K``), 0 = invalid."""
        depth = read_depth_png(frame.depth, self.depth_units_per_metre)
        return resize_depth_nearest(depth, hw)

    # Loading ------------------------------------------------------------------------------------

    def _load(self, i: int) -> dict:
        si, t, src = self._index[i]
        seq = self.sequences[si]
        ft = seq.frames[t]
        img, K = self._read_rgb(seq, ft, self.size)
        hw = img.shape[:2]
        srcs = []
        for j in src:
            s_img, _ = self._read_rgb(seq, seq.frames[j], hw)
            srcs.append(s_img)
        to_chw = lambda a: torch.from_numpy(np.ascontiguousarray(a.transpose(2, 0, 1)))  # noqa: E731
        item = {
            "key": self.samples[i][0],
            "image_tgt": to_chw(img),
            "images_src": torch.stack([to_chw(a) for a in srcs]) if srcs else torch.zeros(0, 3, *hw),
            "K": torch.from_numpy(np.asarray(K, dtype=np.float32)),
        }
        if self.has_depth:
            depth = self._read_depth(seq, ft, hw, K)
            item["depth_tgt"] = torch.from_numpy(np.ascontiguousarray(depth, np.float32))[None]
            if self.with_source_depth and src:
                item["depths_src"] = torch.stack([
                    torch.from_numpy(np.ascontiguousarray(self._read_depth(seq, seq.frames[j], hw, K), np.float32))[None]
                    for j in src])
        if self.has_poses:
            T = np.stack([relative_pose(seq.frames[j].T_wc, ft.T_wc) for j in src]) if src else np.zeros((0, 4, 4))
            item["T_src_tgt"] = torch.from_numpy(T.astype(np.float32))
        return item


# ----------------------------------------------------------------------------------------------
# The project's synthetic format
# ----------------------------------------------------------------------------------------------

SYNTHETIC_LAYOUT = (
    "ROOT/<seq>/{rgb/000000.png (8-bit RGB), depth/000000.png (uint16 mm, 0 = invalid), "
    "poses.txt (16 numbers per line: 4x4 camera-to-world, row-major), intrinsics.txt (3x3), "
    "segments.txt (lines 'first last general|pure_rotation')} and optionally ROOT/splits.txt "
    "(lines '<seq> train|val')"
)


def _read_numbers(path: Path, per_line: int, where: str) -> np.ndarray:
    """Lines of ``per_line`` numbers (blank and '#' lines ignored) as (N, per_line) float64."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise FileNotFoundError(f"{where}: {path} is missing") from None
    rows = []
    for ln, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            raise ValueError(f"{path}:{ln}: expected {per_line} numbers, got {line!r}") from None
        if len(vals) != per_line:
            raise ValueError(f"{path}:{ln}: expected {per_line} numbers, got {len(vals)}")
        rows.append(vals)
    return np.array(rows, dtype=np.float64).reshape(-1, per_line)


def read_segments(path: Path, n_frames: int) -> list[tuple[int, int, str]]:
    """``segments.txt`` lines 'first last kind' (inclusive frame range) -> list of (first, last, kind)."""
    segs = []
    for ln, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 3 or not parts[0].isdigit() or not parts[1].isdigit() or parts[2] not in SEGMENT_KINDS:
            raise ValueError(f"{path}:{ln}: expected 'first_frame last_frame {'|'.join(SEGMENT_KINDS)}', got {line!r}")
        a, b = int(parts[0]), int(parts[1])
        if not a <= b < n_frames:
            raise ValueError(f"{path}:{ln}: frame range {a}..{b} outside 0..{n_frames - 1}")
        segs.append((a, b, parts[2]))
    return segs


class SyntheticSequences(SequenceDataset):
    """The project's synthetic videos (layout: :data:`SYNTHETIC_LAYOUT`), with depth and poses.

    A sequence is a sub-folder of ``root`` holding ``poses.txt``. Frame i is ``rgb/{i:06d}.png``
    for every line i of ``poses.txt``; a missing image is an unreadable frame (skipped when loaded),
    so offsets never silently bridge a gap. ``segments`` keeps each sequence's segment list and
    :meth:`frame_kind` the kind of a frame; frames outside every segment (or a sequence without
    ``segments.txt``) are "general".

    Args:
        root: dataset folder.
        size: training (H, W), or None for native.
        offsets: source offsets in frames (default (-1, 1)).
        split: None (every sequence), "train" or "val" (needs ``ROOT/splits.txt``).
        keep: keys to keep, or None.
    """

    def __init__(self, root, size=None, offsets=(-1, 1), split: str | None = None, keep=None):
        root = require_root(root, "synthetic dataset", SYNTHETIC_LAYOUT)
        names = sorted(d.name for d in root.iterdir() if (d / "poses.txt").is_file())
        if not names:
            raise ValueError(
                f"synthetic dataset root {root} holds no sequence folder with poses.txt; expected {SYNTHETIC_LAYOUT}"
            )
        names = select_split(root, names, split)
        self.root = root
        self.segments: dict[str, list[tuple[int, int, str]]] = {}
        self._kinds: dict[str, list[str]] = {}
        sequences = []
        for name in names:
            d = root / name
            K = check_intrinsics(_read_numbers(d / "intrinsics.txt", 3, f"sequence {name}"), str(d / "intrinsics.txt"))
            poses = _read_numbers(d / "poses.txt", 16, f"sequence {name}").reshape(-1, 4, 4)
            frames = [
                Frame(f"{i:06d}", d / "rgb" / f"{i:06d}.png", d / "depth" / f"{i:06d}.png",
                      check_pose(T, f"{d / 'poses.txt'} line {i + 1}"))
                for i, T in enumerate(poses)
            ]
            seg_file = d / "segments.txt"
            if seg_file.is_file():
                self.segments[name] = read_segments(seg_file, len(frames))
            else:
                log.warning("%s is missing: every frame of %s counts as 'general'", seg_file, name)
                self.segments[name] = []
            sequences.append(Sequence(name, frames, K))
        super().__init__(sequences, size, offsets, keep, has_poses=True, has_depth=True, where=root)

    def frame_kinds(self, name: str) -> list[str]:
        """Segment kind of every frame of sequence ``name``, in frame order."""
        if name not in self._kinds:
            n = len(next(s for s in self.sequences if s.name == name).frames)
            kinds = ["general"] * n
            for a, b, kind in self.segments[name]:
                kinds[a : b + 1] = [kind] * (b - a + 1)
            self._kinds[name] = kinds
        return self._kinds[name]

    def frame_kind(self, key: str) -> str:
        """Segment kind of the frame named by ``key`` ("<seq>/<frame id>")."""
        name, fid = key.rsplit("/", 1)
        return self.frame_kinds(name)[int(fid)]
