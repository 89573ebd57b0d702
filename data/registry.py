"""``build_dataset(kind, root, **kwargs)``: one name per supported on-disk format."""
from __future__ import annotations

from pathlib import Path

from torch.utils.data import Dataset

from data.kitti import KITTIRawDataset
from data.nyu import NYULabeledDataset, NYURawDataset
from data.scannet import ScanNetDataset
from data.sequences import SyntheticSequences
from data.sevenscenes import SevenScenesDataset
from data.tum import TUMDataset
from data.video import VideoFrames

__all__ = ["DATASETS", "build_dataset", "dataset_kwargs"]

DATASETS: dict[str, type[Dataset]] = {
    "synthetic": SyntheticSequences,
    "nyu_raw": NYURawDataset,
    "nyu_labeled": NYULabeledDataset,
    "scannet": ScanNetDataset,
    "kitti": KITTIRawDataset,
    "tum": TUMDataset,
    "7scenes": SevenScenesDataset,
    "video": VideoFrames,
}


def build_dataset(kind: str, root: str | Path, **kwargs) -> Dataset:
    """The dataset of format ``kind`` (a key of :data:`DATASETS`) at ``root``; kwargs go to its constructor.

    Common kwargs: ``size=(H, W)``, ``offsets`` (not for nyu_labeled), ``keep``; see each class.
    """
    if kind not in DATASETS:
        raise ValueError(f"unknown dataset kind {kind!r}; expected one of {sorted(DATASETS)}")
    return DATASETS[kind](root, **kwargs)


def dataset_kwargs(data, split: str | None) -> dict:
    """The kwargs a run's data settings ``data`` give dataset ``data.dataset`` beside size, offsets, keep.

    The held-out split: ``synthetic`` takes ``split`` alone (whole sequences from its
    ``splits.txt``), ``nyu_labeled`` nothing (it is a test set), every other kind ``split``,
    ``val_fraction`` and ``val_gap`` (the first / last frames of each sequence, see
    :func:`data.sequences.frame_split`, or whole sequences where the root has ``splits.txt``).
    ``video`` also takes ``stride`` and ``fov_deg``.

    Args:
        data: a ``configs.DataConfig``.
        split: "train", "val" or None.
    """
    if data.dataset == "nyu_labeled":
        return {}
    if data.dataset == "synthetic":
        return {"split": split}
    kwargs = {"split": split, "val_fraction": data.val_fraction, "val_gap": data.val_gap}
    if data.dataset == "video":
        kwargs.update(stride=data.stride, fov_deg=data.fov_deg)
    return kwargs
