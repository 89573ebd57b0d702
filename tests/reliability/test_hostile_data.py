"""Hostile inputs to the datasets: a broken folder or bad arguments get a clear error, an
unreadable frame is skipped and counted.

What "a clear error" means here: ``FileNotFoundError`` / ``ValueError`` naming the file (and line)
and what was expected; an unreadable frame (missing, truncated, corrupt, wrong bit depth) is
skipped, counted in ``dataset.skipped`` and logged, never zero-filled.

The ops are in ``test_hostile_ops.py``, the command lines in ``test_hostile_cli.py``; the table of
what was tried, with the outcome of each, is in ``tests/reliability/README.md``. The ``tiny`` set
comes from ``conftest.py``.
"""
from __future__ import annotations

import logging
import shutil
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch
from reliability_support import edit_line as _edit_line


# ----------------------------------------------------------------------------------------------
# datasets


@pytest.fixture
def copy_of_tiny(tiny, tmp_path) -> Path:
    dst = tmp_path / "tiny"
    shutil.copytree(tiny, dst)
    return dst


def _syn(root, **kw):
    from data.sequences import SyntheticSequences

    return SyntheticSequences(root, size=kw.pop("size", (32, 32)), **kw)


def _png_chunks(data: bytes):
    pos = 8
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos:pos + 4])
        yield pos, data[pos + 4:pos + 8], n
        pos += 12 + n


def _flip_idat_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    pos, _, n = next(c for c in _png_chunks(bytes(data)) if c[1] == b"IDAT")
    data[pos + 8 + n // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def _write_8bit_png(path: Path) -> None:
    import cv2

    cv2.imwrite(str(path), np.zeros((48, 64), np.uint8))


DATASET_EDITS = [
    # (id, edit(root), exception, regex)
    ("root missing", lambda r: shutil.rmtree(r), FileNotFoundError, r"synthetic dataset root .*tiny does not exist"),
    ("root is a file", lambda r: (shutil.rmtree(r), r.write_text("x")), FileNotFoundError, r"does not exist or is not a folder"),
    ("root empty", lambda r: (shutil.rmtree(r), r.mkdir()), ValueError, r"holds no sequence folder with poses.txt"),
    ("intrinsics NaN", lambda r: _edit_line(r / "seq_000/intrinsics.txt", 0, "nan 0 31.5"), ValueError,
     r"seq_000/intrinsics.txt: expected a finite 3x3"),
    ("intrinsics Inf", lambda r: _edit_line(r / "seq_000/intrinsics.txt", 1, "0 inf 23.5"), ValueError,
     r"seq_000/intrinsics.txt: expected a finite 3x3"),
    ("intrinsics short row", lambda r: _edit_line(r / "seq_000/intrinsics.txt", 1, "0 51.8"), ValueError,
     r"intrinsics.txt:2: expected 3 numbers, got 2"),
    ("intrinsics negative focal", lambda r: _edit_line(r / "seq_000/intrinsics.txt", 0, "-51.8 0 31.5"), ValueError,
     r"intrinsics.txt: not a pinhole intrinsics matrix"),
    ("intrinsics missing", lambda r: (r / "seq_000/intrinsics.txt").unlink(), FileNotFoundError,
     r"sequence seq_000: .*intrinsics.txt is missing"),
    ("pose NaN", lambda r: _edit_line(r / "seq_000/poses.txt", 3, " ".join(["nan"] * 16)), ValueError,
     r"poses.txt line 4: pose has non-finite entries"),
    ("pose transposed", lambda r: _edit_line(r / "seq_000/poses.txt", 0, "1 0 0 0 0 1 0 0 0 0 1 0 1 2 3 1"), ValueError,
     r"poses.txt line 1: pose's last row .*transposed"),
    ("pose scaled", lambda r: _edit_line(r / "seq_000/poses.txt", 1, "2 0 0 0 0 2 0 0 0 0 2 0 0 0 0 1"), ValueError,
     r"poses.txt line 2: pose's rotation block is not a rotation"),
    ("pose text", lambda r: _edit_line(r / "seq_000/poses.txt", 2, "one two three"), ValueError,
     r"poses.txt:3: expected 16 numbers, got 'one two three'"),
    ("segments bad kind", lambda r: _edit_line(r / "seq_000/segments.txt", 0, "0 2 sideways"), ValueError,
     r"segments.txt:1: expected 'first_frame last_frame general\|pure_rotation'"),
    ("segments out of range", lambda r: _edit_line(r / "seq_000/segments.txt", 0, "0 99 general"), ValueError,
     r"segments.txt:1: frame range 0..99 outside 0..9"),
    ("splits.txt missing", lambda r: (r / "splits.txt").unlink(), FileNotFoundError,
     r"split='train' needs .*splits.txt .*it is missing"),
    ("splits.txt unknown sequence", lambda r: (r / "splits.txt").write_text("seq_000 train\nseq_009 val\n"), ValueError,
     r"splits.txt names sequences that are not in .*\['seq_009'\]"),
    ("splits.txt bad line", lambda r: (r / "splits.txt").write_text("seq_000 training\n"), ValueError,
     r"splits.txt:1: expected '<sequence> train\|val'"),
]


@pytest.mark.parametrize("edit, exc, pattern", [c[1:] for c in DATASET_EDITS], ids=[c[0] for c in DATASET_EDITS])
def test_dataset_rejects_a_broken_folder(copy_of_tiny, edit, exc, pattern):
    edit(copy_of_tiny)
    with pytest.raises(exc, match=pattern):
        _syn(copy_of_tiny, split="train")


@pytest.mark.parametrize("kwargs, exc, pattern", [
    ({"split": "test"}, ValueError, r"split must be None, 'train' or 'val', got 'test'"),
    ({"size": (0, 32)}, ValueError, r"size must be \(H, W\) of positive ints or None, got \(0, 32\)"),
    ({"size": (32,)}, ValueError, r"size must be \(H, W\)"),
    ({"size": (32.5, 32)}, ValueError, r"size must be \(H, W\)"),
    ({"offsets": (0.5,)}, ValueError, r"offsets must be ints, got \(0.5,\)"),
    ({"offsets": (-20, 20)}, ValueError, r"no items .*offsets \(-20, 20\)"),
    ({"keep": {"nope/000001"}}, ValueError, r"no items .*keep filter applied"),
], ids=["split test", "size 0", "size 1-D", "size float", "offsets float", "offsets too far", "keep nothing"])
def test_dataset_rejects_bad_arguments(tiny, kwargs, exc, pattern):
    with pytest.raises(exc, match=pattern):
        _syn(tiny, **kwargs)


def test_dataset_index_out_of_range(tiny):
    ds = _syn(tiny, split="train")
    with pytest.raises(IndexError, match=f"index {len(ds)} out of range for a dataset of {len(ds)} items"):
        ds[len(ds)]


BROKEN_FRAMES = [
    ("rgb truncated", "rgb", lambda p: p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2]), "truncated PNG"),
    ("rgb corrupt byte", "rgb", _flip_idat_byte, "CRC mismatch"),
    ("rgb empty file", "rgb", lambda p: p.write_bytes(b""), "bad signature"),
    ("rgb missing", "rgb", lambda p: p.unlink(), "file does not exist"),
    ("rgb is a JPEG named .png", "rgb", lambda p: p.write_bytes(b"\xff\xd8\xff\xe0" + bytes(100)), "bad signature"),
    ("depth truncated", "depth", lambda p: p.write_bytes(p.read_bytes()[:40]), "truncated PNG"),
    ("depth 8-bit", "depth", _write_8bit_png, "expected a single-channel uint16 depth image"),
]


@pytest.mark.parametrize("folder, damage, reason", [c[1:] for c in BROKEN_FRAMES], ids=[c[0] for c in BROKEN_FRAMES])
def test_unreadable_frame_is_skipped_and_counted(copy_of_tiny, folder, damage, reason, caplog):
    """Frame 4 of seq_000 is the target of item 3 and a source of items 2 and 4: those three are
    skipped (never zero-filled), counted and logged; the others load unchanged."""
    clean = _syn(copy_of_tiny, split="train")
    expected = {clean[i]["key"]: clean[i]["image_tgt"] for i in range(len(clean))}
    damage(copy_of_tiny / "seq_000" / folder / "000004.png")
    ds = _syn(copy_of_tiny, split="train")
    bad_items = {"seq_000/000003", "seq_000/000004", "seq_000/000005"} if folder == "rgb" else {"seq_000/000004"}
    with caplog.at_level(logging.WARNING, logger="data.sequences"):
        items = [ds[i] for i in range(len(ds))]
    keys = [it["key"] for it in items]
    assert not bad_items & set(keys)
    assert ds.skipped == len(bad_items), ds.skipped
    for it in items:
        assert torch.equal(it["image_tgt"], expected[it["key"]])
    logged = "\n".join(r.getMessage() for r in caplog.records)
    assert reason in logged and "000004.png" in logged and f"({len(bad_items)} skipped so far)" in logged


def test_every_frame_unreadable_is_an_error(copy_of_tiny):
    for p in (copy_of_tiny / "seq_000" / "rgb").iterdir():
        p.write_bytes(b"")
    ds = _syn(copy_of_tiny, split="train")
    with pytest.raises(RuntimeError, match=f"every one of the {len(ds)} items of this SyntheticSequences is unreadable"):
        ds[0]


@pytest.mark.parametrize("kind", ["synthetic", "tum", "nyu_raw", "nyu_labeled", "scannet", "kitti", "7scenes", "video"])
def test_every_loader_names_a_missing_root(tmp_path, kind):
    from data.registry import build_dataset

    missing = tmp_path / "no_such_folder"
    with pytest.raises(FileNotFoundError, match="no_such_folder"):
        build_dataset(kind, missing)


@pytest.mark.parametrize("kind, pattern", [
    ("synthetic", "holds no sequence folder"), ("tum", "holds no rgb.txt"), ("nyu_raw", "holds no scene folder"),
    ("nyu_labeled", "lacks rgb/ or depth/"), ("scannet", "holds no scene with color/ and pose/"),
    ("kitti", "holds no drive with image_02/data"), ("7scenes", "holds no frame-XXXXXX.color.png"),
    ("video", "holds no .png/.jpg/.jpeg frames"),
])
def test_every_loader_names_an_empty_root(tmp_path, kind, pattern):
    from data.registry import build_dataset

    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match=pattern):
        build_dataset(kind, tmp_path / "empty")


def test_registry_rejects_an_unknown_kind(tmp_path):
    from data.registry import build_dataset

    with pytest.raises(ValueError, match=r"unknown dataset kind 'nyu'; expected one of \["):
        build_dataset("nyu", tmp_path)


def test_png_reader_accepts_a_valid_file_and_checks_every_chunk(tmp_path):
    """The container check is what turns damage into a skip: a valid PNG with a recomputed CRC
    after the damage decodes (so the CRC check, not the decoder, catches the corrupt byte)."""
    from data.image_io import UnreadableFileError, read_rgb

    import cv2

    p = tmp_path / "a.png"
    cv2.imwrite(str(p), np.full((4, 5, 3), 200, np.uint8))
    assert np.allclose(read_rgb(p), 200 / 255)
    data = bytearray(p.read_bytes())
    pos, ctype, n = next(c for c in _png_chunks(bytes(data)) if c[1] == b"IDAT")
    data[pos + 8 + n - 1] ^= 0x01
    p.write_bytes(bytes(data))
    with pytest.raises(UnreadableFileError, match=r"a.png: corrupt PNG \(CRC mismatch in a b'IDAT' chunk\)"):
        read_rgb(p)
    data[pos + 8 + n:pos + 12 + n] = struct.pack(">I", zlib.crc32(bytes(data[pos + 4:pos + 8 + n])))
    p.write_bytes(bytes(data))
    try:  # a valid container around damaged pixels: decoded or refused by the decoder, never filler
        out = read_rgb(p)
        assert out.shape == (4, 5, 3)
    except UnreadableFileError as e:
        assert "could not decode" in str(e)
