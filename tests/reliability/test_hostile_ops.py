"""Hostile inputs to the ops: wrong types, shapes, dtypes, devices and values get a clear error,
and NaN / ±Inf in data tensors propagate exactly as in the plain-torch reference.

What "a clear error" means here: the documented exception type (``TypeError`` for a wrong type or
dtype, ``ValueError`` for a wrong shape, size, device or value) whose message starts with the
offending argument's name and, for tensors, states its shape, dtype and device. Data tensors
(images, flows, depth, fields, affinities) are not scanned for NaN (that would cost a host sync):
NaN propagates exactly as in the plain-torch reference (the same output and gradient elements are
NaN, every other element equals the reference), ±Inf gives non-finite outputs exactly where the
reference has them. Camera matrices (K, K_inv, T_src_tgt) are checked for finiteness.

The datasets are in ``test_hostile_data.py``, the command lines in ``test_hostile_cli.py``; the
table of what was tried, with the outcome of each, is in ``tests/reliability/README.md``.
"""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from reliability_support import assert_same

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
