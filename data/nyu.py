"""NYU Depth V2: the raw Kinect video (training) and the labeled set (the 654 test images).

Raw scenes hold ``INDEX.txt``, ``r-<timestamp>-<n>.ppm`` (RGB), ``d-<timestamp>-<n>.pgm`` (raw
depth) and ``a-*.dump`` (accelerometer, unused). As the toolbox's ``get_synched_frames_rgb``, every
RGB frame is kept and paired with the depth frame of nearest timestamp. Raw depth follows the
toolbox's ``depth_rel2depth_abs``: depth = 351.3 / (1092.5 - d), clamped to [0, 10] m (so Kinect's
2047 "no reading" becomes 0 and saturated far values 10). The toolbox's ``project_depth_map``
(registration of depth into the RGB camera, undistortion) is NOT applied: raw ``depth_tgt`` is in
the depth camera's frame, a few centimetres off the RGB view, good for rough checks only; use the
labeled set to evaluate. No poses.

PGM byte order: Netpbm says big-endian, and :func:`data.image_io.read_pnm` reads so, but the NYU
dumps hold little-endian samples (the toolbox calls ``swapbytes`` after ``imread``). Kinect disparity
has 11 bits, so with ``byte_order="auto"`` a frame whose big-endian reading exceeds 2047 while its
byte-swapped reading does not is swapped.

Intrinsics are the toolbox's RGB camera at 640x480 (:data:`NYU_INTRINSICS`).
"""
from __future__ import annotations

import json
import logging
import os
import re
from pathlib import Path

import numpy as np
import torch

from data.image_io import UnreadableFileError, read_depth_png, read_pnm, read_rgb
from data.sequences import (
    Frame,
    Sequence,
    SequenceDataset,
    SkippingDataset,
    check_size,
    require_root,
    resize_depth_nearest,
    resize_image,
    scale_intrinsics,
    sequence_split,
)
from data.tum import associate_nearest

log = logging.getLogger(__name__)

__all__ = ["NYU_INTRINSICS", "NYURawDataset", "NYULabeledDataset", "nyu_raw_depth", "read_nyu_raw_depth"]

# fx, fy, cx, cy of the NYU toolbox's camera_params.m (RGB camera, 640x480).
NYU_INTRINSICS = (5.1885790117450188e02, 5.1946961112127485e02, 3.2558244941119034e02, 2.5373616633400465e02)
NYU_HW = (480, 640)
KINECT_MAX_RAW = 2047
NYU_RAW_LAYOUT = "ROOT/<scene>/ (or ROOT itself) with INDEX.txt, r-<timestamp>-<n>.ppm, d-<timestamp>-<n>.pgm"
NYU_LABELED_LAYOUT = (
    "nyu_depth_v2_labeled.mat (+ splits.mat), or a folder with it, or an extracted folder "
    "rgb/<n>.png|jpg + depth/<n>.png (uint16 mm), optionally described by test_annotations.json"
)


def nyu_K() -> np.ndarray:
    fx, fy, cx, cy = NYU_INTRINSICS
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)


def nyu_raw_depth(depth_rel: np.ndarray) -> np.ndarray:
    """Toolbox conversion of raw Kinect values: 351.3 / (1092.5 - d) clamped to [0, 10] metres, float32."""
    with np.errstate(divide="ignore"):
        depth = 351.3 / (1092.5 - depth_rel.astype(np.float64))
    return np.clip(depth, 0.0, 10.0).astype(np.float32)


def read_nyu_raw_depth(path: Path, byte_order: str = "auto") -> np.ndarray:
    """A raw ``d-*.pgm`` as metres (H, W) float32; ``byte_order`` "auto", "big" (as stored) or "little"."""
    d = read_pnm(path)
    if d.ndim != 2 or d.dtype != np.uint16:
        raise UnreadableFileError(path, f"expected a 16-bit PGM, got shape {d.shape} dtype {d.dtype}")
    if byte_order == "little" or (
        byte_order == "auto" and d.max() > KINECT_MAX_RAW and d.byteswap().max() <= KINECT_MAX_RAW
    ):
        d = d.byteswap()
    elif byte_order not in ("auto", "big"):
        raise ValueError(f"byte_order must be 'auto', 'big' or 'little', got {byte_order!r}")
    return nyu_raw_depth(d)


_RAW_NAME = re.compile(r"^([rd])-(\d+(?:\.\d+)?)-\d+\.(ppm|pgm)$")


def _scene_files(d: Path) -> list[str]:
    index = d / "INDEX.txt"
    if index.is_file():
        return [line.strip() for line in index.read_text().splitlines() if line.strip()]
    return os.listdir(d)


def _is_scene(d: Path) -> bool:
    return d.is_dir() and ((d / "INDEX.txt").is_file() or next(d.glob("r-*.ppm"), None) is not None)


class NYURawDataset(SequenceDataset):
    """NYU Depth V2 raw video (layout: ``NYU_RAW_LAYOUT``), the paper's training data.

    Scenes are ``root`` itself or its sub-folders (one or two levels down) holding ``INDEX.txt`` or
    ``r-*.ppm`` files; the file list comes from ``INDEX.txt`` when present. Frames are the RGB
    frames in timestamp order; the frame id of a key is the RGB timestamp.

    Args:
        root: raw dataset folder or one scene folder.
        size: training (H, W), or None for 480x640.
        offsets: source offsets in RGB frames; the paper uses +-10 on the 30 Hz video.
        split: None, "train" or "val": whole scenes per ``ROOT/splits.txt`` when it exists, else the
            first / last frames of each scene (:func:`data.sequences.frame_split`).
        keep: keys to keep, or None.
        val_fraction, val_gap: the frame split's held-out share and gap (see ``frame_split``).
        depth: load ``depth_tgt`` (raw, unregistered; see the module docstring).
        byte_order: of the PGM samples, see :func:`read_nyu_raw_depth`.
    """

    def __init__(self, root, size=None, offsets=(-10, 10), split=None, keep=None, val_fraction: float = 0.2,
                 val_gap: int = -1, depth: bool = True, byte_order: str = "auto"):
        root = require_root(root, "NYU Depth V2 raw", NYU_RAW_LAYOUT)
        if byte_order not in ("auto", "big", "little"):
            raise ValueError(f"byte_order must be 'auto', 'big' or 'little', got {byte_order!r}")
        self.byte_order = byte_order
        self.root = root
        cands = [root] + sorted(root.iterdir()) + sorted(p for d in root.iterdir() if d.is_dir() for p in d.iterdir())
        scenes = [d for d in cands if _is_scene(d)]
        if not scenes:
            raise ValueError(f"NYU raw root {root} holds no scene folder; expected {NYU_RAW_LAYOUT}")
        names = [d.name for d in scenes]
        if len(set(names)) != len(names):
            raise ValueError(f"NYU raw root {root}: scene folder names repeat ({sorted(names)}); keys would clash")
        chosen, frame_part = sequence_split(root, names, split)
        scenes = [d for d in scenes if d.name in chosen]
        K = nyu_K()
        sequences = []
        for d in scenes:
            rgb, dep = [], []
            for name in _scene_files(d):
                m = _RAW_NAME.match(name)
                if m:
                    (rgb if m.group(1) == "r" else dep).append((float(m.group(2)), m.group(2), name))
            if not rgb:
                log.warning("NYU raw scene %s has no r-*.ppm frame; ignored", d)
                continue
            rgb.sort()
            dep.sort()
            if depth and not dep:
                raise ValueError(f"NYU raw scene {d} has no d-*.pgm frame (pass depth=False to load RGB only)")
            frames = []
            jd = associate_nearest(np.array([r[0] for r in rgb]), np.array([r[0] for r in dep]), np.inf)
            for (_, stamp, name), j in zip(rgb, jd):
                frames.append(Frame(stamp, d / name, d / dep[j][2] if depth else None))
            sequences.append(Sequence(d.name, frames, K))
        super().__init__(sequences, size, offsets, keep, has_poses=False, has_depth=depth, where=root,
                         split=frame_part, val_fraction=val_fraction, val_gap=val_gap)

    def _read_rgb(self, seq, frame, size):
        img = read_pnm(frame.rgb)
        if img.ndim != 3 or img.dtype != np.uint8:
            raise UnreadableFileError(frame.rgb, f"expected an 8-bit PPM, got shape {img.shape} dtype {img.dtype}")
        img = img.astype(np.float32) / 255.0
        if size is None:
            return img, seq.K
        return resize_image(img, size), scale_intrinsics(seq.K, img.shape[:2], size)

    def _read_depth(self, seq, frame, hw, K):
        return resize_depth_nearest(read_nyu_raw_depth(frame.depth, self.byte_order), hw)


def _index_of(stem: str) -> str:
    m = re.search(r"(\d+)$", stem)
    return m.group(1) if m else stem


class NYULabeledDataset(SkippingDataset):
    """NYU Depth V2 labeled images with their (in-painted) depth: image_tgt, depth_tgt, K, key.

    Sources (``root``):

    * ``nyu_depth_v2_labeled.mat`` (MATLAB v7.3 = HDF5, read with h5py; ``images`` (N, 3, 640, 480)
      uint8 and ``depths`` (N, 640, 480) metres, both stored transposed), or a folder holding it.
      ``split`` "test" (or "val", an alias: the set has no validation split) / "train" takes
      ``testNdxs`` / ``trainNdxs`` (1-based) from ``splits.mat`` beside it (read with scipy.io);
      ``indices`` (0-based) overrides; ``split=None`` takes all.
      Keys are ``nyu_labeled/<0-based index:05d>``.
    * an extracted folder: ``test_annotations.json`` (``{"files": [{"rgb", "depth", "depth_scale",
      "cam_in": [fx, fy, cx, cy]}]}``, paths resolved against the folder, falling back to their last
      two components) or else ``rgb/*`` and ``depth/*.png`` paired by the trailing number of their
      names; depth PNG uint16 / depth_scale (default 1000, millimetres). Keys ``<folder>/<rgb stem>``.
      The folder is taken whole: ``split`` does not apply.

    Intrinsics are the toolbox's (or the annotation's ``cam_in``) at 640x480, scaled to ``size``.
    """

    def __init__(self, root, size=None, split: str | None = "test", indices=None, keep=None):
        super().__init__()
        root = Path(root)
        self.size = check_size(size)
        self._h5 = None
        self._h5_pid = None
        if split == "val":  # the labeled set has no validation split; the paper evaluates on the test images
            split = "test"
        mat = root if root.suffix == ".mat" else root / "nyu_depth_v2_labeled.mat"
        if mat.is_file():
            self._init_mat(mat, split, indices)
        elif root.is_dir():
            self._init_folder(root)
        else:
            raise FileNotFoundError(f"NYU labeled source {root} does not exist; expected {NYU_LABELED_LAYOUT}")
        if keep is not None:
            keep = set(keep)
            pairs = [(e, s) for e, s in zip(self._entries, self.samples) if s[0] in keep]
            self._entries = [p[0] for p in pairs]
            self.samples = [p[1] for p in pairs]
        if not self.samples:
            raise ValueError(f"NYU labeled source {root}: no items (split {split!r}, keep filter {keep is not None})")
        self.keys = [s[0] for s in self.samples]

    def _init_mat(self, mat: Path, split, indices):
        try:
            import h5py
        except ImportError:
            raise ImportError(
                f"reading {mat} (MATLAB v7.3 / HDF5) needs h5py: `pip install h5py`, or extract it to "
                "rgb/<n>.png + depth/<n>.png (uint16 mm) and pass that folder"
            ) from None
        with h5py.File(mat, "r") as f:
            n = f["images"].shape[0]
        if indices is None and split is not None:
            if split not in ("test", "train"):
                raise ValueError(f"split must be None, 'test' or 'train', got {split!r}")
            splits = mat.parent / "splits.mat"
            try:
                import scipy.io
            except ImportError:
                raise ImportError(
                    f"split={split!r} reads {splits} with scipy.io, which is not installed: install scipy "
                    "or pass indices= (0-based image indices) explicitly"
                ) from None
            if not splits.is_file():
                raise FileNotFoundError(f"split={split!r} needs {splits} (testNdxs / trainNdxs); it is missing")
            indices = np.asarray(scipy.io.loadmat(splits)[f"{split}Ndxs"]).ravel().astype(np.int64) - 1
        idx = np.arange(n) if indices is None else np.asarray(indices, dtype=np.int64).ravel()
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            raise ValueError(f"indices must lie in [0, {n}) for {mat}, got range [{idx.min()}, {idx.max()}]")
        self._mat = mat
        self._entries = [("mat", int(i), None, None, nyu_K()) for i in idx]
        self.samples = [(f"nyu_labeled/{int(i):05d}", mat, ()) for i in idx]

    def _init_folder(self, root: Path):
        ann = root / "test_annotations.json"
        entries = []
        if ann.is_file():
            files = json.loads(ann.read_text()).get("files")
            if not isinstance(files, list):
                raise ValueError(f"{ann}: expected {{'files': [{{'rgb', 'depth', ...}}, ...]}}")

            def resolve(p: str) -> Path:
                full = root / p
                return full if full.exists() else root.joinpath(*Path(p).parts[-2:])

            for k, e in enumerate(files):
                if "rgb" not in e or "depth" not in e:
                    raise ValueError(f"{ann}: entry {k} lacks 'rgb' or 'depth'")
                fx, fy, cx, cy = e.get("cam_in", NYU_INTRINSICS)
                K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
                depth = (resolve(e["depth"]), float(e.get("depth_scale", 1000.0)))
                entries.append(("png", None, resolve(e["rgb"]), depth, K))
        else:
            rgb_dir, dep_dir = root / "rgb", root / "depth"
            if not rgb_dir.is_dir() or not dep_dir.is_dir():
                raise ValueError(f"NYU labeled folder {root} lacks rgb/ or depth/; expected {NYU_LABELED_LAYOUT}")
            depths = {_index_of(p.stem): p for p in dep_dir.iterdir() if p.suffix.lower() == ".png"}
            for p in sorted(rgb_dir.iterdir()):
                if p.suffix.lower() in (".png", ".jpg", ".jpeg") and _index_of(p.stem) in depths:
                    entries.append(("png", None, p, (depths[_index_of(p.stem)], 1000.0), nyu_K()))
        self._entries = entries
        self.samples = [(f"{root.name}/{e[2].stem}", e[2], ()) for e in entries]

    def _mat_file(self):
        # h5py handles do not survive fork: open one per process (DataLoader workers).
        if self._h5 is None or self._h5_pid != os.getpid():
            import h5py

            self._h5 = h5py.File(self._mat, "r")
            self._h5_pid = os.getpid()
        return self._h5

    def _load(self, i: int) -> dict:
        kind, idx, rgb, dep, K = self._entries[i]
        if kind == "mat":
            f = self._mat_file()
            img = np.asarray(f["images"][idx]).transpose(2, 1, 0).astype(np.float32) / 255.0
            depth = np.asarray(f["depths"][idx]).T.astype(np.float32)
        else:
            img = read_rgb(rgb)
            depth = read_depth_png(dep[0], dep[1])
        if img.shape[:2] != NYU_HW or depth.shape != NYU_HW:
            # A crop would need its own principal point: refuse rather than return wrong intrinsics.
            raise ValueError(
                f"NYU labeled item {self.samples[i][0]}: image {img.shape[:2]} / depth {depth.shape}, expected 480x640"
            )
        hw = self.size or NYU_HW
        img = resize_image(img, hw)
        depth = resize_depth_nearest(depth, hw)
        return {
            "key": self.samples[i][0],
            "image_tgt": torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1))),
            "depth_tgt": torch.from_numpy(np.ascontiguousarray(depth))[None],
            "K": torch.from_numpy(scale_intrinsics(K, NYU_HW, hw).astype(np.float32)),
        }
