"""Loaders on the real samples in ../shared/data (skipped when absent).

The key check: warping a TUM frame into its neighbour with the ground-truth depth, pose and
intrinsics must lower the photometric error clearly below no warp, and the inverted pose must not;
this ties pose direction, depth scale and intrinsics together on real sensor data.
"""
from __future__ import annotations

import json
import logging

import cv2
import numpy as np
import pytest
import torch

from conftest import shared_data
from data.nyu import NYULabeledDataset
from data.tum import TUMDataset
from kernels.reference import bilinear_warp_ref, photometric_error_ref, rigid_flow_ref

log = logging.getLogger(__name__)


def _stamps(path):
    rows = [line.split() for line in path.read_text().splitlines() if line.strip() and not line.startswith("#")]
    return [(float(r[0]), r[1:]) for r in rows]


def _qmul(a, b):
    """Hamilton product of (w, x, y, z) quaternions."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def _rotate(q_xyzw, v):
    """v rotated by q as q v q* (an independent route to the rotation matrix)."""
    q = np.r_[q_xyzw[3], q_xyzw[:3]] / np.linalg.norm(q_xyzw)
    return _qmul(_qmul(q, np.r_[0, v]), q * [1, -1, -1, -1])[1:]


def test_tum_fr1_xyz_associations_and_poses():
    root = shared_data("tum_fr1_xyz")
    ds = TUMDataset(root, size=(240, 320), offsets=(-1, 1))
    rgb = _stamps(root / "rgb.txt")
    dep = np.array([t for t, _ in _stamps(root / "depth.txt")])
    gt = [(t, np.array(v, dtype=float)) for t, v in _stamps(root / "groundtruth.txt")]
    gt_t = np.array([t for t, _ in gt])
    seq = ds.sequences[0]
    assert len(seq.frames) == len(rgb) == 37 and len(ds) == 35
    for (t_rgb, _), (a_rgb, a_dep), frame in zip(rgb, ds.association[seq.name], seq.frames):
        nearest = dep[np.argmin(np.abs(dep - t_rgb))]
        assert a_rgb == t_rgb and a_dep == nearest and abs(a_dep - t_rgb) <= 0.02
        # pose against the nearest ground-truth sample (<= 5 ms away at 100 Hz, camera moves ~0.3 m/s)
        j = int(np.argmin(np.abs(gt_t - t_rgb)))
        assert abs(gt_t[j] - t_rgb) < 0.006
        t, q = gt[j][1][:3], gt[j][1][3:]
        R_gt = np.stack([_rotate(q, e) for e in np.eye(3)], 1)
        assert np.abs(frame.T_wc[:3, 3] - t).max() < 3e-3
        ang = np.degrees(np.arccos(np.clip((np.trace(R_gt.T @ frame.T_wc[:3, :3]) - 1) / 2, -1, 1)))
        assert ang < 0.3
    it = ds[0]
    K = it["K"].numpy()
    np.testing.assert_allclose(K, [[262.5, 0, 159.5], [0, 262.5, 119.5], [0, 0, 1]])
    d = it["depth_tgt"][0].numpy()
    raw = cv2.imread(str(root / seq.frames[1].depth), cv2.IMREAD_UNCHANGED)
    np.testing.assert_allclose(d, raw[1::2, 1::2] / 5000.0, rtol=1e-6)
    assert 0.3 < np.median(d[d > 0]) < 4.0  # an office desk at arm's length, in metres


@pytest.fixture
def one_thread():
    """Small tensor ops: one intra-op thread avoids OpenMP contention on a busy 2-core CI machine."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_tum_ground_truth_warp_lowers_photometric_error(one_thread):
    offsets = (-1, 1)
    ds = TUMDataset(shared_data("tum_fr1_xyz"), size=(240, 320), offsets=offsets)
    sums = {"none": [0.0, 0.0], "gt": [0.0, 0.0], "inverted": [0.0, 0.0]}
    for i in range(0, len(ds), 4):
        it = ds[i]
        tgt, depth, K = it["image_tgt"][None], it["depth_tgt"][None], it["K"][None]
        for s in range(len(offsets)):
            src, T = it["images_src"][s : s + 1], it["T_src_tgt"][s : s + 1]
            flow, ok = rigid_flow_ref(depth, K, T)
            gt, inside = bilinear_warp_ref(src, flow)
            mask = (ok * inside * (depth > 0)).bool()  # the same pixels for all three
            flow_inv, _ = rigid_flow_ref(depth, K, torch.linalg.inv(T))
            inverted, _ = bilinear_warp_ref(src, flow_inv)
            for name, w in [("none", src), ("gt", gt), ("inverted", inverted)]:
                err = photometric_error_ref(tgt, w)
                sums[name][0] += float(err[mask].sum())
                sums[name][1] += float(mask.sum())
    mean = {k: v[0] / v[1] for k, v in sums.items()}
    log.warning("TUM fr1_xyz offsets %s photometric error: no warp %.4f, gt warp %.4f, inverted pose %.4f",
                offsets, mean["none"], mean["gt"], mean["inverted"])
    assert mean["gt"] < 0.6 * mean["none"], mean
    assert mean["inverted"] > mean["none"], mean


def test_nyu_demo_sample_loads():
    root = shared_data("nyu_demo")
    ann = json.loads((root / "test_annotations.json").read_text())["files"]
    ds = NYULabeledDataset(root)
    assert len(ds) == len(ann) == 3
    for it, e in zip(ds, ann):
        assert it["key"] == f"nyu_demo/{e['rgb'].rsplit('/', 1)[1].rsplit('.', 1)[0]}"
        fx, fy, cx, cy = e["cam_in"]
        np.testing.assert_allclose(it["K"].numpy(), [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], rtol=1e-6)
        raw = cv2.imread(str(root / "depth" / e["depth"].rsplit("/", 1)[1]), cv2.IMREAD_UNCHANGED)
        np.testing.assert_allclose(it["depth_tgt"][0].numpy(), raw / e["depth_scale"], rtol=1e-6)
        bgr = cv2.imread(str(root / "rgb" / e["rgb"].rsplit("/", 1)[1]))
        np.testing.assert_allclose(it["image_tgt"].numpy(), bgr[..., ::-1].transpose(2, 0, 1) / 255.0, atol=1e-6)
        d = it["depth_tgt"][0]
        assert it["image_tgt"].shape == (3, 480, 640) and 0.5 < float(d[d > 0].median()) < 10
    small = NYULabeledDataset(root, size=(240, 320))
    assert small[0]["image_tgt"].shape == (3, 240, 320) and small.skipped == 0
