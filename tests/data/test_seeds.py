"""Sparse flow seeds: accuracy against ground-truth flow (synthetic set, TUM), the flow convention on
analytic shifts, the seed cache, degenerate pairs, and input checks."""
from __future__ import annotations

import dataclasses
import logging
import os

import cv2
import numpy as np
import pytest
import torch

from data import seeds as S
from data.flow_gt import synthetic_flow_pairs
from conftest import shared_data

# The tiny set is 48x64: SIFT needs the 2x upsampling there (the training config's setting).
TINY = S.SeedSettings(upsample=2.0)
PLAIN = dataclasses.replace(S.PLAIN_SIFT, upsample=2.0)


@pytest.fixture(scope="module")
def tiny_items(tmp_path_factory):
    from data.synthetic import generate

    # One set per test run for all data tests: generate() returns at once when the folder holds it.
    root = generate("tiny", 0, tmp_path_factory.getbasetemp() / "synthetic_tiny_0", progress=False)
    return list(synthetic_flow_pairs(root))


def _pairs(items, regions=True):
    return [(it["image_tgt"], it["image_src"], it["flow"], it["valid"],
             S.texture_regions(it["image_tgt"]) if regions else {}) for it in items]


def _texture(h=96, w=128, seed=0):
    """A smooth random RGB texture, uint8 (H, W, 3), rich in corners."""
    rng = np.random.default_rng(seed)
    a = cv2.resize(rng.random((h // 4, w // 4, 3)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    return (np.clip(a, 0, 1) * 255).astype(np.uint8)


def _shift(img, dx, dy):
    """img translated by (dx, dy): out(x, y) = img(x - dx, y - dy), so flow_tgt_src = (dx, dy)."""
    M = np.array([[1, 0, dx], [0, 1, dy]], np.float64)
    return cv2.warpAffine(img, M, img.shape[1::-1], flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)


# ----------------------------------------------------------------------------------------------
# figures on the synthetic set


def test_synthetic_accuracy_and_density(tiny_items):
    """Seeds on the tiny set: >= 85% within 1 px of the truth, and clearly better than plain
    ratio-test SIFT; density reported for textured and textureless pixels."""
    r = S.evaluate_seeds(_pairs(tiny_items), TINY)
    base = S.evaluate_seeds(_pairs(tiny_items), PLAIN)
    logging.getLogger(__name__).info("tiny seeds: %s / plain SIFT: %s", r["all"], base["all"])
    a, t, u = r["all"], r["textured"], r["textureless"]
    assert a["seeds"] >= 100 and a["density_per_1000px"] >= 2.0, a
    assert a["within_1px"] >= 0.85 and a["within_2px"] >= 0.95, a
    assert a["within_1px"] >= base["all"]["within_1px"] + 0.15, (a, base["all"])
    assert t["within_1px"] >= 0.85, t
    # seeds come from texture: the textured density is far above the textureless one
    assert t["density_per_1000px"] >= 10 * max(u["density_per_1000px"], 0.1), (t, u)
    assert r["too_few"] <= 2, r


def test_evaluate_seeds_counts_match_direct_computation(tiny_items):
    """evaluate_seeds' fractions equal a direct count over match_seeds' output."""
    items = tiny_items[:4]
    errs, pixels = [], 0
    for it in items:
        flow, mask = S.match_seeds(it["image_tgt"], it["image_src"], settings=TINY)
        v = it["valid"][0] > 0.5
        sel = (mask[0] > 0.5) & v
        errs.append(np.hypot(*(flow - it["flow"]))[sel])
        pixels += int(v.sum())
    e = np.concatenate(errs)
    r = S.evaluate_seeds(_pairs(items, regions=False), TINY)["all"]
    assert r["seeds"] == e.size and r["pixels"] == pixels
    assert r["within_1px"] == pytest.approx((e < 1).mean())
    assert r["density_per_1000px"] == pytest.approx(1000 * e.size / pixels)


# ----------------------------------------------------------------------------------------------
# real data


def test_tum_pipeline_beats_plain_sift():
    """Real TUM frames, truth from ground-truth depth and pose: at the paper's 192x256 the seeds are
    >= 95% within 2 px and beat plain ratio-test SIFT. Figures are logged (the full run is
    ``python -m data.seeds --tum ...``)."""
    root = shared_data("tum_fr1_xyz")
    kw = dict(offset=1, size=(240, 320), out_size=(192, 256), step=6)
    r = S.evaluate_tum(root, S.SeedSettings(), **kw)
    base = S.evaluate_tum(root, S.PLAIN_SIFT, **kw)
    logging.getLogger(__name__).info("TUM seeds: %s / plain SIFT: %s", r["all"], base["all"])
    print(f"TUM 192x256: pipeline {r['all']}, plain SIFT {base['all']}")
    assert r["pairs"] >= 5 and r["too_few"] == 0
    assert r["all"]["within_2px"] >= 0.95, r["all"]
    assert r["all"]["within_2px"] > base["all"]["within_2px"], (r["all"], base["all"])
    assert r["all"]["within_1px"] > base["all"]["within_1px"] + 0.03, (r["all"], base["all"])
    assert r["all"]["density_per_1000px"] >= 5, r["all"]


# ----------------------------------------------------------------------------------------------
# convention and resolution handling, on analytic shifts


@pytest.mark.parametrize("detector", ["sift", "orb", "akaze"])
def test_shift_gives_exact_flow(detector):
    """A translated texture: every seed's flow is the shift (flow_tgt_src = p_src - p_tgt, x first)."""
    img = _texture()
    dx, dy = 3.25, -2.5
    flow, mask, info = S.match_seeds(img, _shift(img, dx, dy), detector, return_info=True)
    assert info.reason == S.REASON_OK, info.counts()
    m = mask[0] > 0
    assert m.sum() >= 20
    inner = m.copy()
    inner[:6], inner[-6:], inner[:, :6], inner[:, -6:] = False, False, False, False  # the reflected border moves differently
    err = np.hypot(flow[0][inner] - dx, flow[1][inner] - dy)
    assert np.median(err) < 0.1 and (err < 0.5).mean() > 0.95, (detector, np.median(err))
    assert np.all(flow[:, ~m] == 0)
    assert info.seeds == int(m.sum()) and info.consistent <= info.ransac <= info.mutual <= info.ratio


def test_upsample_and_out_size_map_coordinates():
    """Matching at 2x, or seeding a half-size map, changes positions by the half-pixel rule and the
    flow by the scale."""
    img = _texture(96, 128, seed=1)
    dx, dy = -2.0, 1.5
    src = _shift(img, dx, dy)
    f2, m2 = S.match_seeds(img, src, upsample=2.0)
    e = np.hypot(f2[0] - dx, f2[1] - dy)[m2[0] > 0]
    assert np.median(e) < 0.1
    fh, mh, info = S.match_seeds(img, src, out_size=(48, 64), return_info=True)
    sel = mh[0] > 0
    assert sel.sum() >= 10
    e = np.hypot(fh[0] - dx / 2, fh[1] - dy / 2)[sel]
    assert np.median(e) < 0.06
    # each seed sits in the half-size pixel containing its keypoint: x_half = (x + 0.5) / 2 - 0.5
    xs = np.rint((info.pts_tgt[:, 0] + 0.5) / 2 - 0.5).astype(int)
    ys = np.rint((info.pts_tgt[:, 1] + 0.5) / 2 - 0.5).astype(int)
    assert np.all(mh[0, ys, xs] == 1)


def test_best_match_wins_a_shared_pixel():
    pts_t = np.array([[4.1, 3.0], [3.9, 3.2], [10.0, 2.0]])
    pts_s = pts_t + np.array([[1.0, 0.0], [2.0, 0.0], [0.5, 0.5]])
    flow, mask = S.seeds_from_matches(pts_t, pts_s, np.array([0.5, 0.2, 0.9]), (8, 16))
    assert mask.sum() == 2 and mask[0, 3, 4] == 1 and mask[0, 2, 10] == 1
    np.testing.assert_allclose(flow[:, 3, 4], [2.0, 0.0])  # score 0.2 beats 0.5
    np.testing.assert_allclose(flow[:, 2, 10], [0.5, 0.5])


def test_input_layouts_and_types_agree():
    img = _texture(seed=2)
    src = _shift(img, 1.5, 0.75)
    f_u8, m_u8 = S.match_seeds(img, src)
    chw = lambda a: np.ascontiguousarray(a.transpose(2, 0, 1)).astype(np.float32) / 255  # noqa: E731
    f_f, m_f = S.match_seeds(chw(img), chw(src))
    f_t, m_t = S.match_seeds(torch.from_numpy(chw(img)), torch.from_numpy(chw(src)))
    assert isinstance(f_t, torch.Tensor) and f_t.shape == (2, 96, 128) and m_t.shape == (1, 96, 128)
    assert f_u8.dtype == np.float32 and m_u8.dtype == np.float32
    np.testing.assert_array_equal(f_u8, f_f)
    np.testing.assert_array_equal(m_u8, m_t.numpy())
    np.testing.assert_array_equal(f_u8, f_t.numpy())


def test_deterministic():
    img = _texture(seed=3)
    src = _shift(img, 2.0, 1.0)
    a = S.match_seeds(img, src)
    b = S.match_seeds(img, src)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


# ----------------------------------------------------------------------------------------------
# degenerate pairs: a defined result, never an OpenCV exception


@pytest.mark.parametrize("detector", ["sift", "orb", "akaze"])
def test_blank_images_give_empty_seeds(detector):
    blank = np.full((48, 64, 3), 128, np.uint8)
    flow, mask, info = S.match_seeds(blank, blank, detector, return_info=True)
    assert info.reason == S.REASON_FEW_KEYPOINTS and info.keypoints_tgt == 0
    assert mask.sum() == 0 and np.all(flow == 0)


def test_identical_frames_give_zero_flow_seeds():
    """No motion: the F-RANSAC is undefined (every skew F fits), the homography fallback keeps the
    matches, and every seed is exactly zero."""
    img = _texture(seed=4)
    flow, mask, info = S.match_seeds(img, img.copy(), return_info=True)
    assert info.reason == S.REASON_OK and mask.sum() >= 20
    assert np.abs(flow).max() < 0.05


def test_unrelated_images_and_too_few_matches():
    a = _texture(seed=5)
    b = np.random.default_rng(6).integers(0, 256, a.shape, dtype=np.uint8)
    flow, mask, info = S.match_seeds(a, b, return_info=True)
    assert info.reason in (S.REASON_FEW_MATCHES, S.REASON_FEW_KEYPOINTS) and mask.sum() == 0
    # one textured blob: a few keypoints, fewer than min_matches survive
    blob = np.full((64, 64, 3), 100, np.uint8)
    cv2.circle(blob, (32, 32), 6, (250, 250, 250), -1)
    flow, mask, info = S.match_seeds(blob, _shift(blob, 1, 0), return_info=True)
    assert info.reason in (S.REASON_FEW_MATCHES, S.REASON_FEW_KEYPOINTS) and mask.sum() == 0
    assert np.all(flow == 0)


@pytest.mark.parametrize("hw", [(1, 1), (3, 5), (16, 16)])
def test_tiny_images_do_not_raise(hw):
    img = np.random.default_rng(7).integers(0, 256, (*hw, 3), dtype=np.uint8)
    for up in (1.0, 2.0):
        flow, mask, info = S.match_seeds(img, img, upsample=up, return_info=True)
        assert flow.shape == (2, *hw) and mask.shape == (1, *hw)
        assert info.reason in (S.REASON_OK, S.REASON_FEW_KEYPOINTS, S.REASON_FEW_MATCHES)


# ----------------------------------------------------------------------------------------------
# cache


def test_cache_hits_and_invalidates_on_settings_change(tmp_path):
    img = _texture(seed=8)
    src = _shift(img, 2.5, -1.0)
    s0 = S.SeedSettings()
    c = S.SeedCache(tmp_path, s0)
    f, m, counts = c.get("seq/0-1", img, src)
    ref_f, ref_m = S.match_seeds(img, src, settings=s0)
    np.testing.assert_array_equal(f, ref_f)
    np.testing.assert_array_equal(m, ref_m)
    assert (c.hits, c.misses) == (0, 1) and counts["reason"] == S.REASON_OK
    f2, m2, _ = c.get("seq/0-1", img, src)
    assert (c.hits, c.misses) == (1, 1)
    np.testing.assert_array_equal(f2, f)
    np.testing.assert_array_equal(m2, m)
    # Any setting change, including the detector and the resolution, goes to a fresh entry.
    for other, out_size in [(dataclasses.replace(s0, detector="orb"), None), (dataclasses.replace(s0, upsample=2.0), None),
                            (dataclasses.replace(s0, ratio=0.7), None), (s0, (48, 64))]:
        c2 = S.SeedCache(tmp_path, other, out_size=out_size)
        f3, m3, _ = c2.get("seq/0-1", img, src)
        assert (c2.hits, c2.misses) == (0, 1), (other, out_size)
        e_f, e_m = S.match_seeds(img, src, settings=other, out_size=out_size)
        np.testing.assert_array_equal(f3, e_f)
        np.testing.assert_array_equal(m3, e_m)
    # An input of another size under the same key is another entry too.
    c3 = S.SeedCache(tmp_path, s0)
    c3.get("seq/0-1", cv2.resize(img, (64, 48)), cv2.resize(src, (64, 48)))
    assert c3.misses == 1


def test_cache_rejects_a_file_of_other_settings(tmp_path):
    """A file whose recorded settings do not match (e.g. copied from elsewhere) is recomputed."""
    img = _texture(seed=9)
    src = _shift(img, 1.0, 1.0)
    a = S.SeedCache(tmp_path / "a", S.SeedSettings())
    b = S.SeedCache(tmp_path / "b", S.SeedSettings(detector="orb"))
    a.get("k", img, src)
    b.get("k", img, src)
    os.replace(b.path("k", img.shape[:2]), a.path("k", img.shape[:2]))
    f, m, _ = a.get("k", img, src)
    assert a.misses == 2
    np.testing.assert_array_equal(f, S.match_seeds(img, src)[0])


def test_get_batch_and_precompute(tmp_path):
    imgs = [_texture(seed=s) for s in (10, 11)]
    srcs = [_shift(a, 1.5, 0.5) for a in imgs]
    t = lambda a: torch.from_numpy(np.stack(a).transpose(0, 3, 1, 2).astype(np.float32) / 255)  # noqa: E731
    c = S.SeedCache(tmp_path, S.SeedSettings())
    stats = c.precompute([(f"k{i}", a, b) for i, (a, b) in enumerate(zip(imgs, srcs))], total=2)
    assert stats["pairs"] == 2 and stats["computed"] == 2 and stats["pairs_per_s"] > 0
    flow, mask = c.get_batch(["k0", "k1"], t(imgs), t(srcs))
    assert flow.shape == (2, 2, 96, 128) and mask.shape == (2, 1, 96, 128) and flow.dtype == torch.float32
    assert c.hits == 2
    for i in range(2):
        ef, em = S.match_seeds(t(imgs)[i], t(srcs)[i])
        torch.testing.assert_close(flow[i], ef)
        torch.testing.assert_close(mask[i], em)
    with pytest.raises(ValueError, match="one length"):
        c.get_batch(["k0"], t(imgs), t(srcs))


# ----------------------------------------------------------------------------------------------
# settings and input checks


def test_surf_and_auto():
    if S.has_surf():
        assert S.SeedSettings(detector="auto").resolved_detector == "surf"
    else:
        assert S.SeedSettings(detector="auto").resolved_detector == "sift"
        with pytest.raises(ValueError, match="SURF"):
            S.SeedSettings(detector="surf")


def test_bad_settings_and_inputs():
    with pytest.raises(ValueError, match="detector"):
        S.SeedSettings(detector="brisk")
    with pytest.raises(ValueError, match="ratio"):
        S.SeedSettings(ratio=1.5)
    with pytest.raises(ValueError, match="min_matches"):
        S.SeedSettings(min_matches=4)
    img = _texture()
    with pytest.raises(ValueError, match=r"image_src.*\(4, 96, 128\)"):
        S.match_seeds(img, np.zeros((4, 96, 128), np.float32))
    with pytest.raises(ValueError, match="one size"):
        S.match_seeds(img, img[:48])
    with pytest.raises(TypeError, match="image_tgt"):
        S.match_seeds([[1, 2]], img)
    with pytest.raises(TypeError, match="image_tgt.*int64"):
        S.match_seeds(img.astype(np.int64), img)
