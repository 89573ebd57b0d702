"""The pure-rotation filter: precision / recall on the synthetic set with ground-truth flow, analytic
rotations, translations and planes (flows from the plain-torch rigid_flow reference), static and
undecidable pairs, the batch filter and its JSON, input checks."""
from __future__ import annotations

import json
import logging
import math

import numpy as np
import pytest
import torch

from data import rotation as R
from data.flow_gt import synthetic_flow_pairs
from kernels.reference import rigid_flow_ref

H, W = 96, 128
K = np.array([[104.0, 0, 63.5], [0, 104.0, 47.5], [0, 0, 1]])


@pytest.fixture(scope="module")
def tiny_items(tmp_path_factory):
    from data.synthetic import generate

    root = generate("tiny", 0, tmp_path_factory.getbasetemp() / "synthetic_tiny_0", progress=False)
    return list(synthetic_flow_pairs(root))


def _rot(axis, deg):
    a = np.asarray(axis, float) / np.linalg.norm(axis) * math.radians(deg)
    th = np.linalg.norm(a)
    k = a / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * Kx + (1 - math.cos(th)) * Kx @ Kx


def _flow(depth, Rm, t):
    """flow_tgt_src of depth (H, W) under X_src = R X + t, by the reference op."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Rm, t
    f, v = rigid_flow_ref(torch.from_numpy(depth)[None, None], torch.from_numpy(K)[None], torch.from_numpy(T)[None])
    return f[0].numpy(), v[0].numpy()


def _scene_depth(seed=0):
    """A cluttered depth map: 1.5-6 m blocks over a smooth background."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:H, 0:W]
    d = 4.0 + 1.0 * np.sin(x / 17.0) + 0.5 * np.cos(y / 11.0)
    for _ in range(8):
        x0, y0 = rng.integers(0, W - 20), rng.integers(0, H - 20)
        d[y0 : y0 + rng.integers(10, 40), x0 : x0 + rng.integers(10, 40)] = rng.uniform(1.5, 3.0)
    return d


# ----------------------------------------------------------------------------------------------
# figures on the synthetic set


def test_synthetic_precision_recall(tiny_items):
    """Ground-truth flow of the tiny set against its segments.txt labels: precision and recall >= 0.95."""
    r = R.evaluate_rotation(tiny_items)
    paper = R.evaluate_rotation(tiny_items, use_K=False)
    logging.getLogger(__name__).info("tiny set: with K %s; paper's test alone %s", r, paper)
    assert r["pure_rotation"] >= 4 and r["pairs"] == len(tiny_items)
    assert r["precision"] >= 0.95 and r["recall"] >= 0.95, r
    # The paper's test alone catches every rotation; its precision is what planes cost.
    assert paper["recall"] >= 0.95, paper
    expect = sum(it["kind"] == "pure_rotation" for it in tiny_items) / len(tiny_items)
    assert abs(r["dropped_fraction"] - expect) <= 1 / len(tiny_items) + 1e-9


def test_filter_over_dataset_writes_the_kept_list(tiny_items, tmp_path):
    by_key = {it["key"]: it for it in tiny_items}
    flow_fn = lambda it: (it["flow"], it["valid"], it["K"])  # noqa: E731
    out = tmp_path / "run" / "pure_rotation.json"
    kept, frac, ratios = R.filter_pure_rotation(((it["key"], it) for it in tiny_items), flow_fn, 0.2, out)
    expect = [k for k, it in by_key.items() if not R.is_pure_rotation(it["flow"], 0.2, it["valid"], K=it["K"])[0]]
    assert kept == expect
    assert frac == pytest.approx(1 - len(kept) / len(tiny_items))
    assert set(ratios) == set(by_key)
    doc = json.loads(out.read_text())
    assert doc["kept"] == kept and doc["dropped_fraction"] == pytest.approx(frac) and doc["pairs"] == len(tiny_items)
    assert set(doc["kept"]) | set(doc["dropped"]) == set(by_key) and doc["options"]["K_given"]
    # Batches (lists of keys, (B, 2, H, W) flows) give the same decisions.
    batches = [([it["key"] for it in tiny_items[i : i + 4]], tiny_items[i : i + 4]) for i in range(0, len(tiny_items), 4)]
    fn_b = lambda its: (np.stack([it["flow"] for it in its]), np.stack([it["valid"] for it in its]),  # noqa: E731
                        np.stack([it["K"] for it in its]))
    kept_b, frac_b, ratios_b = R.filter_pure_rotation(batches, fn_b, 0.2)
    assert kept_b == kept and frac_b == frac and ratios_b == ratios


# ----------------------------------------------------------------------------------------------
# analytic cases


@pytest.mark.parametrize("axis,deg", [((0, 1, 0), 3.0), ((1, 0.3, 0.2), 1.5), ((0.2, 1, 0.5), 8.0)])
def test_pure_rotation_is_detected(axis, deg):
    f, v = _flow(_scene_depth(), _rot(axis, deg), np.zeros(3))
    rot, ratio = R.is_pure_rotation(f, valid=v, K=K)
    assert rot and ratio < 0.01
    st = R.rotation_stats(f, v, K=K)
    assert st["rotation_dev"] < 1e-4 and not st["static"]
    # K H K^-1 is the rotation itself
    Hr = K @ _rot(axis, deg) @ np.linalg.inv(K)
    np.testing.assert_allclose(st["H"] / st["H"][2, 2], Hr / Hr[2, 2], atol=1e-4)
    assert R.is_pure_rotation(torch.from_numpy(f))[0]  # the paper's test, torch input


@pytest.mark.parametrize("t", [(0.1, 0, 0), (0, 0.05, 0.1), (0.05, 0.02, -0.08)])
def test_translation_with_parallax_is_kept(t):
    f, v = _flow(_scene_depth(1), _rot((0, 1, 0), 2.0), np.array(t))
    assert not R.is_pure_rotation(f, valid=v, K=K)[0]
    # The paper's test alone needs the parallax above tau on 20% of the pixels.
    rot, ratio = R.is_pure_rotation(f, valid=v, inlier_px=0.2)
    assert not rot and ratio > 0.3


def test_plane_under_translation_needs_K():
    """A wall filling the view under a translation fits one homography (the paper's test says
    rotation); K^-1 H K = R + t n^T / d is no rotation, and rotation_dev equals its singular value
    spread."""
    d, t = 2.5, np.array([0.06, 0.0, 0.02])
    f, v = _flow(np.full((H, W), d), np.eye(3), t)
    assert R.is_pure_rotation(f, valid=v)[0]
    rot, ratio = R.is_pure_rotation(f, valid=v, K=K)
    assert not rot and ratio < 0.01
    sv = np.linalg.svd(np.eye(3) + np.outer(t, [0, 0, 1]) / d, compute_uv=False)
    assert R.rotation_stats(f, v, K=K)["rotation_dev"] == pytest.approx(sv[0] / sv[2] - 1, rel=1e-3)


def test_static_pair_is_dropped_and_flagged():
    f = np.zeros((2, H, W), np.float32)
    rot, ratio = R.is_pure_rotation(f, K=K)
    assert rot and ratio == 0.0
    assert R.rotation_stats(f)["static"]


def test_undecidable_pair_is_kept():
    f = np.random.default_rng(0).normal(size=(2, H, W)).astype(np.float32)
    valid = np.zeros((1, H, W), np.float32)
    valid[0, :2, :3] = 1
    rot, ratio = R.is_pure_rotation(f, valid=valid)
    assert not rot and math.isnan(ratio)
    f[:, 10:, :] = np.nan  # non-finite flow counts as invalid
    assert R.rotation_stats(f)["samples"] < H * W


def test_tau_default_scales_with_resolution_and_motion():
    f = np.zeros((2, 192, 256), np.float32)
    f[0] = 10.0
    st = R.rotation_stats(f)
    assert st["tau"] == pytest.approx(2.0 + 0.02 * 10.0)
    assert R.rotation_stats(f[:, :96, :128])["tau"] == pytest.approx(1.0 + 0.02 * 10.0)
    assert R.rotation_stats(f, inlier_px=3.0, rel_tol=0.0)["tau"] == 3.0


def test_bad_inputs():
    with pytest.raises(ValueError, match=r"flow must be \(2, H, W\).*\(3, 4, 5\)"):
        R.is_pure_rotation(np.zeros((3, 4, 5)))
    with pytest.raises(TypeError, match="flow"):
        R.is_pure_rotation([[0.0]])
    with pytest.raises(ValueError, match="valid"):
        R.is_pure_rotation(np.zeros((2, 8, 8)), valid=np.ones((1, 4, 4)))
    with pytest.raises(ValueError, match="K must be"):
        R.is_pure_rotation(_flow(_scene_depth(), _rot((0, 1, 0), 2), np.zeros(3))[0], K=np.eye(4))
    with pytest.raises(ValueError, match="flows for"):
        R.filter_pure_rotation([(["a", "b"], None)], lambda _: np.zeros((1, 2, 8, 8)))
