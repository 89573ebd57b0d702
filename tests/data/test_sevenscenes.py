"""7-Scenes / 3DMatch / SUN3D loader: the real samples in ../shared/data (skipped when absent) and tiny
folders written here.

The key physical check, as for TUM (tests/data/test_real_samples.py): warping a frame into its
neighbour with the ground-truth depth, pose and intrinsics lowers the photometric error clearly below
no warp, and the inverted pose does not. On these 7-Scenes frames the rotation does most of the work
(colour and depth are not registered: data/sevenscenes.py), so the depth scale and the translation are
checked on SUN3D, whose warp must also beat the rotation alone.
"""
from __future__ import annotations

import logging

import cv2
import numpy as np
import pytest
import torch

from conftest import shared_data
from data.registry import build_dataset
from data.sequences import scale_intrinsics
from data.sevenscenes import SevenScenesDataset
from kernels.reference import bilinear_warp_ref, photometric_error_ref, rigid_flow_ref

log = logging.getLogger(__name__)
RNG = np.random.default_rng(0)


@pytest.fixture
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def warp_errors(ds, step=1):
    """Mean photometric error over the items (every ``step``-th) with no warp, the ground-truth warp,
    the inverted pose and the rotation alone, on the pixels valid for all of them."""
    sums = {k: [0.0, 0.0] for k in ("none", "gt", "inverted", "rotation")}
    for i in range(0, len(ds), step):
        it = ds[i]
        tgt, depth, K = it["image_tgt"][None], it["depth_tgt"][None], it["K"][None]
        for s in range(it["images_src"].shape[0]):
            src, T = it["images_src"][s : s + 1], it["T_src_tgt"][s : s + 1]
            R_only = T.clone()
            R_only[:, :3, 3] = 0
            flow, ok = rigid_flow_ref(depth, K, T)
            warped, inside = bilinear_warp_ref(src, flow)
            mask = (ok * inside * (depth > 0)).bool()
            cands = {"none": src, "gt": warped}
            for name, T_alt in (("inverted", torch.linalg.inv(T)), ("rotation", R_only)):
                cands[name] = bilinear_warp_ref(src, rigid_flow_ref(depth, K, T_alt)[0])[0]
            for name, w in cands.items():
                err = photometric_error_ref(tgt, w)
                sums[name][0] += float(err[mask].sum())
                sums[name][1] += float(mask.sum())
    return {k: v[0] / v[1] for k, v in sums.items()}


def test_7scenes_chess_sample(one_thread):
    root = shared_data("7scenes_chess")
    ds = SevenScenesDataset(root, size=(240, 320), offsets=(-4, 4))
    # 50 frames 150..199; +-4 leaves targets 154..195
    assert len(ds.sequences) == 1 and len(ds.sequences[0].frames) == 50 and ds.invalid_poses == 0
    assert ds.keys == [f"7scenes_chess/{n:06d}" for n in range(154, 196)]
    # fx = fy = 585, cx = 320, cy = 240 at 640x480, halved under the pixel-centre rule
    np.testing.assert_allclose(ds[0]["K"].numpy(), [[292.5, 0, 159.75], [0, 292.5, 119.75], [0, 0, 1]], rtol=1e-6)
    it = ds[3]  # target 157, sources 153 and 161
    raw = cv2.imread(str(root / "frame-000157.depth.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_allclose(it["depth_tgt"][0].numpy(), raw[1::2, 1::2] / 1000.0, rtol=1e-6)
    bgr = cv2.imread(str(root / "frame-000161.color.png"))
    half = bgr[..., ::-1].reshape(240, 2, 320, 2, 3).mean(axis=(1, 3)) / 255.0
    np.testing.assert_allclose(it["images_src"][1].numpy().transpose(1, 2, 0), half, atol=1e-5)
    pose = lambda n: np.loadtxt(root / f"frame-{n:06d}.pose.txt")  # noqa: E731
    for s, n in enumerate((153, 161)):
        np.testing.assert_allclose(it["T_src_tgt"][s].numpy(), np.linalg.inv(pose(n)) @ pose(157), atol=1e-5)
    d = it["depth_tgt"]
    assert 0.5 < float(d[d > 0].median()) < 4.0  # a desk at arm's length, in metres

    err = warp_errors(ds, step=6)
    log.warning("7-Scenes chess +-4 photometric error: %s", {k: round(v, 4) for k, v in err.items()})
    assert err["gt"] < 0.6 * err["none"], err
    assert err["inverted"] > err["none"], err


def test_sun3d_3dmatch_sample(one_thread):
    root = shared_data("sun3d_3dmatch")  # seq-01/ with frames 0, 1, 2, 116, 422; intrinsics one folder up
    ds = build_dataset("7scenes", root, size=(240, 320), offsets=(-1, 1))
    assert [s.name for s in ds.sequences] == ["seq-01"]
    # gaps are not bridged: only frame 1 has both neighbours
    assert ds.keys == ["seq-01/000001"]
    assert SevenScenesDataset(root, offsets=(1,)).keys == ["seq-01/000000", "seq-01/000001"]
    K = scale_intrinsics(np.array([[570.342205, 0, 320], [0, 570.342205, 240], [0, 0, 1]]), (480, 640), (240, 320))
    np.testing.assert_allclose(ds[0]["K"].numpy(), K, rtol=1e-6)
    err = warp_errors(ds)
    log.warning("SUN3D studyroom +-1 photometric error: %s", {k: round(v, 4) for k, v in err.items()})
    assert err["gt"] < 0.8 * err["none"], err
    assert err["gt"] < 0.8 * err["rotation"], err  # the translation, hence depth in metres, matters
    assert err["inverted"] > err["none"], err


def write_seq(d, numbers, h=6, w=8, jpg=(), intrinsics=True):
    d.mkdir(parents=True, exist_ok=True)
    if intrinsics:
        np.savetxt(d / "camera-intrinsics.txt", [[10.0, 0, 3.5], [0, 11.0, 2.5], [0, 0, 1]])
    depths = {}
    for n in numbers:
        img = RNG.integers(0, 256, (h, w, 3), dtype=np.uint8)
        assert cv2.imwrite(str(d / f"frame-{n:06d}.color.{'jpg' if n in jpg else 'png'}"), img)
        depths[n] = RNG.integers(1, 5000, (h, w)).astype(np.uint16)
        assert cv2.imwrite(str(d / f"frame-{n:06d}.depth.png"), depths[n])
        np.savetxt(d / f"frame-{n:06d}.pose.txt", np.eye(4))
    return depths


def test_invalid_depth_poses_and_layout(tmp_path):
    d = tmp_path / "scene" / "seq-01"
    depths = write_seq(d, range(6), jpg={2})
    depths[3][0, :4] = 65535  # 7-Scenes' "no reading"
    depths[3][1, :2] = 0
    assert cv2.imwrite(str(d / "frame-000003.depth.png"), depths[3])
    (d / "frame-000004.pose.txt").write_text("inf inf inf inf\n" * 4)  # 3DMatch's mark of a bad frame
    ds = SevenScenesDataset(tmp_path / "scene", offsets=(-1, 1))
    # frame 4 is pose-less: only targets 1 and 2 remain (3 and 5 would need it)
    assert ds.keys == ["seq-01/000001", "seq-01/000002"] and ds.invalid_poses == 1
    assert ds.sequences[0].frames[2].rgb.name == "frame-000002.color.jpg"
    d3 = ds._read_depth(ds.sequences[0], ds.sequences[0].frames[3], (6, 8), None)
    expect = np.where(depths[3] == 65535, 0, depths[3]) / 1000.0
    np.testing.assert_allclose(d3, expect, rtol=1e-6)
    assert (d3[0, :4] == 0).all() and (d3[1, :2] == 0).all() and (d3[2:] > 0).all()
    # a folder with the intrinsics neither in it nor above it
    write_seq(tmp_path / "bare", range(3), intrinsics=False)
    with pytest.raises(FileNotFoundError, match=r"camera-intrinsics.txt is missing .*585 0 320 / 0 585 240"):
        SevenScenesDataset(tmp_path / "bare", offsets=(-1, 1))
    (tmp_path / "bare" / "camera-intrinsics.txt").write_text("1 2 3\n")
    with pytest.raises(ValueError, match=r"camera-intrinsics.txt: expected a 3x3 matrix"):
        SevenScenesDataset(tmp_path / "bare")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="holds no frame-XXXXXX.color.png"):
        SevenScenesDataset(tmp_path / "empty")
