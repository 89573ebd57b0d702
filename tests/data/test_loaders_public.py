"""Dataset loaders, part 2: the public datasets (NYU Depth V2 raw and labeled, ScanNet, KITTI raw,
TUM RGB-D) on tiny folders written here in each dataset's exact on-disk format.

Every value is checked against an independent computation: hand-derived geometry, block means,
explicit pinhole projection, the NYU toolbox formula applied to the written raw values. Resampling,
image_io, the synthetic format and the registry are in test_loaders.py; the shared writers in
loader_support.py.
"""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from loader_support import RNG, block_mean, rand_rgb, rigid, rot, truncate, write_rgb_png, write_u16_png

from data.kitti import KITTIRawDataset
from data.nyu import NYU_INTRINSICS, NYULabeledDataset, NYURawDataset
from data.scannet import ScanNetDataset
from data.sequences import scale_intrinsics
from data.tum import TUMDataset


# ------------------------------------------------------------------------------------------------
# NYU Depth V2
# ------------------------------------------------------------------------------------------------


def toolbox_depth(raw):
    """The toolbox's depth_rel2depth_abs, written out: 351.3 / (1092.5 - d), then > 10 -> 10, < 0 -> 0."""
    out = np.empty(raw.shape)
    for idx, d in np.ndenumerate(raw.astype(np.float64)):
        v = 351.3 / (1092.5 - d) if d != 1092.5 else np.inf
        out[idx] = 10.0 if v > 10 else (0.0 if v < 0 else v)
    return out


def write_nyu_scene(d, t_rgb, t_dep, little_endian=False):
    """Raw NYU scene: P6 PPMs, P5 PGMs (16-bit) and an INDEX.txt; returns the written rgb and raw depth."""
    d.mkdir(parents=True)
    names, rgb, raw = [], [], []
    for i, t in enumerate(t_rgb):
        img = rand_rgb(480, 640)
        name = f"r-{t:.6f}-{3000 + i}.ppm"
        (d / name).write_bytes(b"P6\n640 480\n255\n" + img.tobytes())
        names.append(name)
        rgb.append(img)
    for i, t in enumerate(t_dep):
        v = RNG.integers(400, 1100, (480, 640)).astype(np.uint16)
        v[:5, :5] = 2047  # Kinect "no reading"
        order = "<u2" if little_endian else ">u2"
        name = f"d-{t:.6f}-{5000 + i}.pgm"
        (d / name).write_bytes(b"P5\n640 480\n65535\n" + v.astype(order).tobytes())
        names.append(name)
        raw.append(v)
    (d / f"a-{t_rgb[0]:.6f}-1.dump").write_bytes(b"\0" * 16)
    names.append(f"a-{t_rgb[0]:.6f}-1.dump")
    (d / "INDEX.txt").write_text("\n".join(sorted(names)) + "\n")
    return rgb, raw


def test_nyu_raw_sync_depth_conversion_and_byte_order(tmp_path):
    t_rgb = [1300.0 + i / 30 for i in range(4)]
    t_dep = [1300.004, 1300.0 + 1 / 30 + 0.004, 1300.0 + 3 / 30 - 0.010]  # RGB 2 is nearest to depth 1
    rgb, raw = write_nyu_scene(tmp_path / "basements" / "basement_0001a", t_rgb, t_dep)
    _, raw_le = write_nyu_scene(tmp_path / "basements" / "basement_0001b", t_rgb[:3], t_dep[:2],
                                little_endian=True)
    ds = NYURawDataset(tmp_path, size=None, offsets=(-1, 1))
    assert ds.keys == [f"basement_0001a/{t_rgb[1]:.6f}", f"basement_0001a/{t_rgb[2]:.6f}",
                       f"basement_0001b/{t_rgb[1]:.6f}"]
    it = ds[1]  # RGB frame 2: depth 1 is 29.3 ms away, depth 2 23.3 ms
    expect_j = int(np.argmin([abs(t - t_rgb[2]) for t in t_dep]))
    assert expect_j == 2
    np.testing.assert_allclose(it["image_tgt"].numpy(), rgb[2].transpose(2, 0, 1) / 255.0, atol=1e-6)
    np.testing.assert_allclose(it["images_src"][0].numpy(), rgb[1].transpose(2, 0, 1) / 255.0, atol=1e-6)
    np.testing.assert_allclose(it["depth_tgt"][0].numpy(), toolbox_depth(raw[expect_j]), rtol=1e-6)
    assert float(it["depth_tgt"][0, 0, 0]) == 0.0
    fx, fy, cx, cy = NYU_INTRINSICS
    np.testing.assert_allclose(it["K"].numpy(), [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], rtol=1e-6)
    assert "T_src_tgt" not in it
    # The little-endian scene (as the real dumps are) decodes to the same formula.
    le = ds[2]
    np.testing.assert_allclose(le["depth_tgt"][0].numpy(), toolbox_depth(raw_le[1]), rtol=1e-6)
    small = NYURawDataset(tmp_path / "basements" / "basement_0001a", size=(240, 320), offsets=(-1, 1))
    K_small = scale_intrinsics(it["K"].double().numpy(), (480, 640), (240, 320))
    np.testing.assert_allclose(small[0]["K"].numpy(), K_small, rtol=1e-6)
    # RGB frame 1 pairs with depth 1 (4 ms away); nearest neighbour halves take odd rows / columns
    np.testing.assert_allclose(small[0]["depth_tgt"][0].numpy(), toolbox_depth(raw[1])[1::2, 1::2], rtol=1e-6)
    with pytest.raises(FileNotFoundError, match="NYU"):
        NYURawDataset(tmp_path / "nothing")
    # Without splits.txt a split takes the first / last frames of each scene: 4 and 3 frames are too few
    # for both parts at +-1 (data/sequences.frame_split; tests/data/test_splits.py).
    with pytest.raises(ValueError, match="sequence 'basement_0001a' has 4 frames, too few"):
        NYURawDataset(tmp_path, split="train", offsets=(-1, 1))
    (tmp_path / "splits.txt").write_text("basement_0001a train\nbasement_0001b val\n")
    assert NYURawDataset(tmp_path, split="val", offsets=(-1, 1)).keys == [f"basement_0001b/{t_rgb[1]:.6f}"]
    # A truncated PGM is skipped and counted.
    truncate(tmp_path / "basements" / "basement_0001b" / f"d-{t_dep[1]:.6f}-5001.pgm")
    bad = NYURawDataset(tmp_path / "basements" / "basement_0001b", offsets=(-1, 1))
    with pytest.raises(RuntimeError):
        bad[0]
    assert bad.skipped == 1


def test_nyu_labeled_folder_and_mat(tmp_path):
    rgb = [rand_rgb(480, 640) for _ in range(2)]
    mm = [RNG.integers(0, 10000, (480, 640)).astype(np.uint16) for _ in range(2)]
    for i in range(2):
        write_rgb_png(tmp_path / "ext" / "rgb" / f"{i:05d}.png", rgb[i])
        write_u16_png(tmp_path / "ext" / "depth" / f"{i:05d}.png", mm[i])
    ds = NYULabeledDataset(tmp_path / "ext", size=(240, 320))
    assert ds.keys == ["ext/00000", "ext/00001"] and set(ds[1]) == {"key", "image_tgt", "depth_tgt", "K"}
    np.testing.assert_allclose(ds[1]["image_tgt"].numpy(), block_mean(rgb[1] / 255.0, 2).transpose(2, 0, 1), atol=1e-5)
    np.testing.assert_allclose(ds[1]["depth_tgt"][0].numpy(), mm[1][1::2, 1::2] / 1000.0, rtol=1e-6)
    fx, fy, cx, cy = NYU_INTRINSICS
    expect_K = [[fx / 2, 0, (cx + 0.5) / 2 - 0.5], [0, fy / 2, (cy + 0.5) / 2 - 0.5], [0, 0, 1]]
    np.testing.assert_allclose(ds[1]["K"].numpy(), expect_K, rtol=1e-6)
    with pytest.raises(FileNotFoundError, match="absent"):
        NYULabeledDataset(tmp_path / "absent")

    mat = tmp_path / "nyu_depth_v2_labeled.mat"
    try:
        import h5py
    except ImportError:
        mat.write_bytes(b"\0" * 64)
        with pytest.raises(ImportError, match="pip install h5py"):
            NYULabeledDataset(mat, indices=[0])
        pytest.skip("h5py is not installed: the .mat path is checked only for its error message")
    depth_m = [m.astype(np.float32) / 1000 for m in mm]
    with h5py.File(mat, "w") as f:  # MATLAB's column-major arrays appear transposed in HDF5
        f["images"] = np.stack([im.transpose(2, 1, 0) for im in rgb])
        f["depths"] = np.stack([d.T for d in depth_m])
    ds = NYULabeledDataset(mat, indices=[1])
    np.testing.assert_allclose(ds[0]["image_tgt"].numpy(), rgb[1].transpose(2, 0, 1) / 255.0, atol=1e-6)
    np.testing.assert_allclose(ds[0]["depth_tgt"][0].numpy(), depth_m[1])
    scipy_io = pytest.importorskip("scipy.io", reason="scipy is not installed: splits.mat is not read")
    scipy_io.savemat(tmp_path / "splits.mat", {"testNdxs": np.array([[2]]), "trainNdxs": np.array([[1]])})
    assert NYULabeledDataset(tmp_path, split="test").keys == ["nyu_labeled/00001"]


# ------------------------------------------------------------------------------------------------
# ScanNet
# ------------------------------------------------------------------------------------------------


def test_scannet_colour_aligned_to_depth_camera_and_invalid_poses(tmp_path):
    d = tmp_path / "scene0000_00"
    K_d = np.array([[30.0, 0, 15.2], [0, 31.0, 11.8], [0, 0, 1]])  # depth 24x32
    K_c = np.array([[78.0, 0, 33.0], [0, 80.0, 22.5], [0, 0, 1]])  # colour 48x64, narrower field of view
    (d / "intrinsic").mkdir(parents=True)
    for name, K in [("intrinsic_depth.txt", K_d), ("intrinsic_color.txt", K_c)]:
        K4 = np.eye(4)
        K4[:3, :3] = K
        np.savetxt(d / "intrinsic" / name, K4)
    v, u = np.mgrid[0:48, 0:64]
    ramp = lambda xn, yn: np.stack([0.5 + 0.8 * xn, 0.5 + 0.8 * yn, 0.5 + 0.4 * (xn + yn)], -1)  # noqa: E731
    colour = ramp((u - K_c[0, 2]) / K_c[0, 0], (v - K_c[1, 2]) / K_c[1, 1])
    poses, depths = [], []
    for i in range(6):
        (d / "color").mkdir(exist_ok=True)
        assert cv2.imwrite(str(d / "color" / f"{i}.jpg"), (colour * 255).round().astype(np.uint8)[..., ::-1],
                           [cv2.IMWRITE_JPEG_QUALITY, 100])
        depths.append(RNG.integers(0, 5000, (24, 32)))
        write_u16_png(d / "depth" / f"{i}.png", depths[i])
        T = rigid(rot(2, 5 * i), [0.1 * i, 0, 0.05 * i])
        (d / "pose").mkdir(exist_ok=True)
        if i == 4:
            (d / "pose" / f"{i}.txt").write_text("\n".join(["-inf -inf -inf -inf"] * 4))
        else:
            np.savetxt(d / "pose" / f"{i}.txt", T)
        poses.append(T)
    ds = ScanNetDataset(tmp_path, offsets=(-1, 1))
    assert ds.keys == ["scene0000_00/1", "scene0000_00/2"] and ds.invalid_poses == 1
    it = ds[1]
    np.testing.assert_allclose(it["K"].numpy(), K_d, rtol=1e-6)
    np.testing.assert_allclose(it["depth_tgt"][0].numpy(), depths[2] / 1000.0, rtol=1e-6)
    np.testing.assert_allclose(it["T_src_tgt"][1].numpy(), np.linalg.inv(poses[3]) @ poses[2], atol=1e-5)
    for size in [None, (12, 16)]:
        it = ScanNetDataset(tmp_path, size=size, offsets=(-1, 1))[0]
        K = it["K"].double().numpy()
        H, W = it["image_tgt"].shape[1:]
        yy, xx = np.mgrid[0:H, 0:W]
        xn, yn = (xx - K[0, 2]) / K[0, 0], (yy - K[1, 2]) / K[1, 1]
        # compare where the ray falls well inside the colour image (elsewhere the border is replicated)
        uc, vc = K_c[0, 0] * xn + K_c[0, 2], K_c[1, 1] * yn + K_c[1, 2]
        inside = (uc > 2) & (uc < 61) & (vc > 2) & (vc < 45)
        err = np.abs(it["image_tgt"].numpy().transpose(1, 2, 0) - ramp(xn, yn))[inside]
        assert inside.mean() > 0.4 and err.max() < 0.02, (size, err.max())
    with pytest.raises(FileNotFoundError, match="ScanNet"):
        ScanNetDataset(tmp_path / "nope")
    (d / "pose" / "0.txt").write_text("1 2 3\n")
    with pytest.raises(ValueError, match="0.txt"):
        ScanNetDataset(tmp_path)


# ------------------------------------------------------------------------------------------------
# KITTI raw
# ------------------------------------------------------------------------------------------------

KITTI_P = np.array([[50.0, 0, 30.2, 3.0], [0, 52.0, 19.7, 0.01], [0, 0, 1, 0.003]])
KITTI_R_RECT = rot(0, 1.0)
KITTI_R_VELO = np.array([[0.0, -1, 0], [0, 0, -1], [1, 0, 0]])
KITTI_T_VELO = np.array([-0.01, -0.07, -0.27])


def kitti_expected(points, hw, s=1.0):
    """Point by point: velo -> cam0 -> rectified -> image 2; nearest wins; pixel = round half up."""
    H, W = hw
    depth = {}
    for p in points:
        x, y, z = KITTI_R_RECT @ (KITTI_R_VELO @ p[:3] + KITTI_T_VELO)
        w = z + KITTI_P[2, 3]
        if w <= 0:
            continue
        u = (KITTI_P[0, 0] * x + KITTI_P[0, 2] * z + KITTI_P[0, 3]) / w
        v = (KITTI_P[1, 1] * y + KITTI_P[1, 2] * z + KITTI_P[1, 3]) / w
        u, v = (u + 0.5) * s - 0.5, (v + 0.5) * s - 0.5
        pix = (int(np.floor(v + 0.5)), int(np.floor(u + 0.5)))
        if 0 <= pix[0] < H and 0 <= pix[1] < W:
            depth[pix] = min(depth.get(pix, np.inf), w)
    out = np.zeros(hw)
    for pix, z in depth.items():
        out[pix] = z
    return out


def test_kitti_velodyne_projection(tmp_path):
    date = tmp_path / "2011_09_26"
    drive = date / "2011_09_26_drive_0001_sync"
    date.mkdir()
    fmt = lambda a: " ".join(f"{x:.12e}" for x in np.ravel(a))  # noqa: E731
    (date / "calib_cam_to_cam.txt").write_text(
        f"calib_time: 09-Jan-2012 13:57:47\ncorner_dist: 9.950000e-02\nS_rect_02: 6.0e+01 4.0e+01\n"
        f"R_rect_00: {fmt(KITTI_R_RECT)}\nP_rect_02: {fmt(KITTI_P)}\n")
    (date / "calib_velo_to_cam.txt").write_text(
        f"calib_time: 15-Mar-2012 11:37:16\nR: {fmt(KITTI_R_VELO)}\nT: {fmt(KITTI_T_VELO)}\ndelta_f: 0 0\n")
    scans = []
    for i in range(3):
        write_rgb_png(drive / "image_02" / "data" / f"{i:010d}.png", rand_rgb(40, 60))
        pts = np.stack([RNG.uniform(-5, 30, 400), RNG.uniform(-10, 10, 400), RNG.uniform(-2, 1, 400),
                        RNG.uniform(0, 1, 400)], 1).astype(np.float32)
        pts[:20] = pts[20:40] * [2, 2, 2, 1]  # far points on (almost) the same rays: the near ones must win
        (drive / "velodyne_points" / "data").mkdir(parents=True, exist_ok=True)
        pts.tofile(drive / "velodyne_points" / "data" / f"{i:010d}.bin")
        scans.append(pts.astype(np.float64))
    ds = KITTIRawDataset(tmp_path, offsets=(-1, 1))
    assert ds.keys == ["2011_09_26_drive_0001_sync/0000000001"]
    it = ds[0]
    np.testing.assert_allclose(it["K"].numpy(), KITTI_P[:, :3], rtol=1e-6)
    expect = kitti_expected(scans[1], (40, 60))
    assert (expect > 0).sum() > 50
    np.testing.assert_allclose(it["depth_tgt"][0].numpy(), expect, rtol=1e-5)
    half = KITTIRawDataset(date, size=(20, 30), offsets=(-1, 1))[0]
    np.testing.assert_allclose(half["depth_tgt"][0].numpy(), kitti_expected(scans[1], (20, 30), 0.5), rtol=1e-5)
    np.testing.assert_allclose(half["K"].numpy(), scale_intrinsics(KITTI_P[:, :3], (40, 60), (20, 30)), rtol=1e-6)
    (drive / "velodyne_points" / "data" / "0000000001.bin").write_bytes(b"\0" * 10)
    with pytest.raises(RuntimeError):
        ds[0]
    assert ds.skipped == 1
    (date / "calib_velo_to_cam.txt").unlink()
    with pytest.raises(FileNotFoundError, match="calib_velo_to_cam.txt"):
        KITTIRawDataset(tmp_path)


# ------------------------------------------------------------------------------------------------
# TUM RGB-D
# ------------------------------------------------------------------------------------------------


def axis_angle(n, a):
    n = np.asarray(n, float) / np.linalg.norm(n)
    Kx = np.array([[0, -n[2], n[1]], [n[2], 0, -n[0]], [-n[1], n[0], 0]])
    return np.eye(3) + np.sin(a) * Kx + (1 - np.cos(a)) * Kx @ Kx


def test_tum_association_and_interpolated_poses(tmp_path):
    t0, n_axis, omega, vel = 1305031102.0, np.array([0.3, 1.0, -0.2]), 0.9, np.array([0.1, 0.2, -0.05])
    true_pose = lambda t: rigid(axis_angle(n_axis, omega * (t - t0)), vel * (t - t0) + [1, 2, 3])  # noqa: E731
    t_rgb = [t0 + i / 30 + 0.0013 for i in range(6)]
    t_dep = [t + (0.025 if i == 3 else 0.004) for i, t in enumerate(t_rgb)]  # frame 3: depth 25 ms away
    rgb_lines, dep_lines = [], []
    imgs, deps = [], []
    for i in range(6):
        imgs.append(rand_rgb(12, 16))
        deps.append(RNG.integers(0, 40000, (12, 16)))
        write_rgb_png(tmp_path / "rgb" / f"{t_rgb[i]:.6f}.png", imgs[i])
        write_u16_png(tmp_path / "depth" / f"{t_dep[i]:.6f}.png", deps[i])
        rgb_lines.append(f"{t_rgb[i]:.6f} rgb/{t_rgb[i]:.6f}.png")
        dep_lines.append(f"{t_dep[i]:.6f} depth/{t_dep[i]:.6f}.png")
    (tmp_path / "rgb.txt").write_text("# color images\n# timestamp filename\n" + "\n".join(rgb_lines[::-1]) + "\n")
    (tmp_path / "depth.txt").write_text("# depth maps\n" + "\n".join(dep_lines) + "\n")
    gt = []
    for t in np.arange(t0 - 0.05, t0 + 0.3, 0.01):
        T = true_pose(t)
        a = omega * (t - t0)
        q = np.r_[n_axis / np.linalg.norm(n_axis) * np.sin(a / 2), np.cos(a / 2)]
        gt.append(f"{t:.4f} " + " ".join(f"{x:.9f}" for x in np.r_[T[:3, 3], q]))
    (tmp_path / "groundtruth.txt").write_text("# ground truth trajectory\n" + "\n".join(gt) + "\n")
    K = (20.0, 21.0, 7.5, 5.5)
    ds = TUMDataset(tmp_path, offsets=(-1, 1), intrinsics=K)
    stored = [0, 1, 2, 4, 5]  # frame 3 has no depth within 20 ms
    assert ds.keys == [f"{tmp_path.name}/{t_rgb[i]:.6f}" for i in stored[1:-1]]
    it = ds[1]  # target rgb 2, sources rgb 1 and 4
    np.testing.assert_allclose(it["image_tgt"].numpy(), imgs[2].transpose(2, 0, 1) / 255.0, atol=1e-6)
    np.testing.assert_allclose(it["images_src"][1].numpy(), imgs[4].transpose(2, 0, 1) / 255.0, atol=1e-6)
    np.testing.assert_allclose(it["depth_tgt"][0].numpy(), deps[2] / 5000.0, rtol=1e-6)
    np.testing.assert_allclose(it["K"].numpy(), [[20, 0, 7.5], [0, 21, 5.5], [0, 0, 1]])
    for s, j in enumerate((1, 4)):
        expect = np.linalg.inv(true_pose(t_rgb[j])) @ true_pose(t_rgb[2])
        np.testing.assert_allclose(it["T_src_tgt"][s].numpy(), expect, atol=2e-5)
    with pytest.raises(FileNotFoundError, match="TUM"):
        TUMDataset(tmp_path / "nope")
