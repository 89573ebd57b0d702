"""Dataset loaders, part 1: intrinsics scaling and resampling, image_io, the synthetic format and
the registry, on tiny folders written here in each format's exact on-disk layout.

Every value is checked against an independent computation: hand-derived geometry, block means,
explicit pinhole projection. The public datasets' formats (NYU, ScanNet, KITTI, TUM) are in
test_loaders_public.py; the shared writers in loader_support.py.
"""
from __future__ import annotations

import logging

import cv2
import numpy as np
import pytest
import torch
from loader_support import RNG, block_mean, rand_rgb, rigid, rot, truncate, write_rgb_png, write_u16_png

from data.image_io import UnreadableFileError, read_image, read_pnm, read_rgb
from data.registry import DATASETS, build_dataset
from data.sequences import SyntheticSequences, resize_depth_nearest, resize_image, scale_intrinsics


# ------------------------------------------------------------------------------------------------
# intrinsics scaling and resampling
# ------------------------------------------------------------------------------------------------


def test_scale_intrinsics_maps_projections_by_the_pixel_centre_rule():
    K = np.array([[100.0, 0.3, 31.7], [0, 90.0, 23.2], [0, 0, 1]])
    X = RNG.normal(size=(3, 20)) + [[0], [0], [5]]
    p = K @ X
    p = p[:2] / p[2]
    for to in [(24, 32), (96, 128), (30, 50)]:
        sy, sx = to[0] / 48, to[1] / 64
        Ks = scale_intrinsics(K, (48, 64), to)
        q = Ks @ X
        q = q[:2] / q[2]
        np.testing.assert_allclose(q[0], (p[0] + 0.5) * sx - 0.5, atol=1e-9)
        np.testing.assert_allclose(q[1], (p[1] + 0.5) * sy - 0.5, atol=1e-9)
        # torch, batched and 3x4 projection matrices follow the same formula
        Kt = scale_intrinsics(torch.tensor(K)[None].repeat(2, 1, 1), (48, 64), to)
        np.testing.assert_allclose(Kt[1].numpy(), Ks, atol=1e-12)
        P = np.concatenate([K, [[3.0], [2.0], [0.1]]], 1)
        Xh = np.vstack([X, np.ones((1, 20))])
        pp = P @ Xh
        qq = scale_intrinsics(P, (48, 64), to) @ Xh
        np.testing.assert_allclose(qq[0] / qq[2], (pp[0] / pp[2] + 0.5) * sx - 0.5, atol=1e-9)


def test_resize_image_agrees_with_scaled_intrinsics_on_a_blob():
    """A blob's centroid moves as cx does: the image resize and the K formula share one convention."""
    H, W, x0, y0 = 64, 96, 40.3, 21.7
    y, x = np.mgrid[0:H, 0:W]
    img = np.exp(-((x - x0) ** 2 + (y - y0) ** 2) / (2 * 3.0**2)).astype(np.float32)[..., None].repeat(3, 2)
    K = np.array([[50.0, 0, x0], [0, 50.0, y0], [0, 0, 1]])  # principal point on the blob
    for to in [(32, 48), (16, 24)]:
        small = resize_image(img, to)[..., 0].astype(np.float64)
        np.testing.assert_allclose(small, block_mean(img, H // to[0])[..., 0], atol=1e-6)
        yy, xx = np.mgrid[0 : to[0], 0 : to[1]]
        cx, cy = (small * xx).sum() / small.sum(), (small * yy).sum() / small.sum()
        Ks = scale_intrinsics(K, (H, W), to)
        assert abs(cx - Ks[0, 2]) < 1e-3 and abs(cy - Ks[1, 2]) < 1e-3


def test_resize_depth_nearest_never_blends():
    d = RNG.uniform(1, 5, (12, 16)).astype(np.float32)
    d[RNG.random((12, 16)) < 0.3] = 0
    np.testing.assert_array_equal(resize_depth_nearest(d, (6, 8)), d[1::2, 1::2])
    np.testing.assert_array_equal(resize_depth_nearest(d, (36, 48)), d.repeat(3, 0).repeat(3, 1))
    odd = resize_depth_nearest(d, (5, 7))
    assert set(odd.ravel()) <= set(d.ravel())


# ------------------------------------------------------------------------------------------------
# image_io
# ------------------------------------------------------------------------------------------------


def test_image_io_reads_and_refuses_damaged_files(tmp_path):
    img = rand_rgb(20, 30)
    write_rgb_png(tmp_path / "a.png", img)
    np.testing.assert_array_equal(read_image(tmp_path / "a.png"), img)
    np.testing.assert_allclose(read_rgb(tmp_path / "a.png"), img / 255.0, atol=1e-7)
    assert cv2.imwrite(str(tmp_path / "a.jpg"), img[..., ::-1])
    assert read_image(tmp_path / "a.jpg").shape == (20, 30, 3)
    for name in ["a.png", "a.jpg"]:
        bad = tmp_path / f"bad_{name}"
        bad.write_bytes((tmp_path / name).read_bytes()[:-40])
        with pytest.raises(UnreadableFileError, match="truncated"):
            read_image(bad)
    flipped = bytearray((tmp_path / "a.png").read_bytes())
    flipped[60] ^= 0xFF
    (tmp_path / "flip.png").write_bytes(bytes(flipped))
    with pytest.raises(UnreadableFileError, match="CRC"):
        read_image(tmp_path / "flip.png")
    with pytest.raises(UnreadableFileError, match="does not exist"):
        read_image(tmp_path / "missing.png")
    # PGM 16-bit is big-endian by the Netpbm spec; a comment in the header is allowed
    v = RNG.integers(0, 2048, (4, 5)).astype(np.uint16)
    (tmp_path / "d.pgm").write_bytes(b"P5\n# kinect\n5 4\n65535\n" + v.astype(">u2").tobytes())
    np.testing.assert_array_equal(read_pnm(tmp_path / "d.pgm"), v)
    (tmp_path / "short.pgm").write_bytes(b"P5\n5 4\n65535\n" + v.astype(">u2").tobytes()[:-2])
    with pytest.raises(UnreadableFileError, match="truncated PNM"):
        read_pnm(tmp_path / "short.pgm")


# ------------------------------------------------------------------------------------------------
# synthetic format
# ------------------------------------------------------------------------------------------------

SYN_K = np.array([[20.0, 0, 7.5], [0, 21.0, 5.5], [0, 0, 1]])


def write_synthetic(root, n_seq=2, n=5, h=12, w=16, poses=None, splits=True):
    truth = {}
    for s in range(n_seq):
        d = root / f"seq_{s:03d}"
        T = poses if poses is not None else [rigid(rot(1, 3 * i) @ rot(0, i), [0.1 * i, 0.02 * i, 0]) for i in range(n)]
        rgb = [rand_rgb(h, w) for _ in range(n)]
        dep = [RNG.integers(0, 9000, (h, w)).astype(np.uint16) for _ in range(n)]
        for i in range(n):
            write_rgb_png(d / "rgb" / f"{i:06d}.png", rgb[i])
            write_u16_png(d / "depth" / f"{i:06d}.png", dep[i])
        (d / "poses.txt").write_text("".join(" ".join(f"{v:.12g}" for v in Ti.ravel()) + "\n" for Ti in T))
        np.savetxt(d / "intrinsics.txt", SYN_K)
        (d / "segments.txt").write_text(f"0 1 general\n2 {n - 1} pure_rotation\n")
        truth[d.name] = (rgb, dep, T)
    if splits:
        (root / "splits.txt").write_text("".join(f"seq_{s:03d} {'train' if s == 0 else 'val'}\n" for s in range(n_seq)))
    return truth


def test_synthetic_values_at_native_and_training_size(tmp_path):
    truth = write_synthetic(tmp_path)
    ds = SyntheticSequences(tmp_path, size=None, offsets=(-1, 1))
    assert len(ds) == 2 * 3 and ds.samples[0][0] == "seq_000/000001"
    assert ds.samples[0][2] == (tmp_path / "seq_000/rgb/000000.png", tmp_path / "seq_000/rgb/000002.png")
    it = ds[4]  # seq_001, target 2, sources 1 and 3
    rgb, dep, T = truth["seq_001"]
    assert it["key"] == "seq_001/000002"
    np.testing.assert_allclose(it["image_tgt"].numpy(), rgb[2].transpose(2, 0, 1) / 255.0, atol=1e-6)
    np.testing.assert_allclose(it["images_src"][1].numpy(), rgb[3].transpose(2, 0, 1) / 255.0, atol=1e-6)
    np.testing.assert_allclose(it["depth_tgt"][0].numpy(), dep[2] / 1000.0, rtol=1e-6)
    np.testing.assert_allclose(it["K"].numpy(), SYN_K, rtol=1e-6)
    for s, j in enumerate((1, 3)):  # X_src = T_src_tgt X_tgt through the world
        X_tgt = np.array([0.3, -0.2, 2.0, 1.0])
        X_src = np.linalg.solve(T[j], T[2] @ X_tgt)
        np.testing.assert_allclose(it["T_src_tgt"][s].numpy() @ X_tgt, X_src, atol=1e-5)

    small = SyntheticSequences(tmp_path, size=(6, 8), offsets=(-1, 1))[4]
    assert small["image_tgt"].shape == (3, 6, 8) and small["images_src"].shape == (2, 3, 6, 8)
    np.testing.assert_allclose(small["image_tgt"].numpy(), block_mean(rgb[2] / 255.0, 2).transpose(2, 0, 1), atol=1e-5)
    np.testing.assert_allclose(small["depth_tgt"][0].numpy(), dep[2][1::2, 1::2] / 1000.0, rtol=1e-6)
    fx, fy, cx, cy = SYN_K[0, 0], SYN_K[1, 1], SYN_K[0, 2], SYN_K[1, 2]
    expect = [[fx / 2, 0, (cx + 0.5) / 2 - 0.5], [0, fy / 2, (cy + 0.5) / 2 - 0.5], [0, 0, 1]]
    np.testing.assert_allclose(small["K"].numpy(), expect, rtol=1e-6)
    batch = next(iter(torch.utils.data.DataLoader(SyntheticSequences(tmp_path, size=(6, 8)), batch_size=3)))
    assert batch["images_src"].shape == (3, 2, 3, 6, 8) and len(batch["key"]) == 3


def test_synthetic_pose_direction_on_a_hand_case(tmp_path):
    """Source camera 1 m to the right of the target: a point 5 m ahead of the target is at x = -1 in the source."""
    poses = [rigid(np.eye(3), [0, 0, 0]), rigid(np.eye(3), [1.0, 0, 0]), rigid(rot(1, 90), [0, 0, 0])]
    write_synthetic(tmp_path, n_seq=1, n=3, poses=poses)
    ds = SyntheticSequences(tmp_path, offsets=(1, 2))
    T = ds[0]["T_src_tgt"].numpy()
    np.testing.assert_allclose(T[0] @ [0, 0, 5, 1], [-1, 0, 5, 1], atol=1e-6)
    # Source yawed +90 deg about y (its z axis along world +x): the point ahead (world +z) is at its -x.
    np.testing.assert_allclose(T[1] @ [0, 0, 5, 1], [-5, 0, 0, 1], atol=1e-6)


def test_synthetic_splits_segments_keep(tmp_path):
    write_synthetic(tmp_path, n=6)
    train = SyntheticSequences(tmp_path, split="train")
    val = SyntheticSequences(tmp_path, split="val")
    assert {k.split("/")[0] for k in train.keys} == {"seq_000"} and {k.split("/")[0] for k in val.keys} == {"seq_001"}
    assert train.frame_kinds("seq_000") == ["general"] * 2 + ["pure_rotation"] * 4
    assert train.frame_kind("seq_000/000001") == "general" and train.frame_kind("seq_000/000003") == "pure_rotation"
    kept = SyntheticSequences(tmp_path, keep={"seq_000/000002", "seq_001/000004", "nope/1"})
    assert kept.keys == ["seq_000/000002", "seq_001/000004"] and kept[1]["key"] == "seq_001/000004"
    with pytest.raises(ValueError, match="no items"):
        SyntheticSequences(tmp_path, keep=set())
    (tmp_path / "splits.txt").unlink()
    with pytest.raises(FileNotFoundError, match="splits.txt"):
        SyntheticSequences(tmp_path, split="train")
    assert len(SyntheticSequences(tmp_path, split=None)) == 8


def test_synthetic_hostile_inputs(tmp_path, caplog):
    with pytest.raises(FileNotFoundError, match=str(tmp_path / "absent")):
        SyntheticSequences(tmp_path / "absent")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="poses.txt"):
        SyntheticSequences(tmp_path / "empty")
    root = tmp_path / "ds"
    write_synthetic(root, n_seq=1, n=5)
    poses = root / "seq_000" / "poses.txt"
    good = poses.read_text()
    lines = good.splitlines()
    poses.write_text("\n".join(lines[:2] + [" ".join(lines[2].split()[:15])] + lines[3:]))
    with pytest.raises(ValueError, match=r"poses.txt:3: expected 16 numbers"):
        SyntheticSequences(root)
    poses.write_text("\n".join(lines[:2] + [" ".join(["2"] * 16)] + lines[3:]))
    with pytest.raises(ValueError, match="line 3"):
        SyntheticSequences(root)
    poses.write_text(good)

    # A truncated frame: every item using frame 3 (targets 2, 3, 4) is skipped, counted and logged,
    # and __getitem__ returns the next valid item instead.
    root = tmp_path / "ds7"
    write_synthetic(root, n_seq=1, n=7)
    truncate(root / "seq_000" / "rgb" / "000003.png")
    ds = SyntheticSequences(root)
    assert len(ds) == 5
    with caplog.at_level(logging.WARNING, logger="data.sequences"):
        got = [ds[i]["key"] for i in range(len(ds))]
    assert got == ["seq_000/000001"] + ["seq_000/000005"] * 4
    assert ds.skipped == 3 and "000003.png" in caplog.text and "truncated PNG" in caplog.text
    with pytest.raises(IndexError):
        ds[5]
    only_bad = SyntheticSequences(root, keep={"seq_000/000003"})
    with pytest.raises(RuntimeError, match="unreadable"):
        only_bad[0]
    # a missing depth file is as unreadable as a truncated image
    (root / "seq_000" / "depth" / "000001.png").unlink()
    ds = SyntheticSequences(root)
    assert ds[0]["key"] == "seq_000/000005" and ds.skipped == 4


def test_registry_builds_every_kind(tmp_path):
    assert set(DATASETS) == {"synthetic", "nyu_raw", "nyu_labeled", "scannet", "kitti", "tum", "7scenes",
                             "video"}
    write_synthetic(tmp_path, n_seq=1, n=3)
    ds = build_dataset("synthetic", tmp_path, size=(6, 8))
    assert isinstance(ds, SyntheticSequences) and ds[0]["image_tgt"].shape == (3, 6, 8)
    with pytest.raises(ValueError, match="unknown dataset kind 'nyu'"):
        build_dataset("nyu", tmp_path)
