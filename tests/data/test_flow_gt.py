"""Flow ground truth by the paper's protocol (matches -> EPnP-RANSAC with depth -> rigid flow):
end-point error against the synthetic set's true flow, pose flow against data.synthetic.gt_flow,
the agreement with the mocap flow on real TUM frames, degenerate pairs, depth sampling, inputs."""
from __future__ import annotations

import logging

import numpy as np
import pytest
import torch

from conftest import shared_data
from data import flow_gt as G
from data import seeds as S
from data.flow_gt import synthetic_flow_pairs


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from data.synthetic import generate

    root = generate("tiny", 0, tmp_path_factory.getbasetemp() / "synthetic_tiny_0", progress=False)
    return root, list(synthetic_flow_pairs(root))


def test_epnp_flow_epe_on_synthetic(tiny):
    """Mean end-point error of the composed flow against the truth, over valid pixels: < 0.5 px."""
    errs, failed = [], 0
    for it in tiny[1]:
        flow, valid, info = G.epnp_flow(it["image_tgt"], it["image_src"], it["depth_tgt"], it["K"], return_info=True)
        if info.reason != S.REASON_OK:
            failed += 1
            continue
        m = (it["valid"][0] > 0) & (valid[0] > 0)
        assert m.sum() >= 0.8 * (it["valid"][0] > 0).sum()  # the composed flow covers the truth
        errs.append(np.hypot(*(flow - it["flow"]))[m])
    e = np.concatenate(errs)
    logging.getLogger(__name__).info("EPnP flow on tiny: mean EPE %.3f px over %d pixels, %d failed pairs",
                                     e.mean(), e.size, failed)
    assert failed <= 1
    assert e.mean() < 0.5, e.mean()
    r = G.evaluate_epnp(tiny[1])
    assert r["failed"] == failed and r["pixels"] == e.size and r["mean_epe"] == pytest.approx(float(e.mean()))


def test_pose_flow_equals_synthetic_gt_flow(tiny):
    """pose_flow (the rigid_flow op on T_wc_src^-1 T_wc_tgt) against the generator's own gt_flow."""
    from data import synthetic

    seq = synthetic.load_sequence(tiny[0] / "seq_000")
    for i, j in [(0, 1), (4, 5), (2, 7)]:
        d_i = seq["load_depth"](i)
        ref, ref_valid = synthetic.gt_flow(d_i, seq["load_depth"](j), seq["K"], seq["poses"][i], seq["poses"][j])
        flow, valid = G.pose_flow(d_i, seq["K"], seq["poses"][i], seq["poses"][j])
        m = ref_valid[0]
        assert m.sum() > 0.5 * m.size and np.all(valid[0][m] == 1)
        np.testing.assert_allclose(flow[:, m], ref[:, m], atol=1e-3)


def test_epnp_agrees_with_mocap_on_tum():
    """Real frames: the EPnP flow and the flow of TUM's mocap pose (both with the sensor depth)
    agree to about a pixel at 240x320 (the mocap flow itself is good to 1-2 px at 640x480)."""
    from data.tum import TUMDataset

    ds = TUMDataset(shared_data("tum_fr1_xyz"), size=(240, 320), offsets=(1,))
    for i in (0, 18):
        it = ds[i]
        flow, valid, info = G.epnp_flow(it["image_tgt"], it["images_src"][0], it["depth_tgt"], it["K"], return_info=True)
        assert isinstance(flow, torch.Tensor) and info.reason == S.REASON_OK and info.inliers >= 50
        ref, ref_valid = G.rigid_flow_np(it["depth_tgt"], it["K"], it["T_src_tgt"][0])
        m = (valid[0].numpy() > 0) & (ref_valid[0] > 0)
        e = np.hypot(*(flow.numpy() - ref))[m]
        assert np.median(e) < 1.0, np.median(e)


def test_epnp_recovers_an_exact_pose_from_a_rendered_pair(tiny):
    """On a translating synthetic pair the pose is close to the generator's."""
    it = next(x for x in tiny[1] if x["kind"] == "general")
    info = G.epnp_pose(it["image_tgt"], it["image_src"], it["depth_tgt"], it["K"])
    dT = np.linalg.inv(it["T_src_tgt"]) @ info.T_src_tgt
    angle = np.degrees(np.arccos(np.clip((np.trace(dT[:3, :3]) - 1) / 2, -1, 1)))
    assert info.reason == S.REASON_OK and angle < 1.0 and np.linalg.norm(dT[:3, 3]) < 0.05


def test_degenerate_pairs_give_empty_flow():
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    blank = np.full((48, 64, 3), 90, np.uint8)
    flow, valid, info = G.epnp_flow(blank, blank, np.ones((48, 64)), K, return_info=True)
    assert info.reason == S.REASON_FEW_MATCHES and flow.shape == (2, 48, 64) and valid.shape == (1, 48, 64)
    assert np.all(flow == 0) and np.all(valid == 0)
    np.testing.assert_array_equal(info.T_src_tgt, np.eye(4))


def test_no_depth_gives_too_few_matches(tiny):
    it = tiny[1][0]
    no_depth = np.zeros_like(it["depth_tgt"])
    flow, valid, info = G.epnp_flow(it["image_tgt"], it["image_src"], no_depth, it["K"], return_info=True)
    assert info.matches > 0 and info.with_depth == 0 and info.reason == S.REASON_FEW_MATCHES
    assert np.all(valid == 0)


def test_sample_depth_bilinear_and_edges():
    y, x = np.mgrid[0:20, 0:30].astype(np.float64)
    plane = 2.0 + 0.01 * x + 0.02 * y
    pts = np.array([[3.25, 4.5], [10.0, 10.0], [28.9, 18.2], [29.5, 5.0], [-0.2, 3.0]])
    z = G._sample_depth(plane, pts)
    np.testing.assert_allclose(z[:3], 2.0 + 0.01 * pts[:3, 0] + 0.02 * pts[:3, 1])
    assert np.isnan(z[3:]).all()  # a corner outside the image
    edge = plane.copy()
    edge[:, 11:] = 5.0  # a depth step between columns 10 and 11
    hole = plane.copy()
    hole[4, 3] = 0  # an invalid corner
    assert np.isnan(G._sample_depth(edge, np.array([[10.5, 5.0]]))).all()
    assert np.isnan(G._sample_depth(hole, np.array([[3.25, 4.5]]))).all()


def test_bad_inputs():
    img = np.zeros((8, 8, 3), np.uint8)
    with pytest.raises(ValueError, match="depth_tgt must have the images' size"):
        G.epnp_flow(img, img, np.ones((4, 4)), np.eye(3))
    with pytest.raises(ValueError, match=r"depth_tgt must be \(H, W\)"):
        G.epnp_flow(img, img, np.ones((2, 8, 8)), np.eye(3))
    with pytest.raises(ValueError, match=r"K must be \(3, 3\)"):
        G.epnp_flow(img, img, np.ones((8, 8)), np.eye(4))
    with pytest.raises(TypeError, match="T_wc_src"):
        G.pose_flow(np.ones((8, 8)), np.eye(3), np.eye(4), "pose")
