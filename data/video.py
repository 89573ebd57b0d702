"""Your own video: a plain folder of frames, or a video file, with the camera's intrinsics; no poses.

Layout (``VIDEO_LAYOUT``)::

    FOLDER/                         or    VIDEO (any file OpenCV's VideoCapture opens: .mp4, .avi, .mov)
        frame_0001.jpg ...                and in the folder holding it:
        intrinsics.txt                    intrinsics.txt
        depth/frame_0001.png  (optional)  depth/000000.png ...  (optional)

Frames: the folder's ``*.png``, ``*.jpg`` and ``*.jpeg`` files in name order, numbers compared by value
(``frame_2`` before ``frame_10``), or the frames of the video; every ``stride``-th one is kept
(``data.stride``) and ``offsets`` count the kept frames. All frames share one size. The key is
``<folder name>/<frame file stem>``, for a video ``<file stem>/<frame number in the video, 6 digits>``.

``intrinsics.txt``, in pixels for OpenCV's pinhole camera (``#`` starts a comment)::

    fx 0 cx        or    fx fy cx cy
    0 fy cy              width height    (optional, as on the left)
    0 0 1
    width height   (optional: the image size the intrinsics belong to; default the frames' size)

Intrinsics for another size of the frames' aspect ratio (within 1%) are scaled to the frames
(:func:`data.sequences.scale_intrinsics`); another aspect ratio (a crop) is an error, and so is a
principal point outside the frames. Without ``intrinsics.txt`` the horizontal field of view ``fov_deg``
(``data.fov_deg``; a phone's main camera films about 65-75 degrees wide) gives a centred pinhole:
fx = fy = (W / 2) / tan(fov / 2), cx = (W - 1) / 2, cy = (H - 1) / 2. With neither, an error names both.

``depth/`` (optional, used only for scoring): a uint16 PNG in millimetres (0 = invalid) per frame,
registered to it, named ``depth/<frame file stem>.png`` (for a video: the 6-digit frame number).

A video is decoded once, when the dataset is built, into memory at the dataset's size, 8 bits a channel
(H W 3 bytes a frame: 37 kB at 96x128; a 10-minute 30 fps video takes 660 MB, ``stride`` divides
that), and shared by the datasets built from the same file and settings in the process.
"""
from __future__ import annotations

import functools
import logging
import math
import re
from pathlib import Path

import cv2
import numpy as np

from data.image_io import UnreadableFileError, image_size
from data.progress import progress
from data.sequences import Frame, Sequence, SequenceDataset, check_intrinsics, check_size, resize_image, scale_intrinsics

log = logging.getLogger(__name__)

__all__ = ["VideoFrames", "VIDEO_LAYOUT", "FRAME_SUFFIXES", "natural_key", "read_video_intrinsics", "decode_video"]

VIDEO_LAYOUT = (
    "a folder of frames (*.png, *.jpg, *.jpeg in name order) with intrinsics.txt and optionally depth/<frame>.png "
    "(uint16 mm), or a video file with intrinsics.txt (and depth/<6-digit frame number>.png) beside it"
)
FRAME_SUFFIXES = (".png", ".jpg", ".jpeg")
INTRINSICS_HELP = (
    "write the camera's intrinsics there in pixels ('fx fy cx cy', or the 3x3 matrix, then a line 'width height' "
    "with the image size they belong to), or give the horizontal field of view: --set data.fov_deg=DEGREES "
    "(a phone's main camera: about 65-75)"
)


def natural_key(name: str) -> list:
    """Sort key comparing the runs of digits in ``name`` by value: frame_2 < frame_10."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def read_video_intrinsics(path: Path, hw: tuple[int, int], fov_deg: float = 0.0) -> np.ndarray:
    """The (3, 3) intrinsics of frames of size ``hw`` = (H, W) from ``intrinsics.txt`` or ``fov_deg``.

    See the module docstring for the file's format and the checks.

    Raises:
        FileNotFoundError: no file and no ``fov_deg``.
        ValueError: a malformed file, or intrinsics that do not fit the frames.
    """
    H, W = hw
    if not 0 <= fov_deg < 180:
        raise ValueError(f"fov_deg must lie in [0, 180) degrees (0 = not given), got {fov_deg!r}")
    if not path.is_file():
        if fov_deg == 0:
            raise FileNotFoundError(f"{path} is missing: {INTRINSICS_HELP}")
        f = (W / 2) / math.tan(math.radians(fov_deg) / 2)
        return np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]])
    if fov_deg:
        log.warning("%s gives the intrinsics: data.fov_deg=%g is ignored", path, fov_deg)
    rows = []
    for ln, line in enumerate(path.read_text().splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if line:
            try:
                rows.append([float(v) for v in line.split()])
            except ValueError:
                raise ValueError(f"{path}:{ln}: expected numbers, got {line!r}; {INTRINSICS_HELP}") from None
    shape = [len(r) for r in rows]
    if shape[:3] == [3, 3, 3] and len(rows) in (3, 4):
        K, rest = np.array(rows[:3]), rows[3:]
    elif shape[:1] == [4] and len(rows) in (1, 2):
        (fx, fy, cx, cy), rest = rows[0], rows[1:]
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    else:
        raise ValueError(f"{path}: expected 3 lines of 3 numbers or one line 'fx fy cx cy', then optionally "
                         f"'width height'; got lines of {shape} numbers")
    K = check_intrinsics(K, str(path))
    if rest:
        if len(rest[0]) != 2 or any(v != int(v) or v <= 0 for v in rest[0]):
            raise ValueError(f"{path}: the last line must be the image size 'width height' in pixels, got {rest[0]}")
        w0, h0 = int(rest[0][0]), int(rest[0][1])
        if (h0, w0) != (H, W):
            if abs((W / w0) / (H / h0) - 1) > 0.01:
                raise ValueError(f"{path}: intrinsics for {w0}x{h0} do not fit the {W}x{H} frames (another aspect "
                                 f"ratio: cropped?); give the intrinsics of the frames as they are")
            K = scale_intrinsics(K, (h0, w0), (H, W))
    if not (-0.5 <= K[0, 2] <= W - 0.5 and -0.5 <= K[1, 2] <= H - 0.5):
        raise ValueError(f"{path}: the principal point ({K[0, 2]:g}, {K[1, 2]:g}) lies outside the {W}x{H} frames: "
                         f"intrinsics of another image size? add a line 'width height' with the size they belong to")
    return K


@functools.lru_cache(maxsize=2)
def _decode(path: str, mtime_ns: int, stride: int, size) -> tuple[tuple[np.ndarray, ...], tuple[int, int], tuple]:
    cap = cv2.VideoCapture(path)
    if not cap.isOpened():
        raise ValueError(f"{path}: OpenCV cannot open it as a video (a format or codec its build lacks?); convert "
                         f"it to a folder of frames (e.g. ffmpeg -i VIDEO -qscale:v 2 frames/%06d.jpg) and pass that")
    announced = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    frames, numbers, hw, i = [], [], None, 0
    bar = progress(None, desc=f"decode {Path(path).name}", total=max(announced, 0) // stride or None)
    try:
        while cap.grab():
            if i % stride == 0:
                ok, bgr = cap.retrieve()
                if not ok or bgr is None:
                    raise ValueError(f"{path}: frame {i} cannot be decoded; cut the video before it or convert it")
                if hw is None:
                    hw = bgr.shape[:2]
                elif bgr.shape[:2] != hw:
                    raise ValueError(f"{path}: frame {i} is {bgr.shape[1]}x{bgr.shape[0]}, frame 0 {hw[1]}x{hw[0]}: "
                                     f"frames of one size only; convert the video to one size")
                rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                if size is not None:
                    rgb = (resize_image(rgb.astype(np.float32) / 255.0, size) * 255.0 + 0.5).astype(np.uint8)
                rgb.flags.writeable = False  # shared by every dataset of this cache entry
                frames.append(rgb)
                numbers.append(i)
                bar.update()
            i += 1
    finally:
        cap.release()
        bar.close()
    if not frames:
        raise ValueError(f"{path}: OpenCV opened it but decoded no frame; convert it (e.g. to MJPG .avi or frames)")
    if announced > 0 and i < announced:
        log.warning("%s: decoded %d of the %d frames its header announces (damaged or cut?)", path, i, announced)
    return tuple(frames), hw, tuple(numbers)


def decode_video(path: Path, stride: int = 1, size=None) -> tuple[tuple[np.ndarray, ...], tuple[int, int], tuple]:
    """Every ``stride``-th frame of a video as RGB uint8 (H, W, 3) at ``size`` (or native), read-only.

    Returns:
        (frames, native (H, W), each frame's number in the video). Cached for the file's current
        modification time, so the datasets of one run decode a video once.
    """
    return _decode(str(path), path.stat().st_mtime_ns, stride, check_size(size))


def _frame_sizes(files: list[Path]) -> tuple[int, int]:
    """The one (H, W) of ``files`` (read from their headers, after the container checks)."""
    hw = None
    for p in files:
        try:
            this = image_size(p)
        except UnreadableFileError as e:
            raise ValueError(f"{p}: unreadable frame ({e.reason}); replace or delete it") from None
        if hw is None:
            hw, first = this, p
        elif this != hw:
            raise ValueError(f"{p} is {this[1]}x{this[0]} but {first.name} is {hw[1]}x{hw[0]}: every frame must have "
                             f"one size; resize them to one size or remove the odd ones")
    return hw


class VideoFrames(SequenceDataset):
    """A user's video (layout: ``VIDEO_LAYOUT``) as one sequence, without poses.

    Args:
        root: a folder of frames or a video file.
        size: training (H, W), or None for the frames' size.
        offsets: source offsets in kept frames.
        split: None, "train" (the first frames) or "val" (the last; :func:`data.sequences.frame_split`).
        keep: keys to keep, or None.
        val_fraction, val_gap: the split's held-out share and gap (see ``frame_split``).
        stride: keep every ``stride``-th frame.
        fov_deg: horizontal field of view in degrees for the intrinsics when ``intrinsics.txt`` is
            absent; 0 = not given.
    """

    depth_units_per_metre = 1000.0

    def __init__(self, root, size=None, offsets=(-1, 1), split=None, keep=None, val_fraction: float = 0.2,
                 val_gap: int = -1, stride: int = 1, fov_deg: float = 0.0):
        root = Path(root)
        if isinstance(stride, bool) or not isinstance(stride, (int, np.integer)) or stride < 1:
            raise ValueError(f"stride must be an int >= 1, got {stride!r}")
        self._video = None
        if root.is_dir():
            folder, name = root, root.name
            files = sorted((p for p in root.iterdir() if p.is_file() and p.suffix.lower() in FRAME_SUFFIXES),
                           key=lambda p: natural_key(p.name))
            if not files:
                raise ValueError(f"video folder {root} holds no .png/.jpg/.jpeg frames; put the frames there, or pass "
                                 f"a video file; expected {VIDEO_LAYOUT}")
            stems = [p.stem for p in files]
            if len(set(stems)) != len(stems):
                twice = sorted({s for s in stems if stems.count(s) > 1})
                raise ValueError(f"video folder {root}: frames {twice} exist in two formats; keep one of each")
            files = files[::stride]
            hw = _frame_sizes(files)
            frames = [Frame(p.stem, p) for p in files]
        elif root.is_file():
            folder, name = root.parent, root.stem
            self._video, hw, numbers = decode_video(root, int(stride), size)
            frames = [Frame(f"{n:06d}", root, extra={"index": k}) for k, n in enumerate(numbers)]
        else:
            raise FileNotFoundError(f"video root {root} does not exist; expected {VIDEO_LAYOUT}")
        K = read_video_intrinsics(folder / "intrinsics.txt", hw, fov_deg)
        depth_dir = folder / "depth"
        for f in frames if depth_dir.is_dir() else ():
            f.depth = depth_dir / f"{f.id}.png"
            if not f.depth.is_file():
                raise ValueError(f"{f.depth} is missing (frame {f.id}): give every frame a depth map in {depth_dir}, "
                                 f"or remove {depth_dir} to train without scoring")
        span = max([0, *offsets]) - min([0, *offsets]) + 1
        if len(frames) < span:
            raise ValueError(f"{root}: {len(frames)} frames (stride {stride}) are too few for offsets {tuple(offsets)}, "
                             f"whose items span {span} frames; use smaller data.offsets, a smaller data.stride or more "
                             f"frames")
        self.root, self.stride, self.native_hw = root, int(stride), hw
        super().__init__([Sequence(name, frames, K)], size, offsets, keep, has_poses=False,
                         has_depth=depth_dir.is_dir(), where=root, split=split, val_fraction=val_fraction,
                         val_gap=val_gap)

    def _read_rgb(self, seq, frame, size):
        if self._video is None:
            return super()._read_rgb(seq, frame, size)
        img = self._video[frame.extra["index"]].astype(np.float32) / 255.0
        if size is not None and img.shape[:2] != tuple(size):
            img = resize_image(img, size)
        return img, scale_intrinsics(seq.K, self.native_hw, img.shape[:2])
