"""kernels.cspn.cspn_propagate against the plain-torch reference, on the test device.

Both implementations run here: ``step`` (the CPU default) and ``tiled`` (the CUDA default), whose
blocks of 320 or 640 lanes Warp runs on the CPU as cooperative fibers once
``wp.config.enable_cpu_blocks`` is set (barriers included, so a missing one shows up as wrong values
here too). The tiled variant runs twice: with its default geometry (forward 4 pixels per thread,
backward 2) and with the other one of each kernel ("tiled-swapped": forward 2, backward 4).
"""
from __future__ import annotations

import math
import re

import pytest
import torch
from conftest import DEVICE, ON_CUDA, assert_close, cpu_only, noncontig

import kernels.cspn as cspn
from bench.bench_cspn import make_inputs as _make_inputs
from kernels._warp import wp
from kernels.cspn import cspn_propagate
from kernels.reference import cspn_propagate_ref

DTYPES = (torch.float32, torch.float64)
VARIANTS = ("step", "tiled", "tiled-swapped")
# (H, W) spanning several tiles, with partial tiles at the bottom and right (tiles are 24 x 32).
MULTI_TILE = (53, 70)


def make_inputs(*args, **kwargs):
    """bench_cspn's factory (drawn on the CPU), on the test device."""
    return _make_inputs(*args, device=DEVICE, **kwargs)


def _select(monkeypatch, variant: str) -> None:
    monkeypatch.setattr(cspn, "VARIANT", variant.split("-")[0])
    if variant.startswith("tiled"):
        monkeypatch.setattr(wp.config, "enable_cpu_blocks", True)
    if variant == "tiled-swapped":
        monkeypatch.setattr(cspn, "FWD_TILE_ROWS", 2)
        monkeypatch.setattr(cspn, "BWD_TILE_ROWS", 4)


@pytest.fixture(params=VARIANTS)
def variant(request, monkeypatch):
    """Runs the test once per implementation."""
    _select(monkeypatch, request.param)
    return request.param


def _fwd_bwd(fn, inputs, steps, grad_out):
    """Output and (d flow0, d affinity) of ``fn`` for the upstream gradient ``grad_out``."""
    flow0, affinity, seeds, seed_mask = inputs
    out = fn(flow0, affinity, seeds, seed_mask, steps)
    grads = torch.autograd.grad(out, (flow0, affinity), grad_out)
    return out, grads


def _check_against_reference(inputs, steps, dtype):
    grad_out = torch.randn_like(inputs[0])
    out_ref, grads_ref = _fwd_bwd(cspn_propagate_ref, inputs, steps, grad_out)
    out, grads = _fwd_bwd(cspn_propagate, inputs, steps, grad_out)
    assert_close(out.detach(), out_ref.detach(), dtype, "output")
    assert_close(grads[0], grads_ref[0], dtype, "grad flow0")
    assert_close(grads[1], grads_ref[1], dtype, "grad affinity")


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("steps", [1, 2, 5, 16])
@pytest.mark.parametrize("shape", [(2, 2, 13, 17), (2, 1, 13, 17), (1, 3, 11, 9)])
def test_matches_reference(shape, steps, dtype, variant):
    flow0, affinity, seeds, seed_mask = make_inputs(*shape, dtype=dtype)
    # Non-contiguous leaves: the op makes them contiguous, the gradients must still reach them.
    inputs = [noncontig(t).requires_grad_(t.requires_grad) for t in (flow0, affinity, seeds, seed_mask)]
    _check_against_reference(inputs, steps, dtype)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("steps", [3, 16])
def test_several_tiles(steps, dtype, variant):
    """Halos across tile boundaries, partial tiles at the bottom and right edges."""
    _check_against_reference(make_inputs(1, 2, *MULTI_TILE, dtype=dtype), steps, dtype)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("steps", [3, 7, 10, 13, 17])
def test_short_last_segment(steps, dtype, variant):
    """Step counts whose last checkpoint segment is shorter than k (1 or 2 steps); 17: k capped at 4."""
    _check_against_reference(make_inputs(2, 2, 9, 10, dtype=dtype), steps, dtype)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("hw", [(1, 1), (1, 2), (2, 1), (2, 2), (1, 7), (6, 1), (2, 5), (25, 1), (1, 33)])
def test_tiny_images(hw, dtype, variant):
    """Images of one or two rows / columns (and a column or row just over one tile)."""
    _check_against_reference(make_inputs(2, 2, *hw, dtype=dtype), 5, dtype)


@pytest.mark.parametrize("dtype", DTYPES)
def test_zero_affinity_floor(dtype, variant):
    """Pixels whose affinities are all 0 hit the 1e-8 floor of the normaliser (and its gradient)."""
    flow0, affinity, seeds, seed_mask = make_inputs(1, 2, 7, 8, dtype=dtype)
    with torch.no_grad():
        affinity[:, :, 2:5, 3:6] = 0
        affinity[:, :, 0, 0] = 1e-10  # below the floor, nonzero: the floor's own gradient is 0
    _check_against_reference((flow0, affinity, seeds, seed_mask), 4, dtype)


@pytest.mark.parametrize("dtype", DTYPES)
def test_fractional_mask(dtype, variant):
    """A seed mask in (0, 1) (CSPN's is binary): seeds and field are blended at every step."""
    flow0, affinity, seeds, _ = make_inputs(1, 2, 30, 37, dtype=dtype)
    seed_mask = torch.rand(1, 1, 30, 37, dtype=dtype).to(DEVICE)
    _check_against_reference((flow0, affinity, seeds, seed_mask), 6, dtype)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("steps", [2, 5, 16])
def test_fused_forward_matches_single_steps(steps, dtype, monkeypatch):
    """Two steps per launch (per-thread halo recompute) evaluate the same expression as two launches."""
    inputs = make_inputs(2, 2, 13, 17, dtype=dtype, requires_grad=False)
    _select(monkeypatch, "step")
    monkeypatch.setattr(cspn, "STEPS_PER_LAUNCH", 2)
    fused = cspn_propagate(*inputs, steps)
    monkeypatch.setattr(cspn, "STEPS_PER_LAUNCH", 1)
    single = cspn_propagate(*inputs, steps)
    if ON_CUDA:  # the GPU compiler may contract the two kernels' arithmetic differently
        assert_close(fused, single, name="fused vs single steps")
    else:
        assert torch.equal(fused, single)  # bitwise on the CPU backend


@pytest.mark.parametrize("dtype", DTYPES)
def test_tiled_forward_matches_steps_bitwise(dtype, monkeypatch):
    """The tiled forward evaluates the step kernels' expression per pixel, checkpoints included."""
    inputs = make_inputs(2, 2, *MULTI_TILE, dtype=dtype, requires_grad=False)
    results = {}
    for variant in VARIANTS:
        _select(monkeypatch, variant)
        results[variant] = torch.ops.movingindoor.cspn_propagate(*inputs, 16)
    for variant in VARIANTS[1:]:
        for name, a, b in zip(("output", "checkpoints"), results["step"], results[variant]):
            if ON_CUDA:  # the GPU compiler may contract the two kernels' arithmetic differently
                assert_close(a, b, name=f"{variant} vs step {name}")
            else:
                assert torch.equal(a, b), (variant, name)  # bitwise on the CPU backend


@pytest.mark.parametrize("steps", [1, 5, 16, 25])
def test_forward_keeps_checkpoints(steps, variant):
    """The op saves ceil(S / k) states, k = min(ceil(sqrt(S)), 4): the seeded states F_0, F_k, ..."""
    flow0, affinity, seeds, seed_mask = make_inputs(1, 2, 7, 9, dtype=torch.float64, requires_grad=False)
    out, ckpt = torch.ops.movingindoor.cspn_propagate(flow0, affinity, seeds, seed_mask, steps)
    k = min(math.ceil(math.sqrt(steps)), 4)
    assert ckpt.shape == (math.ceil(steps / k), 1, 2, 7, 9)
    for j in range(ckpt.shape[0]):
        assert_close(ckpt[j], cspn_propagate_ref(flow0, affinity, seeds, seed_mask, j * k), name=f"F_{j * k}")
    assert_close(out, cspn_propagate_ref(flow0, affinity, seeds, seed_mask, steps), name="output")


def test_gradcheck_float64(variant):
    flow0, affinity, seeds, seed_mask = make_inputs(1, 2, 5, 6, dtype=torch.float64, seed_ratio=0.2)
    assert torch.autograd.gradcheck(
        lambda f, a: cspn_propagate(f, a, seeds, seed_mask, 3), (flow0, affinity), eps=1e-6, atol=1e-7
    )


@pytest.mark.parametrize("dtype", DTYPES)
def test_output_equals_seeds_on_mask(dtype, variant):
    flow0, affinity, seeds, seed_mask = make_inputs(2, 3, 13, 17, dtype=dtype)
    out = cspn_propagate(flow0, affinity, seeds, seed_mask, 16)
    on = (seed_mask == 1).expand_as(out)
    assert on.any() and (~on).any()
    assert torch.equal(out[on], seeds[on])
    assert not torch.equal(out[~on], seeds[~on])


def test_backward_bitwise_reproducible(variant):
    inputs = make_inputs(2, 2, *MULTI_TILE, dtype=torch.float32)
    grad_out = torch.randn(2, 2, *MULTI_TILE).to(DEVICE)
    _, first = _fwd_bwd(cspn_propagate, inputs, 16, grad_out)
    _, second = _fwd_bwd(cspn_propagate, inputs, 16, grad_out)
    # The same graph backpropagated twice (saved checkpoints must not be consumed).
    out = cspn_propagate(*inputs, 16)
    third = torch.autograd.grad(out, inputs[:2], grad_out, retain_graph=True)
    fourth = torch.autograd.grad(out, inputs[:2], grad_out)
    for g in (second, third, fourth):
        assert all(torch.equal(a, b) for a, b in zip(first, g))


def test_seeds_and_mask_get_no_gradient():
    flow0, affinity, seeds, seed_mask = make_inputs(1, 2, 5, 6, dtype=torch.float64)
    seeds.requires_grad_(True)
    cspn_propagate(flow0, affinity, seeds, seed_mask, 2).sum().backward()
    assert seeds.grad is None and flow0.grad is not None and affinity.grad is not None


def test_custom_op_registration(variant):
    """Schema, fake (meta) implementation and autograd registration, as torch.compile sees them."""
    flow0, affinity, seeds, seed_mask = make_inputs(1, 2, 5, 6, dtype=torch.float64)
    torch.library.opcheck(
        torch.ops.movingindoor.cspn_propagate.default,
        (flow0, affinity, seeds, seed_mask, 3),
        test_utils=("test_schema", "test_autograd_registration", "test_faketensor"),
    )


@cpu_only("the variant choice on a CPU tensor under wp.config.enable_cpu_blocks")
def test_variant_selection(monkeypatch):
    """"auto" takes the tiled kernels where they can run: on the CPU only with cooperative blocks."""
    t = torch.zeros(1)
    monkeypatch.setattr(wp.config, "enable_cpu_blocks", False)
    assert not cspn.use_tiled(t)
    monkeypatch.setattr(cspn, "VARIANT", "tiled")
    with pytest.raises(RuntimeError, match="enable_cpu_blocks"):
        cspn.use_tiled(t)
    monkeypatch.setattr(cspn, "VARIANT", "auto")
    monkeypatch.setattr(wp.config, "enable_cpu_blocks", True)
    assert cspn.use_tiled(t)
    monkeypatch.setattr(cspn, "VARIANT", "step")
    assert not cspn.use_tiled(t)
    monkeypatch.setattr(cspn, "VARIANT", "fast")
    with pytest.raises(ValueError, match="VARIANT must be"):
        cspn.use_tiled(t)


@cpu_only("only on the CPU can the tiled backward be made unable to run (enable_cpu_blocks off)")
def test_backward_follows_forward_variant(monkeypatch):
    """The backward runs the variant its forward ran, whatever the settings are by then."""
    inputs = make_inputs(1, 2, 9, 10, dtype=torch.float64)
    grad_out = torch.randn(1, 2, 9, 10, dtype=torch.float64)
    _, expected = _fwd_bwd(cspn_propagate_ref, inputs, 5, grad_out)
    _select(monkeypatch, "step")
    out = cspn_propagate(*inputs, 5)
    _select(monkeypatch, "tiled")
    monkeypatch.setattr(wp.config, "enable_cpu_blocks", False)  # the tiled backward could not run
    for got, want in zip(torch.autograd.grad(out, inputs[:2], grad_out), expected):
        assert_close(got, want, name="step forward, backward after switching to tiled")
    monkeypatch.setattr(wp.config, "enable_cpu_blocks", True)
    out = cspn_propagate(*inputs, 5)
    monkeypatch.setattr(wp.config, "enable_cpu_blocks", False)
    with pytest.raises(RuntimeError, match="its backward cannot"):
        torch.autograd.grad(out, inputs[:2], grad_out)


def test_backward_takes_the_forward_geometry(monkeypatch):
    """The tiled backward runs with the pixels per thread that BWD_TILE_ROWS had at the forward call:
    an invalid setting by the time of the backward is never read."""
    inputs = make_inputs(1, 2, 9, 10, dtype=torch.float64)
    grad_out = torch.randn(1, 2, 9, 10, dtype=torch.float64).to(DEVICE)
    _, expected = _fwd_bwd(cspn_propagate_ref, inputs, 5, grad_out)
    _select(monkeypatch, "tiled-swapped")
    out = cspn_propagate(*inputs, 5)
    monkeypatch.setattr(cspn, "BWD_TILE_ROWS", 3)
    for got, want in zip(torch.autograd.grad(out, inputs[:2], grad_out), expected):
        assert_close(got, want, name="backward with the forward's geometry")


@pytest.mark.parametrize("name", ["FWD_TILE_ROWS", "BWD_TILE_ROWS"])
@pytest.mark.parametrize("value", [3, 4.0, True, "4"])
def test_invalid_tile_rows_raise(name, value, monkeypatch):
    """A tile-rows setting other than 2 or 4 is refused at the call, naming the setting."""
    _select(monkeypatch, "tiled")
    monkeypatch.setattr(cspn, name, value)
    with pytest.raises(ValueError, match=re.escape(f"kernels.cspn.{name} must be one of (2, 4), got {value!r}")):
        cspn_propagate(*make_inputs(1, 2, 5, 6, dtype=torch.float32), 2)
    with pytest.raises(ValueError, match="tile rows"):
        cspn.tiled_kernels(3)


def _bad(device=DEVICE, **changes):
    inputs = _make_inputs(1, 2, 4, 5, dtype=torch.float32, device=device, requires_grad=False)
    flow0, affinity, seeds, seed_mask = inputs
    kwargs = dict(flow0=flow0, affinity=affinity, seeds=seeds, seed_mask=seed_mask, steps=3)
    kwargs.update({k: (v(kwargs[k]) if callable(v) else v) for k, v in changes.items()})
    return kwargs


BAD_INPUTS = [
    (dict(flow0=lambda t: t[0]), ValueError, "flow0 must be 4-D"),
    (dict(flow0=lambda t: t.tolist()), TypeError, "flow0 must be a torch.Tensor"),
    (dict(flow0=lambda t: t.to(torch.int32)), TypeError, "flow0 must be float32 or float64"),
    (dict(affinity=lambda t: t[:, :7]), ValueError, "affinity must have 8 channel"),
    (dict(affinity=lambda t: t.double()), TypeError, "affinity has dtype torch.float64"),
    (dict(affinity=lambda t: t[..., :4]), ValueError, "affinity width"),
    (dict(affinity=lambda t: t.to("meta")), ValueError, "affinity must be on a CPU or CUDA device"),
    (dict(seeds=lambda t: t[:, :1]), ValueError, "seeds must have 2 channel"),
    (dict(seeds=lambda t: torch.cat([t, t])), ValueError, "seeds batch size"),
    (dict(seed_mask=lambda t: torch.cat([t, t], 1)), ValueError, "seed_mask must have 1 channel"),
    (dict(seed_mask=lambda t: t[:, :, :3]), ValueError, "seed_mask height"),
    (dict(seed_mask=lambda t: t.bool()), TypeError, "seed_mask must be float32 or float64"),
    (dict(steps=0), ValueError, "steps must be an int >= 1"),
    (dict(steps=2.0), TypeError, "steps must be an int >= 1"),
    (dict(steps=True), TypeError, "steps must be an int >= 1"),
]


@pytest.mark.parametrize("changes, error, match", BAD_INPUTS)
def test_bad_inputs_raise(changes, error, match):
    with pytest.raises(error, match=match):
        cspn_propagate(**_bad(**changes))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_device_mismatch_raises():
    with pytest.raises(ValueError, match="seeds is on"):
        cspn_propagate(**_bad(device="cpu", seeds=lambda t: t.cuda()))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("dtype", DTYPES)
def test_cuda_variants_match_reference(dtype, monkeypatch):
    """On the GPU: both variants against the reference at a size of many tiles, S = 16."""
    inputs = [t.cuda().detach().requires_grad_(t.requires_grad) for t in make_inputs(2, 2, 100, 130, dtype=dtype)]
    for variant in VARIANTS:
        _select(monkeypatch, variant)
        _check_against_reference(inputs, 16, dtype)
