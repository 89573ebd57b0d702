"""Property tests: every op against its plain-torch reference on hypothesis-drawn cases.

Each case draws the batch (1 or 2), the channels, H and W in 1..12 (1 and 2 included), the dtype
(float32, float64), a memory layout for every image-like input (contiguous, transposed storage,
channels_last, a storage offset, a stride-2 view, a batch-expanded view) and the op's special values:
flows that leave the image (up to 3 image sizes) or land exactly on pixels, zero and negative
depth, points behind the source camera, zero and sub-epsilon affinities, masks all zero, all one,
fractional, bool. The tensors themselves come from a torch generator seeded by the case, so the
values stay well-conditioned while hypothesis explores the structure.

Each op must equal its reference forward and backward (the same random upstream gradient) with NaN
and Inf at exactly the same elements (:func:`reliability_support.assert_same`), or raise the error
its docstring documents (ssim, photometric_error and depth_normals need H, W >= 2).

Examples are derandomised (a fixed sequence, so CI is reproducible) and there is no example
database; ``RELIABILITY_EXAMPLES=<n>`` sets the examples per test and ``RELIABILITY_EXPLORE=1``
draws fresh random cases each run. The number of cases each test ran is printed by
``pytest --hypothesis-show-statistics``.
"""
from __future__ import annotations

import os

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from reliability_support import assert_same

import kernels
from kernels import reference as R

OPS = kernels.ops("warp")

N_EXAMPLES = int(os.environ.get("RELIABILITY_EXAMPLES", "120"))
SETTINGS = settings(
    max_examples=N_EXAMPLES,
    deadline=None,
    database=None,
    derandomize=not os.environ.get("RELIABILITY_EXPLORE"),
    suppress_health_check=[HealthCheck.too_slow],
)
LAYOUTS = ("contiguous", "transposed", "channels_last", "offset", "strided", "expanded")

sizes = st.integers(1, 12)
batch = st.integers(1, 2)
dtypes = st.sampled_from([torch.float32, torch.float64])
layouts = st.sampled_from(LAYOUTS)
seeds = st.integers(0, 2**31 - 1)


def with_layout(t: torch.Tensor, layout: str, grad: bool) -> torch.Tensor:
    """``t``'s values in ``layout`` (for "expanded", batch 0 repeated: a stride-0 view of a leaf);
    gradients are taken with respect to the returned tensor."""
    t = t.detach()
    if layout == "expanded":
        return t[:1].clone().requires_grad_(grad).expand_as(t)
    if layout == "transposed":
        out = t.transpose(-1, -2).contiguous().transpose(-1, -2)
    elif layout == "channels_last":
        out = t.contiguous(memory_format=torch.channels_last)
    elif layout == "offset":
        out = torch.empty(t.numel() + 3, dtype=t.dtype)[3:].view(t.shape).copy_(t)
    elif layout == "strided":
        out = torch.empty(*t.shape[:-1], 2 * t.shape[-1], dtype=t.dtype)[..., ::2].copy_(t)
    else:
        out = t.clone()
    return out.requires_grad_(grad)


def fwd_bwd(fn, args, wrt, upstream):
    """Outputs (detached) and the gradients of ``sum(out[0] * upstream)`` w.r.t. ``args[i]``, i in ``wrt``."""
    out = fn(*args)
    out = out if isinstance(out, tuple) else (out,)
    grads = torch.autograd.grad(out[0], [args[i] for i in wrt], upstream, allow_unused=True) if wrt else ()
    return [o.detach() for o in out], grads


def as_float64(args, wrt):
    """The same arguments in float64 (fresh leaves where a gradient is taken); bools stay bools."""
    return tuple(
        a.detach().double().requires_grad_(i in wrt) if torch.is_tensor(a) and a.is_floating_point() else a
        for i, a in enumerate(args)
    )


def check(op, ref, args, wrt, dtype, names, seed, out_names=("out",), upstream_mask=None, grad_masks=None):
    """op(*args) == ref(*args), forward and backward with one random upstream gradient.

    In float32 the reference is also evaluated in float64 (see ``assert_same``). ``upstream_mask``
    zeroes the upstream gradient where the comparison is not meaningful, ``grad_masks[i]`` (bool)
    excludes elements of the i-th gradient from it.
    """
    g = torch.Generator().manual_seed(seed + 1)
    out_ref, _ = fwd_bwd(ref, args, (), None)
    upstream = torch.randn(out_ref[0].shape, generator=g, dtype=dtype)
    if upstream_mask is not None:
        upstream = upstream * upstream_mask
    out, grads = fwd_bwd(op, args, wrt, upstream)
    out_ref, grads_ref = fwd_bwd(ref, args, wrt, upstream)
    out64, grads64 = [None] * len(out), [None] * len(grads)
    if dtype == torch.float32:
        out64, grads64 = fwd_bwd(ref, as_float64(args, wrt), wrt, upstream.double())
    for o, o_ref, o64, n in zip(out, out_ref, out64, out_names):
        if upstream_mask is not None:
            o, o_ref, o64 = (t * upstream_mask if t is not None else None for t in (o, o_ref, o64))
        assert_same(o, o_ref, dtype, n, o64)
    for k, (gr, gr_ref, gr64, n) in enumerate(zip(grads, grads_ref, grads64, names)):
        if gr_ref is None:
            assert gr is None or not gr.any(), f"grad {n}: the reference has none"
            continue
        mask = (grad_masks or {}).get(wrt[k])
        if mask is not None:
            gr, gr_ref, gr64 = (t.masked_fill(mask, 0) if t is not None else None for t in (gr, gr_ref, gr64))
        assert_same(gr, gr_ref, dtype, f"grad {n}", gr64)


def pinhole(B: int, H: int, W: int, g: torch.Generator, dtype) -> torch.Tensor:
    """(B, 3, 3) intrinsics: focal 0.5-2 image widths, principal point anywhere in the image."""
    f = (0.5 + 1.5 * torch.rand(B, 2, generator=g, dtype=torch.float64)) * max(W, 2)
    c = torch.rand(B, 2, generator=g, dtype=torch.float64) * torch.tensor([W - 1.0, H - 1.0], dtype=torch.float64)
    K = torch.zeros(B, 3, 3, dtype=torch.float64)
    K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = f[:, 0], f[:, 1], c[:, 0], c[:, 1], 1.0
    return K.to(dtype)


def random_pose(B: int, g: torch.Generator, dtype, behind: bool) -> torch.Tensor:
    """(B, 4, 4) rigid transforms: rotations up to ~0.3 rad (Rodrigues), translations ~0.3; with
    ``behind`` the source camera sits 5 units in front of the scene, so points fall behind it."""
    w = 0.3 * torch.randn(B, 3, generator=g, dtype=torch.float64)
    th = w.norm(dim=1, keepdim=True).clamp_min(1e-12)
    k = w / th
    Kx = torch.zeros(B, 3, 3, dtype=torch.float64)
    Kx[:, 0, 1], Kx[:, 0, 2], Kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    Kx = Kx - Kx.transpose(1, 2)
    s, c = torch.sin(th)[..., None], torch.cos(th)[..., None]
    Rm = torch.eye(3, dtype=torch.float64) + s * Kx + (1 - c) * Kx @ Kx
    T = torch.eye(4, dtype=torch.float64).repeat(B, 1, 1)
    T[:, :3, :3] = Rm
    T[:, :3, 3] = 0.3 * torch.randn(B, 3, generator=g, dtype=torch.float64)
    if behind:
        T[:, 2, 3] = -5.0
    return T.to(dtype)


def depth_map(B, H, W, mode, g, dtype) -> torch.Tensor:
    d = 0.5 + 4 * torch.rand(B, 1, H, W, generator=g, dtype=torch.float64)
    if mode == "zero":
        d = torch.zeros_like(d)
    elif mode == "negative":
        d = -d
    elif mode == "mixed":  # positive, zero and negative pixels side by side
        pick = torch.randint(0, 3, d.shape, generator=g)
        d = torch.where(pick == 0, torch.zeros_like(d), torch.where(pick == 1, -d, d))
    elif mode == "plane":
        d = torch.full_like(d, 2.0)
    return d.to(dtype)


DEPTH_MODES = st.sampled_from(["positive", "zero", "negative", "mixed", "plane"])


# ----------------------------------------------------------------------------------------------
# bilinear_warp


@SETTINGS
@given(B=batch, C=st.integers(1, 3), H=sizes, W=sizes, dtype=dtypes, layout=layouts, seed=seeds,
       padding=st.sampled_from(["zeros", "border"]), flow_mode=st.sampled_from(["small", "large", "integer", "zero"]))
def test_bilinear_warp(B, C, H, W, dtype, layout, seed, padding, flow_mode):
    g = torch.Generator().manual_seed(seed)
    image = torch.rand(B, C, H, W, generator=g, dtype=dtype)
    if flow_mode == "small":
        flow = 1.5 * torch.randn(B, 2, H, W, generator=g, dtype=dtype)
    elif flow_mode == "large":  # most samples leave the image, some by several image sizes
        flow = 3 * max(H, W) * torch.randn(B, 2, H, W, generator=g, dtype=dtype)
    elif flow_mode == "integer":  # exactly on pixel centres, the border and just past it
        flow = torch.randint(-3, 4, (B, 2, H, W), generator=g).to(dtype)
    else:
        flow = torch.zeros(B, 2, H, W, dtype=dtype)
    image_in = with_layout(image, layout, True)
    flow_in = with_layout(flow, layout, True)
    grad_masks = None
    if padding == "border":
        # Exactly on the border the op follows grid_sample (flow gradient 0), the reference
        # torch.clamp (one-sided): a documented convention, tested in tests/kernels. Compare the
        # flow gradient everywhere else.
        y, x = torch.meshgrid(torch.arange(H, dtype=dtype), torch.arange(W, dtype=dtype), indexing="ij")
        f = flow_in.detach()
        sx, sy = x + f[:, 0], y + f[:, 1]
        grad_masks = {1: torch.stack([(sx == 0) | (sx == W - 1), (sy == 0) | (sy == H - 1)], 1)}
    check(OPS.bilinear_warp, R.bilinear_warp_ref, (image_in, flow_in, padding), (0, 1), dtype, ("image", "flow"),
          seed, out_names=("warped", "valid"), grad_masks=grad_masks)


# ----------------------------------------------------------------------------------------------
# ssim and photometric_error


def _image_pair(B, C, H, W, mode, g, dtype):
    x = torch.rand(B, C, H, W, generator=g, dtype=dtype)
    if mode == "identical":
        y = x.clone()
    elif mode == "constant":  # zero variance everywhere: only C1, C2 keep the ratio finite
        x = torch.full_like(x, 0.5)
        y = torch.full_like(x, 0.25)
    elif mode == "wide":  # values far outside [0, 1], as un-normalised inputs would be
        x = 100 * (x - 0.5)
        y = 100 * torch.rand(B, C, H, W, generator=g, dtype=dtype) - 50
    else:
        y = torch.rand(B, C, H, W, generator=g, dtype=dtype)
    return x, y


PAIR_MODES = st.sampled_from(["random", "identical", "constant", "wide"])


@SETTINGS
@given(B=batch, C=st.integers(1, 3), H=sizes, W=sizes, dtype=dtypes, layout=layouts, seed=seeds, mode=PAIR_MODES)
def test_ssim(B, C, H, W, dtype, layout, seed, mode):
    g = torch.Generator().manual_seed(seed)
    x, y = _image_pair(B, C, H, W, mode, g, dtype)
    xi = with_layout(x, layout, True)
    yi = with_layout(y, layout, True)
    if H < 2 or W < 2:
        with pytest.raises(ValueError, match=r"^x must be at least 2x2 pixels"):
            OPS.ssim(xi, yi)
        return
    check(OPS.ssim, R.ssim_ref, (xi, yi), (0, 1), dtype, ("x", "y"), seed)


@SETTINGS
@given(B=batch, C=st.integers(1, 3), H=sizes, W=sizes, dtype=dtypes, layout=layouts, seed=seeds, mode=PAIR_MODES,
       alpha=st.sampled_from([0.0, 0.5, 0.85, 1.0]))
def test_photometric_error(B, C, H, W, dtype, layout, seed, mode, alpha):
    g = torch.Generator().manual_seed(seed)
    x, y = _image_pair(B, C, H, W, mode, g, dtype)
    xi = with_layout(x, layout, True)
    yi = with_layout(y, layout, True)
    if H < 2 or W < 2:
        with pytest.raises(ValueError, match=r"^target must be at least 2x2 pixels"):
            OPS.photometric_error(xi, yi, alpha)
        return
    check(OPS.photometric_error, R.photometric_error_ref, (xi, yi, alpha), (0, 1), dtype, ("target", "warped"),
          seed)


# ----------------------------------------------------------------------------------------------
# berhu


@SETTINGS
@given(B=batch, C=st.integers(1, 3), H=sizes, W=sizes, dtype=dtypes, layout=layouts, seed=seeds,
       mask_mode=st.sampled_from(["none", "zeros", "ones", "binary", "fractional", "bool"]),
       mask_channels=st.sampled_from(["one", "all"]), threshold=st.sampled_from([0.05, 0.2, 1.0, 3.0]),
       equal=st.booleans())
def test_berhu(B, C, H, W, dtype, layout, seed, mask_mode, mask_channels, threshold, equal):
    g = torch.Generator().manual_seed(seed)
    pred = torch.randn(B, C, H, W, generator=g, dtype=dtype)
    target = pred.clone() if equal else torch.randn(B, C, H, W, generator=g, dtype=dtype)
    pi = with_layout(pred, layout, True)
    ti = with_layout(target, layout, True)
    mc = 1 if mask_channels == "one" else C
    mask = None
    if mask_mode != "none":
        u = torch.rand(B, mc, H, W, generator=g, dtype=dtype)
        mask = {"zeros": torch.zeros_like(u), "ones": torch.ones_like(u), "binary": (u > 0.5).to(dtype),
                "fractional": u, "bool": u > 0.5}[mask_mode]
        mask = with_layout(mask, layout, False)
    check(OPS.berhu, R.berhu_ref, (pi, ti, mask, threshold), (0, 1), dtype, ("pred", "target"), seed)


# ----------------------------------------------------------------------------------------------
# geometry


@SETTINGS
@given(B=batch, H=sizes, W=sizes, dtype=dtypes, layout=layouts, seed=seeds, depth_mode=DEPTH_MODES)
def test_backproject(B, H, W, dtype, layout, seed, depth_mode):
    g = torch.Generator().manual_seed(seed)
    depth = depth_map(B, H, W, depth_mode, g, dtype)
    K_inv = torch.linalg.inv(pinhole(B, H, W, g, torch.float64)).to(dtype)
    di = with_layout(depth, layout, True)
    check(OPS.backproject, R.backproject_ref, (di, K_inv.requires_grad_()), (0, 1), dtype, ("depth", "K_inv"), seed)


@SETTINGS
@given(B=batch, H=sizes, W=sizes, dtype=dtypes, layout=layouts, seed=seeds, depth_mode=DEPTH_MODES,
       pose_mode=st.sampled_from(["random", "identity", "behind"]))
def test_rigid_flow(B, H, W, dtype, layout, seed, depth_mode, pose_mode):
    g = torch.Generator().manual_seed(seed)
    depth = depth_map(B, H, W, depth_mode, g, dtype)
    K = pinhole(B, H, W, g, dtype)
    T = torch.eye(4, dtype=dtype).repeat(B, 1, 1) if pose_mode == "identity" else random_pose(
        B, g, dtype, pose_mode == "behind")
    di = with_layout(depth, layout, True)
    check(OPS.rigid_flow, R.rigid_flow_ref, (di, K, T.requires_grad_()), (0, 2), dtype, ("depth", "T_src_tgt"), seed,
          out_names=("flow", "valid"))


@SETTINGS
@given(B=batch, H=sizes, W=sizes, dtype=dtypes, layout=layouts, seed=seeds, depth_mode=DEPTH_MODES)
def test_depth_normals(B, H, W, dtype, layout, seed, depth_mode):
    g = torch.Generator().manual_seed(seed)
    depth = depth_map(B, H, W, depth_mode, g, dtype)
    K_inv = torch.linalg.inv(pinhole(B, H, W, g, torch.float64)).to(dtype)
    di = with_layout(depth, layout, True)
    if H < 2 or W < 2:
        with pytest.raises(ValueError, match=r"^depth must be at least 2x2 pixels"):
            OPS.depth_normals(di, K_inv)
        return
    # Where the two tangents are (nearly) parallel, t_y x t_x is rounding noise (zero depth next to
    # non-zero depth makes them exactly antiparallel) and its direction is arbitrary: torch's
    # fused multiply-adds give ~1e-8, Warp's exact cancellation 0. Compare the well-conditioned
    # normals and the degenerate ones with a zero tangent (exactly 0 in both); elsewhere require a
    # finite vector of length <= 1, and send no upstream gradient through it.
    X = R.backproject_ref(di.detach().double(), K_inv.double())
    tx = X[..., :, 1:] - X[..., :, :-1]
    tx = torch.cat([tx, tx[..., :, -1:]], -1)
    ty = X[..., 1:, :] - X[..., :-1, :]
    ty = torch.cat([ty, ty[..., -1:, :]], -2)
    lengths = tx.norm(dim=1, keepdim=True) * ty.norm(dim=1, keepdim=True)
    sine = torch.cross(ty, tx, dim=1).norm(dim=1, keepdim=True) / lengths.clamp_min(1e-300)
    good = ((sine > (1e-3 if dtype == torch.float32 else 1e-6)) | (lengths == 0)).to(dtype)
    normals = OPS.depth_normals(di, K_inv).detach()
    assert torch.isfinite(normals).all() and bool((normals.norm(dim=1) <= 1 + 1e-5).all())
    check(OPS.depth_normals, R.depth_normals_ref, (di, K_inv), (0,), dtype, ("depth",), seed,
          out_names=("normals",), upstream_mask=good)


# ----------------------------------------------------------------------------------------------
# cspn_propagate and edge_aware_smoothness


@SETTINGS
@given(B=batch, C=st.integers(1, 2), H=sizes, W=sizes, dtype=dtypes, layout=layouts, seed=seeds,
       steps=st.integers(1, 6), aff_mode=st.sampled_from(["random", "zero", "sub_eps", "positive", "sparse"]),
       mask_mode=st.sampled_from(["zeros", "ones", "binary", "fractional"]))
def test_cspn_propagate(B, C, H, W, dtype, layout, seed, steps, aff_mode, mask_mode):
    g = torch.Generator().manual_seed(seed)
    flow0 = torch.randn(B, C, H, W, generator=g, dtype=dtype)
    aff = torch.randn(B, 8, H, W, generator=g, dtype=dtype)
    if aff_mode == "zero":  # the normaliser floors at 1e-8: no propagation at all
        aff = torch.zeros_like(aff)
    elif aff_mode == "sub_eps":  # sum |a| below the floor
        aff = aff * 1e-10
    elif aff_mode == "positive":
        aff = aff.abs()
    elif aff_mode == "sparse":  # some affinities exactly zero (|a| has a kink there)
        aff = aff * (torch.rand(aff.shape, generator=g) > 0.5).to(dtype)
    seeds_ = torch.randn(B, C, H, W, generator=g, dtype=dtype)
    u = torch.rand(B, 1, H, W, generator=g, dtype=dtype)
    mask = {"zeros": torch.zeros_like(u), "ones": torch.ones_like(u), "binary": (u > 0.7).to(dtype),
            "fractional": u}[mask_mode]
    fi = with_layout(flow0, layout, True)
    ai = with_layout(aff, layout, True)
    si = with_layout(seeds_, layout, False)
    mi = with_layout(mask, layout, False)
    check(OPS.cspn_propagate, R.cspn_propagate_ref, (fi, ai, si, mi, steps), (0, 1), dtype,
          ("flow0", "affinity"), seed)


@SETTINGS
@given(B=batch, CF=st.integers(1, 3), CI=st.integers(1, 3), H=sizes, W=sizes, dtype=dtypes, layout=layouts,
       seed=seeds, field_mode=st.sampled_from(["random", "constant", "steps"]))
def test_edge_aware_smoothness(B, CF, CI, H, W, dtype, layout, seed, field_mode):
    g = torch.Generator().manual_seed(seed)
    field = torch.randn(B, CF, H, W, generator=g, dtype=dtype)
    if field_mode == "constant":  # every difference is 0: |.| at its kink
        field = torch.ones_like(field)
    elif field_mode == "steps":  # some differences 0, some not
        field = torch.randint(0, 2, field.shape, generator=g).to(dtype)
    image = torch.rand(B, CI, H, W, generator=g, dtype=dtype)
    fi = with_layout(field, layout, True)
    ii = with_layout(image, layout, False)
    check(OPS.edge_aware_smoothness, R.edge_aware_smoothness_ref, (fi, ii), (0,), dtype, ("field",), seed)

