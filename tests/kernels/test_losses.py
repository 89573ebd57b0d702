"""kernels.losses (berhu, edge_aware_smoothness) against kernels.reference."""
from __future__ import annotations

import math

import pytest
import torch

import kernels.losses as losses
from kernels._warp import launch
from kernels.losses import berhu, edge_aware_smoothness
from kernels.reference import berhu_ref, edge_aware_smoothness_ref
from tests.conftest import DEVICE, ON_CUDA, assert_close, noncontig

DTYPES = [torch.float32, torch.float64]
B, C, H, W = 2, 3, 13, 17


# ----------------------------------------------------------------------------------------------
# input factories (shared with bench/bench_losses.py)


# Both draw from torch's global CPU generator (seeded per test) and move the result to ``device``:
# the same values on every device, and no dependence on the CUDA generator's state.


def make_regression(B: int, C: int, H: int, W: int, dtype=torch.float64, device=DEVICE):
    """pred, target (B, C, H, W): depth-like values in [0.1, 10], pred a noisy copy of target."""
    target = 0.1 + 9.9 * torch.rand(B, C, H, W, dtype=dtype, device="cpu")
    pred = target + torch.randn_like(target)
    return pred.to(device), target.to(device)


def make_smoothness(B: int, C: int, H: int, W: int, dtype=torch.float64, device=DEVICE):
    """field (B, C, H, W) ~ N(0, 1) and an RGB image (B, 3, H, W) in [0, 1]."""
    field = torch.randn(B, C, H, W, dtype=dtype, device="cpu")
    image = torch.rand(B, 3, H, W, dtype=dtype, device="cpu")
    return field.to(device), image.to(device)


def _close(actual, expected, name=""):
    assert_close(actual.detach(), expected.detach(), name=name)


def _grads(out, inputs, grad_out):
    return torch.autograd.grad(out, inputs, grad_out, allow_unused=True, materialize_grads=True)


# ----------------------------------------------------------------------------------------------
# berhu


def _masks(dtype):
    masks = {
        "one_channel": torch.rand(B, 1, H, W, dtype=dtype),
        "per_channel_bool": torch.rand(B, C, H, W) > 0.3,
        "float32_mask": torch.rand(B, 1, H, W, dtype=torch.float32),
    }
    return {"none": None, **{k: m.to(DEVICE) for k, m in masks.items()}}


@pytest.mark.parametrize("mask_kind", list(_masks(torch.float64)))
@pytest.mark.parametrize("dtype", DTYPES)
def test_berhu_matches_reference(dtype, mask_kind):
    pred, target = (noncontig(t).requires_grad_() for t in make_regression(B, C, H, W, dtype))
    mask = _masks(dtype)[mask_kind]
    mask = None if mask is None else noncontig(mask)
    for threshold in (0.2, 0.7):
        out, ref = berhu(pred, target, mask, threshold), berhu_ref(pred, target, mask, threshold)
        _close(out, ref, name="loss")
        g = torch.randn((), dtype=dtype).to(DEVICE)
        for a, e, name in zip(_grads(out, (pred, target), g), _grads(ref, (pred, target), g), ("pred", "target")):
            _close(a, e, name=f"grad {name}")


def test_berhu_hand_computed():
    f64 = dict(dtype=torch.float64, device=DEVICE)
    pred = torch.tensor([0.0, 1.0, -2.0, 5.0], **f64).reshape(1, 1, 2, 2).requires_grad_()
    target = torch.zeros_like(pred)
    # c = 0.2 * 5 = 1: per-element 0, 1, (4 + 1) / 2, (25 + 1) / 2; d/dpred sign(e) * (1 or d / c) / 4.
    loss = berhu(pred, target)
    loss.backward()
    assert loss.item() == pytest.approx((0 + 1 + 2.5 + 13) / 4, rel=1e-12)
    torch.testing.assert_close(pred.grad.flatten(), torch.tensor([0, 1, -2, 5], **f64) / 4)
    # Masking out the 5 makes c = 0.2 * 2 = 0.4: 0, (1 + 0.16) / 0.8, (4 + 0.16) / 0.8 over 3 elements.
    mask = torch.tensor([1.0, 1.0, 1.0, 0.0], **f64).reshape(1, 1, 2, 2)
    assert berhu(pred, target, mask).item() == pytest.approx((1.45 + 5.2) / 3, rel=1e-12)
    # A single masked element is always on the L2 branch: (d^2 + (0.2 d)^2) / (0.4 d) = 2.6 d.
    mask = torch.tensor([0.0, 0.0, 1.0, 0.0], **f64).reshape(1, 1, 2, 2)
    assert berhu(pred, target, mask).item() == pytest.approx(2.6 * 2, rel=1e-12)


def test_berhu_gradcheck():
    # c is a constant of the backward, so the element holding the max stays fixed (not an input)
    # and the others keep clear of d = c and of the max.
    base_pred = torch.tensor([3.0], dtype=torch.float64, device=DEVICE)
    base_target = torch.zeros(1, dtype=torch.float64, device=DEVICE)
    c = 0.5 * 3.0
    d = torch.cat([torch.linspace(-2.8, -0.1, 9), torch.linspace(0.1, 2.8, 9)]).to(torch.float64)
    d = d[(d.abs() - c).abs() > 0.05]
    target = torch.rand(d.numel(), dtype=torch.float64)
    pred = (target + d).to(DEVICE).requires_grad_()
    target = target.to(DEVICE).requires_grad_()
    mask = (torch.rand(1, 1, 1, d.numel() + 1) > 0.2).to(torch.float64)
    mask[..., -1] = 1
    mask = mask.to(DEVICE)

    def loss(p, t):
        p = torch.cat([p, base_pred]).reshape(1, 1, 1, -1)
        t = torch.cat([t, base_target]).reshape(1, 1, 1, -1)
        return berhu(p, t, mask, threshold=0.5)

    assert torch.autograd.gradcheck(loss, (pred, target))


@pytest.mark.parametrize("dtype", DTYPES)
def test_berhu_is_exactly_zero_when_nothing_counts(dtype):
    pred, target = (t.requires_grad_() for t in make_regression(B, C, H, W, dtype))
    cases = {
        "empty mask": (pred, target, torch.zeros(B, 1, H, W, dtype=dtype, device=DEVICE)),
        "pred == target": (pred, pred.detach().clone().requires_grad_(), None),
    }
    for name, (p, t, m) in cases.items():
        loss = berhu(p, t, m)
        gp, gt = torch.autograd.grad(loss, (p, t))
        assert loss.item() == 0.0, name
        assert not gp.any() and not gt.any(), name


def test_berhu_propagates_nan():
    pred, target = make_regression(1, 2, 4, 5)
    mask = torch.ones(1, 1, 4, 5, dtype=pred.dtype, device=DEVICE)
    pred[0, 1, 2, 3] = float("nan")
    assert torch.isnan(berhu(pred, target, mask)) and torch.isnan(berhu_ref(pred, target, mask))
    mask[0, 0, 2, 3] = 0  # masked out, the NaN is ignored
    _close(berhu(pred, target, mask), berhu_ref(pred, target, mask))
    mask[0, 0, 2, 3] = float("nan")  # a NaN mask value excludes too
    _close(berhu(pred, target, mask), berhu_ref(pred, target, mask))


# Where the NaN residual and a larger finite one sit, in the flat order the forward reads: the same
# thread (lane l reads l, l + block, ... of its block), two lanes of one block, two blocks.
NAN_PLACES = {"same_thread": lambda: (0, losses.BERHU_BLOCK), "same_block": lambda: (0, 1),
              "other_blocks": lambda: (0, losses.BERHU_BLOCK_ELEMS + 5)}  # fmt: skip


@pytest.mark.parametrize("place", list(NAN_PLACES))
@pytest.mark.parametrize("nan_first", [True, False])
@pytest.mark.parametrize("cpu_blocks", [False, True])
def test_berhu_nan_sticks(place, nan_first, cpu_blocks, monkeypatch):
    """A NaN residual before or after a larger one, wherever the reduction meets them, makes c and
    the loss NaN (as torch.amax does). On the CPU, with cooperative blocks the block reductions run
    over 256 lanes as on a GPU; without, one lane per block reads every element of its block."""
    from kernels._warp import wp
    from kernels.losses import _berhu

    monkeypatch.setattr(wp.config, "enable_cpu_blocks", cpu_blocks or ON_CUDA)
    shape = (3, 5, 31, 37)  # 17205 elements: 5 blocks of BERHU_BLOCK_ELEMS = 4096
    n = math.prod(shape)
    i, j = NAN_PLACES[place]()
    assert j < n
    pred, target = torch.zeros(n, dtype=torch.float64), torch.zeros(n, dtype=torch.float64)
    pred[i if nan_first else j], pred[j if nan_first else i] = float("nan"), 1e6
    pred, target = (t.reshape(shape).to(DEVICE) for t in (pred, target))
    loss, c, _ = _berhu(pred, target, None, 0.2)
    assert torch.isnan(c).all(), "the threshold c = 0.2 max|d| must be NaN (the sum alone would be NaN anyway)"
    assert torch.isnan(loss) and torch.isnan(berhu_ref(pred, target))
    # With c NaN every element's gradient is NaN, as in the reference (a finite c would give one NaN).
    g = torch.autograd.grad(berhu(pred.requires_grad_(), target), pred)[0]
    g_ref = torch.autograd.grad(berhu_ref(pred, target), pred)[0]
    assert torch.equal(torch.isnan(g), torch.isnan(g_ref)) and torch.isnan(g).all()


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("shape", [(1, 1, 1, 1), (2, 3, 13, 17), (3, 2, 61, 67), (1, 2, 64, 64)])
@pytest.mark.parametrize("masked", [False, True])
def test_berhu_cooperative_blocks_match_reference(dtype, shape, masked, monkeypatch):
    """The forward's block reductions over 256 lanes (CPU cooperative blocks, as on a GPU) against
    the reference and against one lane per block: sizes of one partial block, several blocks with a
    partial last one (24522 elements) and exactly two blocks (8192), masked or not."""
    from kernels._warp import wp

    pred, target = make_regression(*shape, dtype=dtype)
    mask = (torch.rand(shape[0], 1, *shape[2:]) > 0.4).to(DEVICE) if masked else None
    grad_out = torch.tensor(1.7, dtype=dtype, device=DEVICE)
    results = {}
    for blocks in (False, True):
        monkeypatch.setattr(wp.config, "enable_cpu_blocks", blocks or ON_CUDA)
        p, t = pred.clone().requires_grad_(), target.clone().requires_grad_()
        out = berhu(p, t, mask)
        results[blocks] = (out, *_grads(out, (p, t), grad_out))
    p, t = pred.clone().requires_grad_(), target.clone().requires_grad_()
    ref = berhu_ref(p, t, mask)
    expected = (ref, *_grads(ref, (p, t), grad_out))
    for blocks, got in results.items():
        for name, a, e in zip(("loss", "grad pred", "grad target"), got, expected):
            assert_close(a.detach(), e.detach(), dtype, f"{name}, cooperative blocks {blocks}")


def test_berhu_compiles_without_graph_breaks():
    # No host synchronisation (.item(), data-dependent branches) in the op: dynamo traces it whole.
    pred, target = (t.requires_grad_() for t in make_regression(1, 1, 4, 5))
    mask = torch.rand(1, 1, 4, 5, dtype=pred.dtype).to(DEVICE)
    compiled = torch.compile(berhu, backend="aot_eager", fullgraph=True)
    out, ref = compiled(pred, target, mask), berhu_ref(pred, target, mask)
    _close(out, ref)
    _close(*_grads(out, pred, None), *_grads(ref, pred, None))


def _berhu_bad_cases():
    pred, target = make_regression(2, 3, 4, 5)
    return {
        "pred type": ((pred.tolist(), target), {}, TypeError, "pred must be a torch.Tensor"),
        "pred rank": ((pred[0], target[0]), {}, ValueError, "pred must be 4-D"),
        "pred dtype": ((pred.to(torch.int64), target), {}, TypeError, "pred must be float32 or float64"),
        "target dtype": ((pred, target.float()), {}, TypeError, "target has dtype torch.float32"),
        "target shape": ((pred, target[:, :2]), {}, ValueError, "target must have pred's shape"),
        "target device": ((pred, target.to("meta")), {}, ValueError, "target must be on a CPU or CUDA device"),
        "mask channels": ((pred, target), {"mask": pred[:, :2]}, ValueError, "mask must have 1 or 3 channel"),
        "mask batch": ((pred, target), {"mask": pred[:1, :1]}, ValueError, "mask batch size"),
        "mask width": ((pred, target), {"mask": pred[..., :1, :4]}, ValueError, "mask height"),
        "threshold": ((pred, target), {"threshold": 0.0}, ValueError, "threshold must be a finite number > 0"),
    }


@pytest.mark.parametrize("case", list(_berhu_bad_cases()))
def test_berhu_rejects_bad_input(case):
    args, kwargs, err, match = _berhu_bad_cases()[case]
    with pytest.raises(err, match=match):
        berhu(*args, **kwargs)


# ----------------------------------------------------------------------------------------------
# edge_aware_smoothness


@pytest.mark.parametrize(
    "size", [(H, W), (H, 1), (1, W), (1, 1), (H, 2), (2, W), (2, 2)], ids=lambda s: f"{s[0]}x{s[1]}"
)
@pytest.mark.parametrize("dtype", DTYPES)
def test_smoothness_matches_reference(dtype, size):
    for channels, image_channels in ((2, 3), (1, 1)):
        field, image = make_smoothness(B, channels, *size, dtype)
        field = noncontig(field).requires_grad_()
        image = noncontig(image[:, :image_channels])
        out, ref = edge_aware_smoothness(field, image), edge_aware_smoothness_ref(field, image)
        _close(out, ref, name="loss")
        g = torch.randn((), dtype=dtype).to(DEVICE)
        _close(*_grads(out, field, g), *_grads(ref, field, g), name="grad field")


def test_smoothness_gradcheck():
    field, image = make_smoothness(2, 2, 4, 5)
    field.requires_grad_()
    assert torch.autograd.gradcheck(lambda f: edge_aware_smoothness(f, image), (field,))


def test_smoothness_analytic():
    f64 = dict(dtype=torch.float64, device=DEVICE)
    y, x = torch.meshgrid(torch.arange(H, **f64), torch.arange(W, **f64), indexing="ij")
    # A plane a x + b y under a flat image: every |d_x F| is |a|, every |d_y F| is |b|, weights 1.
    plane = (0.7 * x - 0.4 * y).expand(B, 1, H, W)
    flat = torch.full((B, 3, H, W), 0.5, **f64)
    assert edge_aware_smoothness(plane, flat).item() == pytest.approx(0.7 + 0.4, rel=1e-12)
    # A vertical image edge of height 0.6 in every channel between columns 4 and 5 scales the x
    # differences across it by exp(-0.6).
    edge = flat + 0.6 * (x >= 5).to(torch.float64)
    expected = 0.7 * ((W - 2) + torch.exp(torch.tensor(-0.6, dtype=torch.float64))) / (W - 1) + 0.4
    assert edge_aware_smoothness(plane, edge).item() == pytest.approx(expected.item(), rel=1e-12)


def test_smoothness_gives_image_no_gradient():
    field, image = make_smoothness(1, 1, 4, 5)
    field.requires_grad_()
    image.requires_grad_()
    edge_aware_smoothness(field, image).backward()
    assert image.grad is None and field.grad is not None


def _smoothness_bad_cases():
    field, image = make_smoothness(2, 1, 4, 5)
    return {
        "field rank": ((field[0], image), ValueError, "field must be 4-D"),
        "field dtype": ((field.to(torch.int32), image), TypeError, "field must be float32 or float64"),
        "image type": ((field, image.cpu().numpy()), TypeError, "image must be a torch.Tensor"),
        "image dtype": ((field, image.float()), TypeError, "image has dtype torch.float32"),
        "image batch": ((field, image[:1]), ValueError, "image batch size"),
        "image height": ((field, image[:, :, :3]), ValueError, "image height"),
        "image width": ((field, image[..., :4]), ValueError, "image width"),
        "image device": ((field, image.to("meta")), ValueError, "image must be on a CPU or CUDA device"),
    }


@pytest.mark.parametrize("case", list(_smoothness_bad_cases()))
def test_smoothness_rejects_bad_input(case):
    args, err, match = _smoothness_bad_cases()[case]
    with pytest.raises(err, match=match):
        edge_aware_smoothness(*args)


# ----------------------------------------------------------------------------------------------
# torch.library registration (schema, fake tensors, autograd, AOT dispatch)


@pytest.mark.parametrize("mask", [False, True], ids=["no_mask", "mask"])
def test_berhu_opcheck(mask):
    pred, target = (t.requires_grad_() for t in make_regression(2, 2, 4, 5))
    m = torch.rand(2, 1, 4, 5, dtype=pred.dtype).to(DEVICE) if mask else None
    torch.library.opcheck(torch.ops.movingindoor.berhu.default, (pred, target, m, 0.2))


def test_smoothness_opcheck():
    field, image = make_smoothness(2, 2, 4, 5)
    torch.library.opcheck(torch.ops.movingindoor.edge_aware_smoothness.default, (field.requires_grad_(), image))


def test_launch_rejects_a_tensor_on_another_device():
    """The custom op called directly (as opcheck does) bypasses the public checks: a mask on another
    device must be a clear error naming it, never a kernel reading another device's pointer (which
    segfaulted). On the CPU the other device is "meta" (the dispatcher would send the op itself to
    its fake implementation, so the launch is called directly)."""
    pred, target = make_regression(1, 1, 4, 5)
    other = "cpu" if ON_CUDA else "meta"
    mask = torch.ones(1, 1, 4, 5, dtype=pred.dtype, device=other)
    match = rf"berhu_max_count launches on {pred.device.type}.* argument mask has .*device {other}"
    flat = [t.reshape(-1) for t in (pred, target, mask)]
    outputs = [pred.new_empty((2,)), torch.empty(2, dtype=torch.int32, device=pred.device)]
    with pytest.raises(ValueError, match=match):
        launch(losses.berhu_max_count, (2,), [*flat, 1, 1, 20, *outputs], pred.device)
    if ON_CUDA:
        with pytest.raises(ValueError, match=match):
            torch.ops.movingindoor.berhu.default(pred, target, mask, 0.2)
