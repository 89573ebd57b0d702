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
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence as Seq

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from cli import UserError
from data.image_io import UnreadableFileError, read_depth_png, read_rgb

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


# ----------------------------------------------------------------------------------------------
# Geometry and resampling helpers
# ----------------------------------------------------------------------------------------------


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


def relative_pose(T_wc_src: np.ndarray, T_wc_tgt: np.ndarray) -> np.ndarray:
    """T_src_tgt = inv(T_wc_src) @ T_wc_tgt for camera-to-world poses (4, 4): X_src = T_src_tgt X_tgt."""
    return np.linalg.inv(T_wc_src) @ T_wc_tgt


def check_pose(T: np.ndarray, where: str, tol: float = 1e-3) -> np.ndarray:
    """A (4, 4) rigid transform, or ValueError naming ``where``: finite, last row 0 0 0 1, R orthonormal."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{where}: expected a 4x4 pose, got shape {T.shape}")
    if not np.isfinite(T).all():
        raise ValueError(f"{where}: pose has non-finite entries")
    if np.abs(T[3] - [0, 0, 0, 1]).max() > tol:
        raise ValueError(f"{where}: pose's last row is {T[3].tolist()}, expected [0, 0, 0, 1] (transposed?)")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > tol or np.linalg.det(R) < 0:
        raise ValueError(f"{where}: pose's rotation block is not a rotation (R^T R != I or det < 0)")
    return T


def check_intrinsics(K: np.ndarray, where: str) -> np.ndarray:
    """A (3, 3) pinhole matrix, or ValueError naming ``where``."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all():
        raise ValueError(f"{where}: expected a finite 3x3 intrinsics matrix, got shape {K.shape}")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or np.abs(K[2] - [0, 0, 1]).max() > 1e-9 or K[1, 0] != 0:
        raise ValueError(f"{where}: not a pinhole intrinsics matrix [[fx,s,cx],[0,fy,cy],[0,0,1]]: {K.tolist()}")
    return K


def read_matrix(path: Path, shape: tuple[int, int], layout: str) -> np.ndarray:
    """A whitespace-separated matrix file of ``shape`` (inf / nan allowed), or an error naming ``path``."""
    try:
        M = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path} is missing; expected {layout}") from None
    except ValueError as e:
        raise ValueError(f"{path}: not a {shape[0]}x{shape[1]} matrix of numbers ({e})") from None
    if M.shape != shape:
        raise ValueError(f"{path}: expected a {shape[0]}x{shape[1]} matrix, got shape {M.shape}")
    return M


def read_pose(path: Path, layout: str) -> np.ndarray | None:
    """A camera-to-world (4, 4) pose file; None where any entry is non-finite (ScanNet's -inf and
    3DMatch's inf / nan mark frames without a pose)."""
    T = read_matrix(path, (4, 4), layout)
    return check_pose(T, str(path)) if np.isfinite(T).all() else None


def require_root(root: str | Path, name: str, layout: str) -> Path:
    """``root`` as a Path, or FileNotFoundError naming it and the layout the loader expects."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{name} root {root} does not exist or is not a folder; expected {layout}")
    return root


def check_split(split) -> str | None:
    """``split`` if it is None, "train" or "val", else ValueError."""
    if split not in (None, "train", "val"):
        raise ValueError(f"split must be None, 'train' or 'val', got {split!r}")
    return split


def select_split(root: Path, names: list[str], split: str | None) -> list[str]:
    """The sequence ``names`` of ``split`` per ``root/splits.txt`` (lines '<sequence> train|val').

    ``split=None`` keeps every name. A requested split without the file, a file naming unknown
    sequences, or an empty split is a clear error (training on an unintended split would not be).
    """
    if check_split(split) is None:
        return names
    split_file = root / "splits.txt"
    if not split_file.is_file():
        raise FileNotFoundError(
            f"split={split!r} needs {split_file} with lines '<sequence> train|val' (sequences here: "
            f"{names[:5]}{' ...' if len(names) > 5 else ''}); it is missing"
        )
    splits = read_splits(split_file)
    unknown = sorted(set(splits) - set(names))
    if unknown:
        raise ValueError(f"{split_file} names sequences that are not in {root}: {unknown}")
    chosen = [n for n in names if splits.get(n) == split]
    if not chosen:
        raise ValueError(f"{split_file} lists no {split!r} sequence")
    return chosen


def sequence_split(root: Path, names: list[str], split: str | None) -> tuple[list[str], str | None]:
    """How a real dataset's ``split`` applies: (sequence names to load, split left for the frames).

    With ``root/splits.txt`` whole sequences are held out (:func:`select_split`) and every frame of a
    chosen sequence is used; without it every sequence is split by frames (:func:`frame_split`).
    """
    if check_split(split) is not None and (root / "splits.txt").is_file():
        return select_split(root, names, split), None
    return names, split


def frame_split(n: int, offsets: Seq[int], split: str | None, val_fraction: float = 0.2, val_gap: int = -1,
                name: str = "") -> range:
    """The frames of a sequence of ``n`` stored frames that ``split`` uses.

    An item spans ``w = max([0, *offsets]) - min([0, *offsets]) + 1`` frames. "val" is the last
    ``n_val = max(floor(val_fraction n + 1/2), w)`` frames, "train" the first ``n - n_val - gap`` frames, with
    ``gap = val_gap``, or ``max |offset|`` when ``val_gap`` is -1: then every validation frame is more
    than ``max |offset|`` frames from every training frame, so no frame of one part could be a source
    of a target in the other.

    Args:
        n: frames in the sequence.
        offsets: source offsets of the items.
        split: None (``range(n)``), "train" or "val".
        val_fraction: share of the frames held out, in (0, 1).
        val_gap: frames between the parts used by neither, or -1 for the largest |offset|.
        name: the sequence, for the error message.

    Returns:
        The frame indices of the part.

    Raises:
        ValueError: a bad argument, or a sequence too short for both parts.
    """
    if check_split(split) is None:
        return range(n)
    if not 0 < val_fraction < 1:
        raise ValueError(f"val_fraction must lie in (0, 1), got {val_fraction!r}")
    if isinstance(val_gap, bool) or not isinstance(val_gap, (int, np.integer)) or val_gap < -1:
        raise ValueError(f"val_gap must be an int >= 0, or -1 for the largest |offset|, got {val_gap!r}")
    offsets = tuple(offsets)
    w = max([0, *offsets]) - min([0, *offsets]) + 1
    gap = max((abs(o) for o in offsets), default=0) if val_gap == -1 else int(val_gap)
    n_val = max(int(val_fraction * n + 0.5), w)
    n_train = n - n_val - gap
    if n_train < w:
        raise ValueError(
            f"sequence {name!r} has {n} frames, too few for a train and a val part with offsets {offsets}: "
            f"an item spans {w} frames, val takes the last {n_val} (val_fraction {val_fraction}, at least one item), "
            f"the gap {gap} (val_gap {val_gap}), leaving {max(n_train, 0)} for train; lower data.val_fraction or "
            f"data.val_gap, use smaller offsets, or pass split=None"
        )
    return range(0, n_train) if split == "train" else range(n - n_val, n)


def read_splits(path: Path) -> dict[str, str]:
    """``splits.txt`` lines '<sequence> train|val' -> {sequence: split}."""
    out = {}
    for ln, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 2 or parts[1] not in ("train", "val"):
            raise ValueError(f"{path}:{ln}: expected '<sequence> train|val', got {line!r}")
        out[parts[0]] = parts[1]
    return out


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
