"""Hostile inputs to every public entry point: the ops, the datasets and the command lines
(``train.py``, ``eval.py``, ``python -m data.synthetic``, ``python -m data.export_frames``, ``bench/``).

What "a clear error" means here:

* ops: the documented exception type (``TypeError`` for a wrong type or dtype, ``ValueError`` for
  a wrong shape, size, device or value) whose message starts with the offending argument's name
  and, for tensors, states its shape, dtype and device. Data tensors (images, flows, depth,
  fields, affinities) are not scanned for NaN (that would cost a host sync): NaN propagates
  exactly as in the plain-torch reference (the same output and gradient elements are NaN, every
  other element equals the reference), ±Inf gives non-finite outputs exactly where the reference
  has them. Camera matrices (K, K_inv, T_src_tgt) are checked for finiteness.
* datasets: ``FileNotFoundError`` / ``ValueError`` naming the file (and line) and what was
  expected; an unreadable frame (missing, truncated, corrupt, wrong bit depth) is skipped, counted
  in ``dataset.skipped`` and logged, never zero-filled.
* command lines (as subprocesses, and in process through ``main(argv)``): exit status 2, no
  traceback, and one stderr line starting with ``error:``, the last, that names the file or option
  and what to do (:func:`reliability_support.assert_user_error`); never a hang (every subprocess
  has a timeout).

The table of what was tried, with the outcome of each, is in ``tests/reliability/README.md``.
"""
from __future__ import annotations

import json
import logging
import shutil
import struct
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from reliability_support import (
    FULL_SHORT,
    SHORT_RUN,
    assert_same,
    assert_user_error,
    finished_run,
    run_script,
    tiny_dataset,
    train_cmd,
    user_error_in_process,
)

import kernels
from kernels import reference as R

OPS = kernels.ops("warp")


# ----------------------------------------------------------------------------------------------
# ops: wrong types, shapes, dtypes, devices, values


def _op_inputs():
    img, flow = torch.rand(2, 3, 6, 7), torch.randn(2, 2, 6, 7)
    depth = 1 + torch.rand(2, 1, 6, 7)
    K = torch.tensor([[5.0, 0, 3], [0, 5, 2], [0, 0, 1]]).repeat(2, 1, 1)
    T = torch.eye(4).repeat(2, 1, 1)
    aff, seeds, mask = torch.randn(2, 8, 6, 7), torch.randn(2, 2, 6, 7), torch.zeros(2, 1, 6, 7)
    return img, flow, depth, K, T, aff, seeds, mask


img, flow, depth, K, T, aff, seeds, mask = _op_inputs()
K_inv = torch.linalg.inv(K)
nan33 = torch.full((2, 3, 3), float("nan"))
meta = torch.device("meta")

BAD_OP_INPUTS = [
    # (id, call, exception, message regex)
    ("warp/image list", lambda: OPS.bilinear_warp(img.tolist(), flow), TypeError, r"^image must be a torch.Tensor"),
    ("warp/image numpy", lambda: OPS.bilinear_warp(img.numpy(), flow), TypeError, r"^image must be a torch.Tensor .*ndarray"),
    ("warp/image int", lambda: OPS.bilinear_warp(img.int(), flow), TypeError, r"^image must be float32 or float64, got .*int32"),
    ("warp/image float16", lambda: OPS.bilinear_warp(img.half(), flow.half()), TypeError, r"^image must be float32 or float64.*float16"),
    ("warp/image bfloat16", lambda: OPS.bilinear_warp(img.bfloat16(), flow), TypeError, r"^image must be float32 or float64.*bfloat16"),
    ("warp/image complex", lambda: OPS.bilinear_warp(img.to(torch.complex64), flow), TypeError, r"^image must be float32"),
    ("warp/image bool", lambda: OPS.bilinear_warp(img > 0.5, flow), TypeError, r"^image must be float32.*bool"),
    ("warp/image 3-D", lambda: OPS.bilinear_warp(img[0], flow), ValueError, r"^image must be 4-D .*shape \(3, 6, 7\)"),
    ("warp/image 5-D", lambda: OPS.bilinear_warp(img[None], flow[None]), ValueError, r"^image must be 4-D"),
    ("warp/flow 3 channels", lambda: OPS.bilinear_warp(img, img), ValueError, r"^flow must have 2 channel"),
    ("warp/flow float64", lambda: OPS.bilinear_warp(img, flow.double()), TypeError, r"^flow has dtype torch.float64 but image"),
    ("warp/flow batch", lambda: OPS.bilinear_warp(img, flow[:1]), ValueError, r"^flow batch size \(dim 0\) is 1 but image's is 2"),
    ("warp/flow height", lambda: OPS.bilinear_warp(img, flow[:, :, :5]), ValueError, r"^flow height \(dim 2\) is 5"),
    ("warp/flow width", lambda: OPS.bilinear_warp(img, flow[..., :3]), ValueError, r"^flow width \(dim 3\) is 3"),
    ("warp/empty batch", lambda: OPS.bilinear_warp(img[:0], flow[:0]), ValueError, r"^image must not be empty.*\(0, 3, 6, 7\)"),
    ("warp/empty height", lambda: OPS.bilinear_warp(img[:, :, :0], flow[:, :, :0]), ValueError, r"^image must not be empty"),
    ("warp/empty channels", lambda: OPS.bilinear_warp(img[:, :0], flow), ValueError, r"^image must not be empty"),
    ("warp/meta device", lambda: OPS.bilinear_warp(img.to(meta), flow.to(meta)), ValueError, r"^image must be on a CPU or CUDA device.*meta"),
    ("warp/flow on another device", lambda: OPS.bilinear_warp(img, flow.to(meta)), ValueError, r"^flow must be on a CPU or CUDA"),
    ("warp/padding reflect", lambda: OPS.bilinear_warp(img, flow, "reflect"), ValueError, r"^padding must be one of \('zeros', 'border'\), got 'reflect'"),
    ("warp/padding None", lambda: OPS.bilinear_warp(img, flow, None), ValueError, r"^padding must be one of"),
    ("ssim/channels differ", lambda: OPS.ssim(img, img[:, :2]), ValueError, r"^y .*is 2 but x's is 3"),
    ("ssim/1 pixel wide", lambda: OPS.ssim(img[..., :1], img[..., :1]), ValueError, r"^x must be at least 2x2 pixels.*\(2, 3, 6, 1\)"),
    ("ssim/y float64", lambda: OPS.ssim(img, img.double()), TypeError, r"^y has dtype torch.float64 but x has torch.float32"),
    ("photometric/alpha NaN", lambda: OPS.photometric_error(img, img, float("nan")), TypeError, r"^alpha must be a finite float, got nan"),
    ("photometric/alpha str", lambda: OPS.photometric_error(img, img, "0.85"), TypeError, r"^alpha must be a finite float, got '0.85' \(str\)"),
    ("photometric/alpha tensor", lambda: OPS.photometric_error(img, img, torch.tensor(0.85)), TypeError, r"^alpha must be a finite float"),
    ("photometric/1 pixel high", lambda: OPS.photometric_error(img[:, :, :1], img[:, :, :1]), ValueError, r"^target must be at least 2x2"),
    ("berhu/threshold 0", lambda: OPS.berhu(img, img, None, 0.0), ValueError, r"^threshold must be a finite number > 0, got 0.0"),
    ("berhu/threshold NaN", lambda: OPS.berhu(img, img, None, float("nan")), ValueError, r"^threshold must be a finite number > 0, got nan"),
    ("berhu/threshold negative", lambda: OPS.berhu(img, img, None, -1), ValueError, r"^threshold must be a finite number > 0"),
    ("berhu/target shape", lambda: OPS.berhu(img, img[:, :2]), ValueError, r"^target must have pred's shape \(2, 3, 6, 7\), got shape \(2, 2, 6, 7\)"),
    ("berhu/mask channels", lambda: OPS.berhu(img, img, torch.ones(2, 2, 6, 7)), ValueError, r"^mask must have 1 or 3 channel"),
    ("berhu/mask height", lambda: OPS.berhu(img, img, torch.ones(2, 1, 5, 7)), ValueError, r"^mask height \(dim 2\) is 5 but pred's is 6"),
    ("berhu/mask list", lambda: OPS.berhu(img, img, [[1.0]]), TypeError, r"^mask must be a torch.Tensor"),
    ("backproject/K_inv NaN", lambda: OPS.backproject(depth, nan33), ValueError, r"^K_inv must be finite, got NaN or Inf"),
    ("backproject/K_inv Inf", lambda: OPS.backproject(depth, K_inv * float("inf")), ValueError, r"^K_inv must be finite"),
    ("backproject/K_inv 4x4", lambda: OPS.backproject(depth, T), ValueError, r"^K_inv must be \(B, 3, 3\), got shape \(2, 4, 4\)"),
    ("backproject/K_inv 2-D", lambda: OPS.backproject(depth, K_inv[0]), ValueError, r"^K_inv must be 3-D \(B, 3, 3\)"),
    ("backproject/K_inv batch", lambda: OPS.backproject(depth, K_inv[:1]), ValueError, r"^K_inv batch size is 1 but the image argument's is 2"),
    ("backproject/K_inv float64", lambda: OPS.backproject(depth, K_inv.double()), TypeError, r"^K_inv has dtype torch.float64"),
    ("backproject/depth 3 channels", lambda: OPS.backproject(img, K_inv), ValueError, r"^depth must have 1 channel"),
    ("rigid_flow/K NaN", lambda: OPS.rigid_flow(depth, nan33, T), ValueError, r"^K must be finite"),
    ("rigid_flow/T Inf", lambda: OPS.rigid_flow(depth, K, T * float("inf")), ValueError, r"^T_src_tgt must be finite"),
    ("rigid_flow/T 3x4", lambda: OPS.rigid_flow(depth, K, T[:, :3]), ValueError, r"^T_src_tgt must be \(B, 4, 4\)"),
    ("rigid_flow/K on meta", lambda: OPS.rigid_flow(depth, K.to(meta), T), ValueError, r"^K must be on a CPU or CUDA"),
    ("depth_normals/1 pixel wide", lambda: OPS.depth_normals(depth[..., :1], K_inv), ValueError, r"^depth must be at least 2x2 pixels"),
    ("depth_normals/K_inv NaN", lambda: OPS.depth_normals(depth, nan33), ValueError, r"^K_inv must be finite"),
    ("cspn/steps 0", lambda: OPS.cspn_propagate(flow, aff, seeds, mask, 0), ValueError, r"^steps must be an int >= 1, got 0"),
    ("cspn/steps float", lambda: OPS.cspn_propagate(flow, aff, seeds, mask, 2.0), TypeError, r"^steps must be an int >= 1, got float 2.0"),
    ("cspn/steps bool", lambda: OPS.cspn_propagate(flow, aff, seeds, mask, True), TypeError, r"^steps must be an int >= 1, got bool"),
    ("cspn/affinity 4 channels", lambda: OPS.cspn_propagate(flow, aff[:, :4], seeds, mask, 2), ValueError, r"^affinity must have 8 channel"),
    ("cspn/seeds channels", lambda: OPS.cspn_propagate(flow, aff, seeds[:, :1], mask, 2), ValueError, r"^seeds must have 2 channel"),
    ("cspn/seed_mask 2 channels", lambda: OPS.cspn_propagate(flow, aff, seeds, mask.repeat(1, 2, 1, 1), 2), ValueError, r"^seed_mask must have 1 channel"),
    ("cspn/seed_mask width", lambda: OPS.cspn_propagate(flow, aff, seeds, mask[..., :4], 2), ValueError, r"^seed_mask width \(dim 3\) is 4"),
    ("cspn/affinity float64", lambda: OPS.cspn_propagate(flow, aff.double(), seeds, mask, 2), TypeError, r"^affinity has dtype torch.float64"),
    ("smoothness/image height", lambda: OPS.edge_aware_smoothness(flow, img[:, :, :5]), ValueError, r"^image height \(dim 2\) is 5 but field's is 6"),
    ("smoothness/image float64", lambda: OPS.edge_aware_smoothness(flow, img.double()), TypeError, r"^image has dtype torch.float64"),
    ("smoothness/field None", lambda: OPS.edge_aware_smoothness(None, img), TypeError, r"^field must be a torch.Tensor"),
]


@pytest.mark.parametrize("call, exc, pattern", [c[1:] for c in BAD_OP_INPUTS], ids=[c[0] for c in BAD_OP_INPUTS])
def test_op_rejects_bad_input(call, exc, pattern):
    with pytest.raises(exc, match=pattern):
        call()


@pytest.mark.parametrize("K_bad", [torch.zeros(2, 3, 3), torch.tensor([[5.0, 0, 3], [0, 5, 2], [0, 0, 0]]).repeat(2, 1, 1)],
                         ids=["zero", "rank 2"])
def test_rigid_flow_rejects_a_singular_K(K_bad):
    with pytest.raises(torch.linalg.LinAlgError):
        R.rigid_flow_ref(depth, K_bad, T)  # the reference refuses it
    with pytest.raises(ValueError, match=r"^K must be invertible"):
        OPS.rigid_flow(depth, K_bad, T)


def test_rigid_flow_names_the_singular_batch_item():
    K_mixed = K.clone()
    K_mixed[1, 2] = 0.0
    with pytest.raises(ValueError, match=r"^K must be invertible.* at batch index \[1\] of shape \(2, 3, 3\)"):
        OPS.rigid_flow(depth, K_mixed, T)
    flow_ref, _ = R.rigid_flow_ref(depth[:1], K_mixed[:1], T[:1])  # the invertible item alone still runs
    assert_same(OPS.rigid_flow(depth[:1], K_mixed[:1], T[:1])[0], flow_ref, torch.float32, "flow")


def test_kernels_ssim_attribute_stays_the_op():
    """Regression: the op module was once named kernels.ssim, and importing it rebound the package
    attribute ``kernels.ssim`` from the function to the module."""
    x = torch.rand(1, 1, 4, 4)
    kernels.photometric_error(x, x)
    assert callable(kernels.ssim) and kernels.ssim(x, x).shape == x.shape


# ----------------------------------------------------------------------------------------------
# ops: NaN and Inf in data tensors


def _poison(t: torch.Tensor, kind: str) -> torch.Tensor:
    """A copy of ``t`` with NaN (or +Inf and -Inf) at interior pixels of different batch items and
    channels (off the image border: see test_warp_reference_leaks_nan_from_outside_corners)."""
    t = t.detach().clone()
    H, W = t.shape[-2:]
    c = t.shape[1] - 1
    if kind == "nan":
        t[0, 0, 2, 3] = t[-1, c, H - 3, 2] = float("nan")
    else:
        t[-1, c, H - 3, 2] = float("inf")
        t[0, 0, 3, W - 2] = -float("inf")
    return t


def _nan_cases():
    """(id, op, ref, args, index of the poisoned argument, indices to differentiate)."""
    g = torch.Generator().manual_seed(3)
    B, C, H, W = 2, 2, 7, 8
    x = torch.rand(B, C, H, W, generator=g, dtype=torch.float64)
    y = torch.rand(B, C, H, W, generator=g, dtype=torch.float64)
    f = torch.randn(B, 2, H, W, generator=g, dtype=torch.float64)
    d = 1 + torch.rand(B, 1, H, W, generator=g, dtype=torch.float64)
    Km = torch.tensor([[6.0, 0, 3.5], [0, 6.0, 3.0], [0, 0, 1]], dtype=torch.float64).repeat(B, 1, 1)
    Tm = torch.eye(4, dtype=torch.float64).repeat(B, 1, 1)
    Tm[:, 0, 3] = 0.1
    a = torch.randn(B, 8, H, W, generator=g, dtype=torch.float64)
    s = torch.randn(B, C, H, W, generator=g, dtype=torch.float64)
    m = (torch.rand(B, 1, H, W, generator=g) > 0.7).double()
    Ki = torch.linalg.inv(Km)
    return [
        ("bilinear_warp zeros/image", OPS.bilinear_warp, R.bilinear_warp_ref, (x, f, "zeros"), 0, (0, 1)),
        ("bilinear_warp border/image", OPS.bilinear_warp, R.bilinear_warp_ref, (x, f, "border"), 0, (0, 1)),
        ("ssim/x", OPS.ssim, R.ssim_ref, (x, y), 0, (0, 1)),
        ("photometric_error/warped", OPS.photometric_error, R.photometric_error_ref, (x, y), 1, (0, 1)),
        ("berhu/pred", OPS.berhu, R.berhu_ref, (x, y), 0, (0, 1)),
        ("berhu/mask", OPS.berhu, R.berhu_ref, (x, y, m.expand(B, C, H, W).clone()), 2, (0, 1)),
        ("edge_aware_smoothness/field", OPS.edge_aware_smoothness, R.edge_aware_smoothness_ref, (x, y), 0, (0,)),
        ("edge_aware_smoothness/image", OPS.edge_aware_smoothness, R.edge_aware_smoothness_ref, (x, y), 1, (0,)),
        ("backproject/depth", OPS.backproject, R.backproject_ref, (d, Ki), 0, (0, 1)),
        ("rigid_flow/depth", OPS.rigid_flow, R.rigid_flow_ref, (d, Km, Tm), 0, (0, 2)),
        ("depth_normals/depth", OPS.depth_normals, R.depth_normals_ref, (d, Ki), 0, (0,)),
        ("cspn_propagate/flow0", OPS.cspn_propagate, R.cspn_propagate_ref, (x, a, s, m, 3), 0, (0, 1)),
        ("cspn_propagate/affinity", OPS.cspn_propagate, R.cspn_propagate_ref, (x, a, s, m, 3), 1, (0, 1)),
        ("cspn_propagate/seeds", OPS.cspn_propagate, R.cspn_propagate_ref, (x, a, s, m, 3), 2, (0, 1)),
    ]


NAN_CASES = _nan_cases()


def _run(fn, args, wrt, upstream_seed=5):
    args = tuple(a.detach().clone().requires_grad_(i in wrt) if torch.is_tensor(a) else a for i, a in enumerate(args))
    out = fn(*args)
    out = out if isinstance(out, tuple) else (out,)
    g = torch.Generator().manual_seed(upstream_seed)
    up = torch.randn(out[0].shape, generator=g, dtype=out[0].dtype)
    grads = torch.autograd.grad(out[0], [args[i] for i in wrt], up)
    return [o.detach() for o in out], grads


@pytest.mark.parametrize("kind", ["nan", "inf"])
@pytest.mark.parametrize("case", NAN_CASES, ids=[c[0] for c in NAN_CASES])
def test_nonfinite_data_propagates_like_the_reference(case, kind):
    """NaN: the same output and gradient elements are NaN as in the reference, the rest equal it.
    ±Inf: outputs non-finite exactly where the reference's are, the rest equal (gradients are not
    compared: the reference's own Inf gradients carry autograd artefacts such as torch.where's
    0 * NaN in berhu)."""
    name, op, ref, args, k, wrt = case
    args = tuple(_poison(a, kind) if i == k else a for i, a in enumerate(args))
    out, grads = _run(op, args, wrt)
    out_ref, grads_ref = _run(ref, args, wrt)
    for o, o_ref in zip(out, out_ref):
        if kind == "inf":
            o, o_ref = (torch.where(torch.isfinite(t), t, torch.full_like(t, float("nan"))) for t in (o, o_ref))
        assert_same(o, o_ref, torch.float64, f"{name} output")
    if kind == "nan":
        if name != "berhu/mask":  # a NaN mask value excludes (test_nan_mask_excludes_in_berhu)
            assert any(torch.isnan(o).any() for o in out), "the NaN did not reach the output"
        for i, gr, gr_ref in zip(wrt, grads, grads_ref):
            assert_same(gr, gr_ref, torch.float64, f"{name} gradient of argument {i}")


def test_nan_mask_excludes_in_berhu():
    """berhu's documented rule: a NaN mask value excludes its element, as in the reference."""
    x, y = torch.rand(1, 1, 4, 4, dtype=torch.float64), torch.rand(1, 1, 4, 4, dtype=torch.float64)
    m = torch.ones(1, 1, 4, 4, dtype=torch.float64)
    m[0, 0, 1, 2] = float("nan")
    keep = m.nan_to_num(0.0)
    assert torch.isfinite(OPS.berhu(x, y, m))
    assert_same(OPS.berhu(x, y, m), OPS.berhu(x, y, keep), torch.float64, "NaN mask = 0 mask")
    assert_same(OPS.berhu(x, y, m), R.berhu_ref(x, y, m), torch.float64, "vs reference")


def _grid_sample_warp(image, flow, padding):
    B, C, H, W = image.shape
    y, x = torch.meshgrid(torch.arange(H, dtype=image.dtype), torch.arange(W, dtype=image.dtype), indexing="ij")
    grid = torch.stack([2 * (x + flow[:, 0]) / (W - 1) - 1, 2 * (y + flow[:, 1]) / (H - 1) - 1], -1)
    return F.grid_sample(image, grid, mode="bilinear", padding_mode=padding, align_corners=True)


def _outside_samples_and_border_nan():
    image = torch.rand(1, 1, 5, 6, dtype=torch.float64)
    image[0, 0, 0, 0] = float("nan")  # a border pixel: out-of-image corners clamp onto it
    flow = torch.zeros(1, 2, 5, 6, dtype=torch.float64)
    flow[0, 0] = -10.0  # every sample lands 10 px left of the image
    return image, flow


def test_warp_zeros_padding_never_reads_outside_corners():
    """A sample wholly outside the image reads zeros (zeros padding), whatever the border pixels
    hold: the op agrees with grid_sample."""
    image, flow = _outside_samples_and_border_nan()
    warped, valid = OPS.bilinear_warp(image, flow, "zeros")
    assert torch.equal(warped, torch.zeros_like(warped)) and not valid.any()
    assert torch.equal(warped, _grid_sample_warp(image, flow, "zeros"))


def test_warp_reference_never_reads_outside_corners():
    """The reference too: no NaN from a clamped out-of-image corner (NaN * 0 is NaN)."""
    image, flow = _outside_samples_and_border_nan()
    warped, _ = R.bilinear_warp_ref(image, flow, "zeros")
    assert torch.equal(warped, _grid_sample_warp(image, flow, "zeros"))


def _nan_flow():
    image = torch.rand(1, 2, 5, 6, dtype=torch.float64)
    flow = torch.randn(1, 2, 5, 6, dtype=torch.float64)
    flow[0, 0, 1, 1] = float("nan")
    flow[0, 1, 3, 4] = float("nan")
    return image, flow


@pytest.mark.parametrize("padding", ["zeros", "border"])
def test_warp_nan_flow_gives_nan_at_its_pixel_only(padding):
    image, flow = _nan_flow()
    image.requires_grad_()
    flow.requires_grad_()
    warped, valid = OPS.bilinear_warp(image, flow, padding)
    bad = torch.isnan(flow).any(1, keepdim=True)
    assert torch.equal(torch.isnan(warped), bad.expand_as(warped)), "NaN exactly where the flow is NaN"
    assert not valid[bad].any()
    clean = flow.detach().masked_fill(bad.expand_as(flow), 0.0)
    ref, _ = R.bilinear_warp_ref(image.detach(), clean, padding)
    assert_same(warped.detach().masked_fill(bad.expand_as(warped), 0), ref.masked_fill(bad.expand_as(ref), 0),
                torch.float64, "other pixels")
    gi, gf = torch.autograd.grad(warped, [image, flow], torch.ones_like(warped))
    assert torch.isfinite(gi).all(), "a NaN flow scatters nothing into the image gradient"
    assert torch.equal(torch.isnan(gf), bad.expand_as(gf))


@pytest.mark.parametrize("padding", ["zeros", "border"])
def test_warp_reference_nan_flow_follows_the_op(padding):
    """The reference's rule for a NaN flow is the op's, element for element: NaN at its pixel
    (valid 0), a NaN flow gradient there in both channels, a finite image gradient."""
    image, flow = _nan_flow()
    (warped, valid), grads = _run(OPS.bilinear_warp, (image, flow, padding), (0, 1))
    (warped_ref, valid_ref), grads_ref = _run(R.bilinear_warp_ref, (image, flow, padding), (0, 1))
    bad = torch.isnan(flow).any(1, keepdim=True)
    assert torch.equal(torch.isnan(warped_ref), bad.expand_as(warped_ref)) and torch.isfinite(grads_ref[0]).all()
    for what, a, e in (("warped", warped, warped_ref), ("valid", valid, valid_ref),
                       ("image gradient", grads[0], grads_ref[0]), ("flow gradient", grads[1], grads_ref[1])):
        assert_same(a, e, torch.float64, what)


@pytest.mark.parametrize("padding", ["zeros", "border"])
def test_warp_reference_infinite_flow_samples_outside(padding):
    """An infinite flow samples outside: 0 (zeros) or the edge (border) in the op and the reference."""
    image = torch.rand(1, 2, 5, 6, dtype=torch.float64)
    flow = torch.randn(1, 2, 5, 6, dtype=torch.float64)
    flow[0, 0, 2, 2], flow[0, 1, 0, 5] = float("inf"), -float("inf")
    warped, valid = OPS.bilinear_warp(image, flow, padding)
    warped_ref, valid_ref = R.bilinear_warp_ref(image, flow, padding)
    assert torch.isfinite(warped_ref).all() and not valid_ref[0, 0, 2, 2] and not valid_ref[0, 0, 0, 5]
    assert_same(warped, warped_ref, torch.float64, "warped")
    assert torch.equal(valid, valid_ref)


# ----------------------------------------------------------------------------------------------
# datasets


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    return tiny_dataset(tmp_path_factory.getbasetemp())


@pytest.fixture
def copy_of_tiny(tiny, tmp_path) -> Path:
    dst = tmp_path / "tiny"
    shutil.copytree(tiny, dst)
    return dst


def _syn(root, **kw):
    from data.sequences import SyntheticSequences

    return SyntheticSequences(root, size=kw.pop("size", (32, 32)), **kw)


def _edit_line(path: Path, line: int, text: str) -> None:
    lines = path.read_text().splitlines()
    lines[line] = text
    path.write_text("\n".join(lines) + "\n")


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


# ----------------------------------------------------------------------------------------------
# the command lines: train.py, eval.py, data.synthetic, data.export_frames, bench/


def _bound_cases():
    """(key, bound, inclusive, float field) of every configs.BOUNDS entry, in every section."""
    import typing

    import configs

    sections = {configs.StageConfig: ("stage1", "stage3"), configs.DataConfig: ("data",)}
    return [(f"{section}.{name}", lo, inclusive, typing.get_type_hints(cls)[name] is float)
            for cls, fields in configs.BOUNDS.items() for name, (lo, inclusive) in fields.items()
            for section in sections[cls]]


BOUND_CASES = _bound_cases()


@pytest.mark.parametrize("key, lo, inclusive, is_float", BOUND_CASES, ids=[c[0] for c in BOUND_CASES])
def test_config_rejects_values_out_of_range(key, lo, inclusive, is_float):
    import re

    from configs import ConfigError, load_config

    kind = float if is_float else int
    refused = [kind(lo - 1 if inclusive else lo)] + ([float("nan"), float("inf")] if is_float else [])
    for bad in refused:
        pattern = rf"^{re.escape(key)}: must be {'>=' if inclusive else '>'} {lo}, got {re.escape(repr(bad))}$"
        with pytest.raises(ConfigError, match=pattern):
            load_config(None, [f"{key}={bad!r}"])
    accepted = kind(lo if inclusive else lo + 0.5)
    section, name = key.split(".")
    assert getattr(getattr(load_config(None, [f"{key}={accepted!r}"]), section), name) == accepted


@pytest.mark.parametrize("text, needle", [
    ("name: x\nstage1: [1, 2\n", r"bad\.yaml: YAML error at line 3, column 1: while parsing a flow sequence"),
    ("name: !!python/object/apply:os.getcwd []\n", r"bad\.yaml: YAML error at line 1, column 7: .*python/object/apply"),
    ("\tname: x\n", r"bad\.yaml: YAML error at line 1, column 1: .*'\\t'"),
], ids=["unclosed list", "python tag", "tab"])
def test_config_names_the_file_of_a_yaml_error(tmp_path, text, needle):
    from configs import ConfigError, load_config

    (tmp_path / "bad.yaml").write_text(text)
    with pytest.raises(ConfigError, match=needle) as info:
        load_config(tmp_path / "bad.yaml")
    assert "\n" not in str(info.value), "one line: the script prints it as its last stderr line"
    with pytest.raises(ConfigError, match=r"^--set name=\{a: YAML error in the value at line 1, column 3"):
        load_config(None, ["name={a"])


SCRIPT_CASES = (
    "train/unknown key in the config", "train/wrong type in the config", "train/--set wrong type",
    "train/--set unknown key", "train/--set without =", "train/--set bad choice", "train/missing config file",
    "train/malformed YAML file", "train/malformed --set value", "train/python tag in YAML", "train/ckpt_every 0",
    "train/device cuda without CUDA", "train/device tpu", "train/data.root missing", "train/data.root empty",
    "train/NaN in intrinsics", "train/NaN in a pose", "train/--out holds a run", "train/--resume with other models",
    "train/checkpoint from another config", "train/truncated checkpoint", "train/checkpoint of another kind",
    "train/--resume with no run",
    "eval/no arguments", "eval/--run missing", "eval/--run without stage3.pt", "eval/--run whose data is gone",
    "eval/--run with another config's checkpoint", "eval/--checkpoint truncated", "eval/--checkpoint without --data",
    "eval/--checkpoint bad --dataset", "eval/predict --input missing", "eval/predict with a stage1 checkpoint",
    "synthetic/preview --data missing", "export_frames/--root missing", "bench_all/--only unknown",
    "summarize/not a results file",
)


def _script_cases(work: Path, tiny: Path, ref: Path, ref_cache: Path) -> dict:
    """Every hostile script invocation: id -> (argv, needles of the last stderr line).

    ``ref`` is a finished FULL_SHORT run; cases that need a run folder get their own copy, and
    every training case its own copy of the reference's seed cache (concurrent runs must not fill
    one cache).
    """
    cfg, runs = work / "cfg", work / "runs"
    cfg.mkdir()
    runs.mkdir()
    tiny_yaml = Path(__file__).resolve().parents[2] / "configs" / "tiny.yaml"
    (cfg / "unknown_key.yaml").write_text(f"base: {tiny_yaml}\nstage1: {{stepz: 3}}\n")
    (cfg / "wrong_type.yaml").write_text(f"base: {tiny_yaml}\ndata: {{height: 4.5}}\n")
    (cfg / "malformed.yaml").write_text("name: x\nstage1: [1, 2\n")
    (cfg / "python_tag.yaml").write_text("name: !!python/object/apply:os.getcwd []\n")

    def train(out, sets=(), config=None, root=tiny, resume=False):
        cache = work / "cache" / out
        shutil.copytree(ref_cache, cache)
        args = train_cmd(runs / out, root, cache, sets, resume)
        if config is not None:
            args[args.index("configs/tiny.yaml")] = str(config)
        return args

    def copy_run(name):
        shutil.copytree(ref, runs / name)
        return runs / name

    nan_K, nan_pose, empty = work / "nan_intrinsics", work / "nan_pose", work / "empty_root"
    shutil.copytree(tiny, nan_K)
    _edit_line(nan_K / "seq_000/intrinsics.txt", 0, "nan 0 31.5")
    shutil.copytree(tiny, nan_pose)
    _edit_line(nan_pose / "seq_000/poses.txt", 3, " ".join(["nan"] * 16))
    empty.mkdir()
    copy_run("again")
    copy_run("other_models")
    # a stage3.pt copied in from a run with another model config
    other = copy_run("other_ckpt")
    ck = torch.load(other / "stage3.pt", map_location="cpu", weights_only=True)
    ck["config"]["depth"]["encoder_width"] = 8
    torch.save(ck, other / "stage3.pt")
    # a truncated checkpoint (disk damage; a kill cannot leave one, see test_faults)
    trunc = copy_run("truncated_ckpt")
    data = (trunc / "stage3.pt").read_bytes()
    (trunc / "stage3.pt").write_bytes(data[: len(data) // 3])
    # a valid torch file that is not a checkpoint
    foreign = copy_run("foreign_ckpt")
    torch.save({"weights": torch.zeros(3)}, foreign / "stage3.pt")
    no_ckpt = runs / "no_stage3"
    no_ckpt.mkdir()
    shutil.copy(ref / "config.yaml", no_ckpt / "config.yaml")
    gone = copy_run("data_gone")
    (gone / "config.yaml").write_text((gone / "config.yaml").read_text().replace(str(tiny), str(work / "deleted_set")))
    ev = ["eval.py"]
    predict = ev + ["predict", "--input", str(tiny / "seq_000" / "rgb"), "--out", str(work / "pred"), "--checkpoint"]
    cases = {
        "train/unknown key in the config": (train("a", config=cfg / "unknown_key.yaml"), ["unknown config key", "stage1.stepz"]),
        "train/wrong type in the config": (train("b", config=cfg / "wrong_type.yaml"), ["data.height", "integer", "4.5"]),
        "train/--set wrong type": (train("c", ["stage1.steps=abc"]), ["stage1.steps", "expected an integer", "abc"]),
        "train/--set unknown key": (train("d", ["stage1.stepz=3"]), ["unknown config key", "stage1.stepz"]),
        "train/--set without =": (train("e", ["stage1.steps"]), ["--set expects key=value", "stage1.steps"]),
        "train/--set bad choice": (train("f", ["supervision=magic"]), ["supervision", "must be one of", "magic"]),
        "train/missing config file": (train("g", config=cfg / "nope.yaml"), ["nope.yaml", "does not exist"]),
        "train/malformed YAML file": (train("h", config=cfg / "malformed.yaml"), ["malformed.yaml"]),
        "train/malformed --set value": (train("i", ["name=[1"]), ["--set", "name"]),
        "train/python tag in YAML": (train("j", config=cfg / "python_tag.yaml"), ["python_tag.yaml"]),
        "train/ckpt_every 0": (train("k", [*SHORT_RUN, "stage3.ckpt_every=0", "stage3.steps=1"]), ["ckpt_every"]),
        "train/device cuda without CUDA": (train("l", ["device=cuda"]), ["cuda", "not available"]),
        "train/device tpu": (train("m", ["device=tpu"]), ["device", "tpu"]),
        "train/data.root missing": (train("n", root=work / "no_such_set"), ["no_such_set", "does not exist"]),
        "train/data.root empty": (train("o", root=empty), ["empty_root", "holds no sequence folder"]),
        "train/NaN in intrinsics": (train("p", root=nan_K), ["intrinsics.txt", "finite"]),
        "train/NaN in a pose": (train("q", root=nan_pose), ["poses.txt line 4", "non-finite"]),
        "train/--out holds a run": (train("again", FULL_SHORT), ["already holds a run", "--resume"]),
        "train/--resume with other models": (train("other_models", [*FULL_SHORT, "depth.encoder_width=8"], resume=True),
                                             ["--resume with a config whose models differ"]),
        "train/checkpoint from another config": (train("other_ckpt", FULL_SHORT, resume=True),
                                                 ["stage3.pt", "another model config", "encoder_width"]),
        "train/truncated checkpoint": (train("truncated_ckpt", FULL_SHORT, resume=True), ["stage3.pt", "cannot be read"]),
        "train/checkpoint of another kind": (train("foreign_ckpt", FULL_SHORT, resume=True),
                                             ["stage3.pt", "not a movingindoor checkpoint"]),
        "train/--resume with no run": (train("never_trained", FULL_SHORT, resume=True),
                                       ["--resume", "never_trained holds no run to resume"]),
        "eval/no arguments": (ev, ["give --run RUN_DIR"]),
        "eval/--run missing": (ev + ["--run", str(work / "no_run")], ["no_run", "is not a run folder"]),
        "eval/--run without stage3.pt": (ev + ["--run", str(no_ckpt)], ["stage3.pt", "does not exist"]),
        "eval/--run whose data is gone": (ev + ["--run", str(gone)], ["deleted_set", "does not exist"]),
        "eval/--run with another config's checkpoint": (ev + ["--run", str(other)], ["another model config"]),
        "eval/--checkpoint truncated": (ev + ["--checkpoint", str(trunc / "stage3.pt"), "--data", str(tiny),
                                              "--dataset", "synthetic"], ["stage3.pt", "cannot be read"]),
        "eval/--checkpoint without --data": (ev + ["--checkpoint", str(ref / "stage3.pt")], ["--checkpoint needs --data"]),
        "eval/--checkpoint bad --dataset": (ev + ["--checkpoint", str(ref / "stage3.pt"), "--data", str(tiny),
                                                  "--dataset", "nyu"], ["data.dataset", "must be one of"]),
        "eval/predict --input missing": (ev + ["predict", "--checkpoint", str(ref / "stage3.pt"), "--input",
                                               str(work / "no_video.mp4"), "--out", str(work / "pred0")],
                                         ["no_video.mp4", "neither a folder of images nor a video"]),
        "eval/predict with a stage1 checkpoint": (predict + [str(ref / "stage1.pt")], ["stage1.pt"]),
        "synthetic/preview --data missing": (["-m", "data.synthetic", "preview", "--data", str(work / "no_such_set"),
                                              "--out", str(work / "p.png")], ["no_such_set", "is not a folder"]),
        "export_frames/--root missing": (["-m", "data.export_frames", "--dataset", "tum", "--root",
                                          str(work / "no_such_set"), "--out", str(work / "frames")],
                                         ["no_such_set", "does not exist"]),
        "bench_all/--only unknown": (["bench/bench_all.py", "--tiny", "--only", "nosuchop"], ["--only", "nosuchop"]),
        "summarize/not a results file": (["bench/summarize.py", str(tiny / "meta.json")],
                                         ["meta.json", "is not a bench_all.py result"]),
    }
    assert set(cases) == set(SCRIPT_CASES)
    return cases


@pytest.fixture(scope="module")
def script_results(tmp_path_factory, tiny):
    """All hostile script runs, three at a time (each is mostly interpreter and torch start-up)."""
    base = tmp_path_factory.getbasetemp()
    ref = finished_run(base)
    cases = _script_cases(tmp_path_factory.mktemp("hostile_scripts"), tiny, ref, base / "cache")
    with ThreadPoolExecutor(max_workers=3) as pool:
        futures = {k: pool.submit(run_script, argv, 300) for k, (argv, _) in cases.items()}
        return {k: (f.result(), cases[k][1]) for k, f in futures.items()}


@pytest.mark.parametrize("case", SCRIPT_CASES)
def test_script_fails_clearly(case, script_results):
    if case == "train/device cuda without CUDA" and torch.cuda.is_available():
        pytest.skip("CUDA is available here")
    proc, needles = script_results[case]
    assert_user_error(proc.returncode, proc.stderr, *needles)


# In process (``main(argv)``, no interpreter start-up): the other mistakes of each command line.


@pytest.fixture(scope="module")
def made(tmp_path_factory, tiny) -> dict:
    """Files the in-process cases point at: a finished run, a truncated and a foreign checkpoint and
    one holding a Python object, folders (empty, one frame, not a dataset, a video folder: no poses),
    two results files of different cards."""
    from data.export_frames import export_frames

    work = tmp_path_factory.mktemp("hostile_cli")
    ref = finished_run(tmp_path_factory.getbasetemp())
    data = (ref / "stage3.pt").read_bytes()
    (work / "truncated.pt").write_bytes(data[: len(data) // 3])
    torch.save({"weights": torch.zeros(3)}, work / "foreign.pt")
    torch.save({"models": {"depth": _PythonObject(), "pose": {}}, "step": 1}, work / "object.pt")
    export_frames("synthetic", tiny, work / "video", sequence="seq_000", show_progress=False)
    (work / "empty").mkdir()
    (work / "frames").mkdir()
    shutil.copy(tiny / "seq_000" / "rgb" / "000000.png", work / "frames")
    (work / "other").mkdir()
    (work / "other" / "notes.txt").write_text("not a synthetic set")
    for card in ("A", "B"):
        (work / f"{card}.json").write_text(json.dumps({"environment": {"card": card}, "results": []}))
    return {"ref": ref, "tiny": tiny, **{p.name: p for p in work.iterdir()}}


class _PythonObject:
    """Pickled by reference into a checkpoint: ``torch.load(weights_only=True)`` refuses it."""


def _cli_cases():
    """(id, module, argv from the files of ``made``, needles of the error line)."""
    ckpt = lambda f: lambda m: [*f(m), "--data", m["tiny"], "--dataset", "synthetic"]  # noqa: E731
    predict = lambda f: lambda m: ["predict", "--checkpoint", f(m), "--input", m["frames"], "--out", m["empty"] / "p"]  # noqa: E731
    return [
        ("train/no arguments", "train", lambda m: [], ["the following arguments are required: --config"]),
        ("train/flow_gt on a dataset without poses", "train",
         lambda m: train_cmd(m["empty"] / "run", m["video"], m["empty"] / "cache",
                             [*SHORT_RUN, "supervision=flow_gt", "data.dataset=video"])[1:],
         ["supervision: flow_gt needs", "video", "no poses"]),
        ("eval/--checkpoint of stage 1", "eval", ckpt(lambda m: ["--checkpoint", m["ref"] / "stage1.pt"]),
         ["stage1.pt", "needs a stage-3 checkpoint"]),
        ("eval/--checkpoint holding a Python object", "eval", ckpt(lambda m: ["--checkpoint", m["object.pt"]]),
         ["object.pt", "cannot be read safely"]),
        ("eval/--data missing", "eval", lambda m: ["--checkpoint", m["ref"] / "stage3.pt", "--data", m["empty"] / "no",
                                                   "--dataset", "synthetic"], ["--data", "no does not exist"]),
        ("train/--out cannot be made a folder", "train",
         lambda m: train_cmd(m["A.json"] / "run", m["tiny"], m["empty"] / "cache", SHORT_RUN)[1:],
         ["--out", "A.json/run cannot be made a folder"]),
        ("eval/--out in a missing folder", "eval", lambda m: ["--run", m["ref"], "--out", m["empty"] / "no" / "m.json"],
         ["--out", "does not exist"]),
        ("eval/predict --out is a file", "eval", lambda m: ["predict", "--checkpoint", m["ref"] / "stage3.pt", "--input",
                                                            m["frames"], "--out", m["A.json"]],
         ["A.json cannot be made a folder"]),
        ("eval/--checkpoint missing", "eval", ckpt(lambda m: ["--checkpoint", m["empty"] / "no.pt"]),
         ["no.pt", "does not exist"]),
        ("eval/--checkpoint of another kind", "eval", ckpt(lambda m: ["--checkpoint", m["foreign.pt"]]),
         ["foreign.pt", "not a movingindoor checkpoint"]),
        ("eval/predict truncated checkpoint", "eval", predict(lambda m: m["truncated.pt"]),
         ["truncated.pt", "cannot be read", "truncated"]),
        ("eval/predict --input empty", "eval", lambda m: ["predict", "--checkpoint", m["ref"] / "stage3.pt", "--input",
                                                          m["empty"], "--out", m["empty"] / "p"], ["empty", "holds no .png"]),
        ("eval/predict without --out", "eval", lambda m: ["predict", "--checkpoint", m["ref"] / "stage3.pt", "--input",
                                                          m["frames"]], ["eval.py predict", "--out"]),
        ("eval/predict --device tpu", "eval", lambda m: [*predict(lambda m: m["ref"] / "stage3.pt")(m), "--device", "tpu"],
         ["'tpu' is not a device"]),
        ("synthetic/unknown preset", "data.synthetic", lambda m: ["--preset", "huge", "--out", m["empty"] / "s"],
         ["--preset", "invalid choice", "huge"]),
        ("synthetic/negative seed", "data.synthetic", lambda m: ["--preset", "tiny", "--seed", "-1", "--out", m["empty"]],
         ["--seed must be >= 0"]),
        ("synthetic/--device tpu", "data.synthetic", lambda m: ["--preset", "tiny", "--device", "tpu", "--out", m["empty"]],
         ["--device tpu", "invalid device"]),
        ("synthetic/--out holds something else", "data.synthetic", lambda m: ["--preset", "tiny", "--out", m["other"]],
         ["other", "exists and does not hold this set"]),
        ("synthetic/preview unknown sequence", "data.synthetic", lambda m: ["preview", "--data", m["tiny"], "--sequence",
                                                                           "seq_9", "--out", m["empty"] / "p.png"],
         ["seq_9", "not a synthetic sequence folder"]),
        ("synthetic/preview of a folder without sequences", "data.synthetic",
         lambda m: ["preview", "--data", m["other"], "--out", m["empty"] / "p.png"], ["other", "holds no sequence folder"]),
        ("export_frames/unknown --dataset", "data.export_frames", lambda m: ["--dataset", "nyu", "--root", m["tiny"],
                                                                            "--out", m["empty"] / "f"],
         ["--dataset", "invalid choice", "nyu"]),
        ("export_frames/several sequences", "data.export_frames", lambda m: ["--dataset", "synthetic", "--root", m["tiny"],
                                                                            "--out", m["empty"] / "f"],
         ["2 sequences", "choose one with --sequence"]),
        ("export_frames/--out holds frames", "data.export_frames",
         lambda m: ["--dataset", "synthetic", "--root", m["tiny"], "--sequence", "seq_000", "--out", m["frames"]],
         ["frames", "already holds frames"]),
        ("export_frames/--height without --width", "data.export_frames",
         lambda m: ["--dataset", "synthetic", "--root", m["tiny"], "--out", m["empty"] / "f", "--height", "32"],
         ["give both --height and --width"]),
        ("bench_all/--sizes malformed", "bench.bench_all", lambda m: ["--sizes", "8x192"], ["'8x192'", "BxHxW"]),
        ("bench_cspn/--sizes it does not run", "bench.bench_cspn", lambda m: ["--tiny", "--sizes", "9x9x9"],
         ["--sizes 9x9x9", "this benchmark runs 2x12x16"]),
        ("bench_geometry/--ops unknown", "bench.bench_geometry", lambda m: ["--tiny", "--ops", "nosuch"],
         ["--ops", "nosuch"]),
        ("bench_warping/--device tpu", "bench.bench_warping", lambda m: ["--device", "tpu"], ["--device 'tpu'"]),
        ("bench_host/--size malformed", "bench.bench_host", lambda m: ["--size", "1x6"], ["'1x6'", "BxHxW"]),
        ("profile_ops/--ncu-summary missing", "bench.profile_ops", lambda m: ["--ncu-summary", m["empty"] / "ncu.csv"],
         ["ncu.csv"]),
        ("profile_ops/--only unknown", "bench.profile_ops", lambda m: ["--device", "cpu", "--size", "1x4x4", "--only",
                                                                       "nosuch"], ["--only", "nosuch"]),
        ("summarize/missing file", "bench.summarize", lambda m: [m["empty"] / "r.json"], ["r.json", "does not exist"]),
        ("summarize/two cards", "bench.summarize", lambda m: [m["A.json"], m["B.json"]], ["different cards", "'A', 'B'"]),
        ("summarize/no file", "bench.summarize", lambda m: [], ["the following arguments are required: paths"]),
    ]


CLI_CASES = _cli_cases()


@pytest.mark.parametrize("case, module, argv, needles", CLI_CASES, ids=[c[0] for c in CLI_CASES])
def test_command_line_mistake_in_process(case, module, argv, needles, made, capsys):
    import importlib

    line = user_error_in_process(importlib.import_module(module).main, argv(made), capsys)
    for n in needles:
        assert n.lower() in line.lower(), f"{line!r} does not name {n!r}"


def test_ptxas_report_without_ptxas(monkeypatch, capsys):
    from bench import ptxas_report

    monkeypatch.setenv("PATH", "")
    assert "ptxas is not on PATH" in user_error_in_process(ptxas_report.main, [], capsys)


def test_a_bug_keeps_its_traceback(monkeypatch, capsys):
    """Only a UserError becomes an error: line: any other exception is a bug and propagates."""
    import cli
    from bench import summarize

    monkeypatch.setattr(summarize, "load", lambda paths: {}["environment"])  # a KeyError, as a bug would raise
    with pytest.raises(KeyError):
        summarize.main(["x.json"])
    assert "error:" not in capsys.readouterr().err

    @cli.entry_point
    def main(argv):
        raise ValueError("a bug")

    with pytest.raises(ValueError, match="a bug"):
        main([])
