"""Held-out frames of the real datasets: ``split`` takes the first (train) or last (val) frames of each
sequence, with a gap between them.

The expected frame sets are written out by hand from the rule (val = the last max(round(f n), span)
frames, gap = max |offset| unless given, train = what is before the gap), not computed by the code
under test; each loader is checked to forward the split on a tiny folder in its own layout.
"""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from data.registry import build_dataset
from data.sequences import Frame, Sequence, SequenceDataset, frame_split


def fake_dataset(n, offsets, name="seq", **kwargs):
    """A SequenceDataset over ``n`` frames whose files are never read (items are formed at init)."""
    frames = [Frame(f"{i:03d}", f"/nowhere/{i:03d}.png") for i in range(n)]
    return SequenceDataset([Sequence(name, frames, np.eye(3))], offsets=offsets, has_depth=False, **kwargs)


def targets_and_sources(ds):
    """(target frame indices, every frame index an item touches) of a dataset's items."""
    targets = {t for _, t, _ in ds._index}
    touched = targets | {s for _, _, src in ds._index for s in src}
    return targets, touched


# n, offsets, val_fraction, val_gap -> train frames, val frames (by hand)
CASES = [
    # 20 frames, +-2: an item spans 5 frames; round(0.2 * 20) = 4 < 5, so val takes 5; gap 2; train 13
    (20, (-2, 2), 0.2, -1, range(0, 13), range(15, 20)),
    # the TUM sample's 37 frames at +-2 with 0.3: round(11.1) = 11 val frames, gap 2, 24 train frames
    (37, (-2, 2), 0.3, -1, range(0, 24), range(26, 37)),
    # forward-only offset 1, no gap: round(2.0) = 2 val frames (= one item's span), 8 train
    (10, (1,), 0.2, 0, range(0, 8), range(8, 10)),
    # an explicit gap of 5 frames: round(6.0) = 6 val frames
    (30, (-1, 3), 0.2, 5, range(0, 19), range(24, 30)),
    # a half rounds up: 0.25 * 10 = 2.5 -> 3 val frames, gap 1
    (10, (-1, 1), 0.25, -1, range(0, 6), range(7, 10)),
]


@pytest.mark.parametrize("n, offsets, fraction, gap, train, val", CASES)
def test_frame_split_by_hand(n, offsets, fraction, gap, train, val):
    assert frame_split(n, offsets, "train", fraction, gap) == train
    assert frame_split(n, offsets, "val", fraction, gap) == val
    assert frame_split(n, offsets, None, fraction, gap) == range(n)


@pytest.mark.parametrize("n, offsets, fraction, gap, train, val", CASES)
def test_items_stay_inside_their_part(n, offsets, fraction, gap, train, val):
    kw = dict(val_fraction=fraction, val_gap=gap)
    tr, va = fake_dataset(n, offsets, split="train", **kw), fake_dataset(n, offsets, split="val", **kw)
    lo, hi = min(0, *offsets), max(0, *offsets)
    # every target whose whole window fits in the part, and nothing else
    assert sorted(targets_and_sources(tr)[0]) == [t for t in train if t + lo >= train.start and t + hi < train.stop]
    assert sorted(targets_and_sources(va)[0]) == [t for t in val if t + lo >= val.start and t + hi < val.stop]
    tr_targets, tr_touched = targets_and_sources(tr)
    va_targets, va_touched = targets_and_sources(va)
    assert not tr_touched & va_touched
    gap_frames = max(abs(o) for o in offsets) if gap == -1 else gap
    assert min(va_touched) - max(tr_touched) > gap_frames
    # the default gap keeps every val frame out of reach of every training target's offsets, both ways
    if gap == -1:
        assert not {t + o for t in tr_targets for o in offsets} & va_touched
        assert not {t + o for t in va_targets for o in offsets} & tr_touched
    assert len(fake_dataset(n, offsets)) == n - (hi - lo)  # split=None: today's items


def test_split_keeps_keys_and_multiple_sequences():
    frames = lambda n: [Frame(f"{i:03d}", f"/nowhere/{i:03d}.png") for i in range(n)]  # noqa: E731
    seqs = [Sequence("a", frames(12), np.eye(3)), Sequence("b", frames(20), np.eye(3))]
    val = SequenceDataset(seqs, offsets=(-1, 1), has_depth=False, split="val")
    # a: round(2.4) = 2 < 3 -> the last 3 frames 9..11 (target 10); b: round(4.0) = 4 -> 16..19 (targets 17, 18)
    assert val.keys == ["a/010", "b/017", "b/018"]
    train = SequenceDataset(seqs, offsets=(-1, 1), has_depth=False, split="train")
    # a: 12 - 3 - 1 = 8 frames 0..7 (targets 1..6); b: 20 - 4 - 1 = 15 frames 0..14 (targets 1..13)
    assert train.keys == [f"a/{t:03d}" for t in range(1, 7)] + [f"b/{t:03d}" for t in range(1, 14)]


def test_split_errors():
    with pytest.raises(ValueError, match=r"sequence 'kitchen' has 8 frames, too few .*offsets \(-2, 2\).*spans 5 "
                                         r"frames, val takes the last 5 .*the gap 2 .*leaving 1 for train; lower "
                                         r"data.val_fraction or data.val_gap"):
        fake_dataset(8, (-2, 2), name="kitchen", split="train")
    assert len(fake_dataset(8, (-2, 2), name="kitchen")) == 4  # split=None still works
    for bad in (0.0, 1.0, float("nan"), -0.1):
        with pytest.raises(ValueError, match=r"val_fraction must lie in \(0, 1\)"):
            fake_dataset(20, (-1, 1), split="val", val_fraction=bad)
    for bad in (-2, 1.5, True):
        with pytest.raises(ValueError, match="val_gap must be an int >= 0, or -1"):
            fake_dataset(20, (-1, 1), split="val", val_gap=bad)
    with pytest.raises(ValueError, match=r"split must be None, 'train' or 'val', got 'test'"):
        fake_dataset(20, (-1, 1), split="test")


# ------------------------------------------------------------------------------------------------
# every real loader forwards split, val_fraction and val_gap
# ------------------------------------------------------------------------------------------------

N = 10


def _png(path, h=6, w=8, u16=False):
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.full((h, w), 1000, np.uint16) if u16 else np.full((h, w, 3), 128, np.uint8)
    assert cv2.imwrite(str(path), img)


def write_tum(root):
    root.mkdir()
    (root / "rgb.txt").write_text("".join(f"{100 + i / 30:.6f} rgb/{i}.png\n" for i in range(N)))
    (root / "depth.txt").write_text("".join(f"{100 + i / 30:.6f} depth/{i}.png\n" for i in range(N)))
    return [f"{100 + i / 30:.6f}" for i in range(N)]


def write_scannet(root):
    for sub in ("color", "depth", "pose", "intrinsic"):
        (root / sub).mkdir(parents=True)
    for name in ("intrinsic_color.txt", "intrinsic_depth.txt"):
        np.savetxt(root / "intrinsic" / name, np.diag([10.0, 10.0, 1, 1]))
    for i in range(N):
        (root / "color" / f"{i}.jpg").write_bytes(b"")
        np.savetxt(root / "pose" / f"{i}.txt", np.eye(4))
    _png(root / "depth" / "0.png", u16=True)
    return [str(i) for i in range(N)]


def write_kitti(root):
    date = root / "2011_09_26"
    (date / "2011_09_26_drive_0001_sync" / "image_02" / "data").mkdir(parents=True)
    (date / "calib_cam_to_cam.txt").write_text(f"R_rect_00: {' '.join(map(str, np.eye(3).ravel()))}\n"
                                               f"P_rect_02: 10 0 4 0 0 10 3 0 0 0 1 0\n")
    (date / "calib_velo_to_cam.txt").write_text(f"R: {' '.join(map(str, np.eye(3).ravel()))}\nT: 0 0 0\n")
    for i in range(N):
        (date / "2011_09_26_drive_0001_sync" / "image_02" / "data" / f"{i:010d}.png").write_bytes(b"")
    return [f"{i:010d}" for i in range(N)]


def write_nyu_raw(root):
    root.mkdir()
    names = [f"r-{100 + i / 30:.6f}-{i}.ppm" for i in range(N)] + [f"d-{100 + i / 30:.6f}-{i}.pgm" for i in range(N)]
    (root / "INDEX.txt").write_text("\n".join(names) + "\n")
    return [f"{100 + i / 30:.6f}" for i in range(N)]


def write_7scenes(root):
    root.mkdir()
    np.savetxt(root / "camera-intrinsics.txt", np.diag([10.0, 10.0, 1]))
    for i in range(N):
        (root / f"frame-{i:06d}.color.png").write_bytes(b"")
        np.savetxt(root / f"frame-{i:06d}.pose.txt", np.eye(4))
    return [f"{i:06d}" for i in range(N)]


def write_video(root):
    for i in range(N):
        _png(root / f"{i:04d}.png")
    (root / "intrinsics.txt").write_text("10 10 3.5 2.5\n")
    return [f"{i:04d}" for i in range(N)]


WRITERS = {"tum": write_tum, "scannet": write_scannet, "kitti": write_kitti, "nyu_raw": write_nyu_raw,
           "7scenes": write_7scenes, "video": write_video}


@pytest.mark.parametrize("kind", sorted(WRITERS))
def test_every_real_loader_forwards_the_split(tmp_path, kind):
    root = tmp_path / "seq"
    ids = WRITERS[kind](root)
    seq = "2011_09_26_drive_0001_sync" if kind == "kitti" else "seq"
    kw = dict(offsets=(-1, 1), val_fraction=0.3, val_gap=1)
    if kind == "kitti":
        kw["depth"] = False
    keys = lambda ts: [f"{seq}/{ids[t]}" for t in ts]  # noqa: E731
    # 10 frames: val = round(3.0) = 3 frames 7..9 (target 8); gap 1; train = 6 frames 0..5 (targets 1..4)
    assert build_dataset(kind, root, split="val", **kw).keys == keys([8])
    assert build_dataset(kind, root, split="train", **kw).keys == keys([1, 2, 3, 4])
    assert build_dataset(kind, root, split=None, **kw).keys == keys(range(1, 9))
