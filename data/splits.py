"""Which sequences and frames a split uses: held-out sequences (``splits.txt``) or held-out frames.

Held-out frames (:func:`frame_split`): "val" takes the last frames of each sequence, "train" its
first frames, with a gap between them that neither uses; a dataset forms its items inside one part
only (target and every source), so the two never share a frame. Held-out sequences
(:func:`select_split`): ``ROOT/splits.txt`` lines '<sequence> train|val'. :func:`sequence_split`
picks between the two for a real dataset. ``split=None`` takes everything.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence as Seq

import numpy as np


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
