"""Write one sequence of any loader as a plain video folder (``data/video.py``): frames, intrinsics, depth.

    python -m data.export_frames --dataset tum --root ../shared/data/tum_fr1_xyz --out /tmp/tum_frames

writes ``OUT/000000.png ...`` (8-bit RGB, every stored frame of the sequence in order, at the loader's
native size or ``--height``/``--width``), ``OUT/intrinsics.txt`` (the 3x3 matrix, then 'width height')
and, where the dataset has depth, ``OUT/depth/000000.png ...`` (uint16 millimetres, 0 = invalid; depths
past 65.535 m become 0). Poses are not written: the folder is what a user's own video looks like.
"""
from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

from cli import ArgumentParser, blame_user, entry_point
from data.image_io import UnreadableFileError
from data.progress import progress
from data.registry import DATASETS, build_dataset
from data.sequences import SequenceDataset, check_size
from data.video import FRAME_SUFFIXES

__all__ = ["export_frames", "main"]

PNG_FAST = [cv2.IMWRITE_PNG_COMPRESSION, 1]  # lossless all the same, and faster to write than the default 3


def export_frames(kind: str, root: str | Path, out: str | Path, sequence: str | None = None, size=None,
                  show_progress: bool = True) -> Path:
    """Write sequence ``sequence`` of dataset ``kind`` at ``root`` as a video folder ``out``.

    Args:
        kind: a key of :data:`data.registry.DATASETS` whose loader is a sequence dataset.
        root: the dataset folder.
        out: the folder to write; it must hold no frames yet.
        sequence: the sequence's name; None for the only one.
        size: (H, W) to write at, or None for the loader's native size.
        show_progress: draw a progress bar.

    Returns:
        ``out``.
    """
    size = check_size(size)
    ds = build_dataset(kind, root, **({} if kind == "nyu_labeled" else {"offsets": ()}))
    if not isinstance(ds, SequenceDataset):
        raise ValueError(f"--dataset {kind} is not a video dataset (no sequences to export); use one of "
                         f"{sorted(k for k, c in DATASETS.items() if issubclass(c, SequenceDataset))}")
    names = [s.name for s in ds.sequences]
    if sequence is None and len(names) > 1:
        raise ValueError(f"--root {root} holds {len(names)} sequences {names}: choose one with --sequence")
    if sequence is not None and sequence not in names:
        raise ValueError(f"--sequence {sequence!r} is not in --root {root}; its sequences: {names}")
    seq = ds.sequences[names.index(sequence) if sequence is not None else 0]
    out = Path(out)
    if out.is_dir() and any(p.suffix.lower() in FRAME_SUFFIXES for p in out.iterdir()):
        raise ValueError(f"--out {out} already holds frames; choose an empty or new folder")
    out.mkdir(parents=True, exist_ok=True)
    if ds.has_depth:
        (out / "depth").mkdir(exist_ok=True)
    K = None
    for i, frame in enumerate(progress(seq.frames, desc=f"export {seq.name}", disable=not show_progress)):
        try:
            img, K_i = ds._read_rgb(seq, frame, size)
            depth = ds._read_depth(seq, frame, img.shape[:2], K_i) if ds.has_depth else None
        except UnreadableFileError as e:
            raise ValueError(f"cannot export frame {frame.id} of {seq.name} ({e}); a video folder has no gaps: "
                             f"export a dataset whose frames are all readable") from None
        K = K_i if K is None else K
        rgb8 = (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)
        if not cv2.imwrite(str(out / f"{i:06d}.png"), cv2.cvtColor(rgb8, cv2.COLOR_RGB2BGR), PNG_FAST):
            raise OSError(f"could not write {out / f'{i:06d}.png'}")
        if depth is not None:
            mm = np.round(depth.astype(np.float64) * 1000)
            cv2.imwrite(str(out / "depth" / f"{i:06d}.png"), np.where(mm <= 65535, mm, 0).astype(np.uint16), PNG_FAST)
    H, W = img.shape[:2]
    lines = [f"# intrinsics in pixels of the {W}x{H} frames: {kind} {root}, sequence {seq.name}"]
    lines += [" ".join(repr(float(v)) for v in row) for row in K] + [f"{W} {H}"]
    (out / "intrinsics.txt").write_text("\n".join(lines) + "\n")
    return out


@entry_point
def main(argv: list[str] | None = None) -> int:
    ap = ArgumentParser(prog="python -m data.export_frames", description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", required=True, choices=sorted(DATASETS))
    ap.add_argument("--root", required=True, type=Path)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--sequence", default=None, help="the sequence to export, where the root holds several")
    ap.add_argument("--height", type=int, default=None, help="write at this size (with --width); default native")
    ap.add_argument("--width", type=int, default=None)
    a = ap.parse_args(argv)
    if (a.height is None) != (a.width is None):
        ap.error("give both --height and --width, or neither")
    with blame_user(ValueError, OSError):  # the loaders' checks, a sequence to choose, --out not writable
        out = export_frames(a.dataset, a.root, a.out, a.sequence, (a.height, a.width) if a.height else None)
    print(f"wrote {len(list(out.glob('*.png')))} frames, intrinsics.txt{' and depth/' if (out / 'depth').is_dir() else ''}"
          f" to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
