"""The public ops inside torch.compile'd code (on the test device) and under CUDA-graph capture (CUDA only).

Each op must trace into one graph (``fullgraph=True``) as its custom op, not as the Python around
its Warp launches, and the compiled forward and backward must equal eager ones. Most cases use the
``aot_eager`` backend (dynamo + AOTAutograd, which is what exercises ``register_fake`` and
``register_autograd``) because an Inductor compile costs seconds on the CPU; one case goes through
Inductor itself. The CUDA-graph test captures forward + backward once and replays it on new input
values.
"""
from __future__ import annotations

import pytest
import torch
from conftest import DEVICE, assert_close

import kernels
from bench._common import capture
from bench.bench_cspn import make_inputs as make_cspn
from bench.bench_ssim import make_inputs as make_pair
from bench.bench_warping import make_inputs as make_warp
from tests.kernels.test_geometry import make_camera, make_depth, make_pose
from tests.kernels.test_losses import make_regression, make_smoothness

F32 = torch.float32
B, H, W = 2, 6, 7
# The public functions by name.
WARP_OPS = kernels.ops("warp")


def _case(op: str, device=DEVICE, seed=0):
    """(function, inputs, indices of the inputs that get gradients) for one public op."""
    dev = torch.device(device)
    torch.manual_seed(seed)  # the factories draw on the CPU, some from its global generator
    if op == "bilinear_warp":
        fn = lambda im, fl: WARP_OPS.bilinear_warp(im, fl, "zeros")  # noqa: E731
        return fn, make_warp(B, 3, H, W, F32, dev, 1.5, seed=seed), (0, 1)
    if op in ("ssim", "photometric_error"):
        return getattr(WARP_OPS, op), make_pair(B, 3, H, W, F32, dev, seed=seed), (0, 1)
    if op == "berhu":
        pred, target = make_regression(B, 2, H, W, F32, dev)
        mask = (torch.rand(B, 1, H, W) > 0.3).to(dev, F32)
        return lambda p, t, m: WARP_OPS.berhu(p, t, m, 0.2), (pred, target, mask), (0, 1)
    if op == "edge_aware_smoothness":
        return WARP_OPS.edge_aware_smoothness, make_smoothness(B, 2, H, W, F32, dev), (0,)
    if op in ("backproject", "depth_normals"):
        K_inv = torch.linalg.inv(make_camera(B, H, W, F32, dev))
        return getattr(WARP_OPS, op), (make_depth(B, H, W, F32, dev), K_inv), (0, 1) if op == "backproject" else (0,)
    if op == "rigid_flow":
        inputs = (make_depth(B, H, W, F32, dev), make_camera(B, H, W, F32, dev), make_pose(B, F32, dev))
        return WARP_OPS.rigid_flow, inputs, (0, 2)
    if op == "cspn_propagate":
        # 3 steps: one fused two-step launch and one single step.
        fn = lambda f, a, s, m: WARP_OPS.cspn_propagate(f, a, s, m, 3)  # noqa: E731
        return fn, make_cspn(B, 2, H, W, F32, dev, seed=seed), (0, 1)
    raise KeyError(op)


def _leaves(inputs, wrt):
    """Fresh leaf copies of ``inputs``; those at ``wrt`` require grad."""
    return [t.detach().clone().requires_grad_(i in wrt) for i, t in enumerate(inputs)]


def _first(out):
    return out[0] if isinstance(out, tuple) else out


def _as_tuple(out):
    return out if isinstance(out, tuple) else (out,)


def _forward_backward(fn, inputs, wrt, grad_out):
    """fn's outputs (detached) and the gradients of <first output, grad_out> at inputs[wrt]."""
    out = fn(*inputs)
    grads = torch.autograd.grad(_first(out), [inputs[i] for i in wrt], grad_out)
    return [o.detach() for o in _as_tuple(out)], list(grads)


class _RecordingBackend:
    """``aot_eager`` that keeps the FX graphs dynamo hands it."""

    def __init__(self):
        self.graphs = []
        self._aot_eager = torch._dynamo.lookup_backend("aot_eager")

    def __call__(self, gm, example_inputs):
        self.graphs.append(gm)
        return self._aot_eager(gm, example_inputs)


@pytest.mark.parametrize("op", kernels.__all__)
def test_op_in_compiled_graph_matches_eager(op):
    torch._dynamo.reset()
    fn, inputs, wrt = _case(op)
    backend = _RecordingBackend()
    compiled = torch.compile(fn, backend=backend, fullgraph=True)
    eager_in, comp_in = _leaves(inputs, wrt), _leaves(inputs, wrt)
    grad_out = torch.randn_like(_first(fn(*eager_in)))
    out_e, g_e = _forward_backward(fn, eager_in, wrt, grad_out)
    out_c, g_c = _forward_backward(compiled, comp_in, wrt, grad_out)
    assert len(backend.graphs) == 1
    # The op is one node of the graph: dynamo did not trace into the Warp launches.
    code = backend.graphs[0].code
    assert f"torch.ops.movingindoor.{op}.default" in code, code
    for k, (a, e) in enumerate(zip(out_c, out_e)):
        assert_close(a, e, name=f"{op} output {k}")
    for i, a, e in zip(wrt, g_c, g_e):
        assert_close(a, e, name=f"{op} grad of input {i}")


def test_ops_with_dynamic_shapes():
    # The fake implementations must work with symbolic sizes: one graph serves two image sizes.
    torch._dynamo.reset()

    def loss(image, flow, target):
        warped = WARP_OPS.bilinear_warp(image, flow, "border")[0]
        return WARP_OPS.ssim(target, warped).mean() + WARP_OPS.edge_aware_smoothness(flow, target)

    backend = _RecordingBackend()
    compiled = torch.compile(loss, backend=backend, fullgraph=True, dynamic=True)
    for h, w in ((5, 6), (7, 9)):
        image, flow = make_warp(1, 3, h, w, F32, DEVICE, 1.5)
        target = torch.rand(1, 3, h, w).to(DEVICE)
        out = compiled(image, flow, target)
        ref = loss(image, flow, target)
        assert_close(out.detach(), ref.detach(), name=f"{h}x{w}")
        for a, e in zip(torch.autograd.grad(out, (image, flow)), torch.autograd.grad(ref, (image, flow))):
            assert_close(a, e, name=f"{h}x{w} grad")
    assert len(backend.graphs) == 1


@pytest.mark.parametrize("op", ["photometric_error", "berhu"])
def test_float_default_arguments_with_dynamic_shapes(op):
    torch._dynamo.reset()
    fn = getattr(WARP_OPS, op)
    compiled = torch.compile(lambda a, b: fn(a, b).mean(), backend="aot_eager", fullgraph=True, dynamic=True)
    for h, w in ((5, 6), (7, 9)):
        a, b = torch.rand(1, 3, h, w).to(DEVICE), torch.rand(1, 3, h, w).to(DEVICE)
        assert_close(compiled(a, b), fn(a, b).mean(), name=f"{op} {h}x{w}")


def _view_synthesis_loss(ops, tgt, src, flow):
    """A stage-1-like loss over two ops with torch glue around them, for a real Inductor build."""
    warped = ops.bilinear_warp(src, 0.5 * flow, "border")[0]
    return ops.photometric_error(tgt, warped, 0.85).mean() + 0.1 * flow.abs().mean()


@pytest.mark.parametrize(
    "device",
    ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA"))],
)
def test_inductor_build_matches_eager_and_reference(device, tmp_path, monkeypatch):
    torch._dynamo.reset()
    # A fresh Inductor cache: its keys do not cover the custom ops' schemas, so a build cached before
    # an op's signature changed would be replayed against the new one.
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "inductor"))
    warp_ops, torch_ops = kernels.ops("warp"), kernels.ops("torch")
    compiled = torch.compile(lambda *a: _view_synthesis_loss(warp_ops, *a), fullgraph=True)  # inductor
    tgt = torch.rand(B, 3, H, W).to(device)
    src, flow = make_warp(B, 3, H, W, F32, device, 1.5)
    results = {}
    for name, fn in (("compiled", compiled), ("eager", lambda *a: _view_synthesis_loss(warp_ops, *a)),
                     ("reference", lambda *a: _view_synthesis_loss(torch_ops, *a))):  # fmt: skip
        s, f = src.detach().clone().requires_grad_(), flow.detach().clone().requires_grad_()
        out = fn(tgt, s, f)
        results[name] = [out.detach(), *torch.autograd.grad(out, (s, f))]
    for other in ("eager", "reference"):
        for k, (a, e) in enumerate(zip(results["compiled"], results[other])):
            assert_close(a, e, name=f"compiled vs {other}, item {k}")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("op", kernels.__all__)
def test_op_under_cuda_graph_capture(op):
    fn, inputs, wrt = _case(op, "cuda")
    static = _leaves(inputs, wrt)
    grad_out = torch.randn_like(_first(fn(*static)))

    def step():
        return _forward_backward(fn, static, wrt, grad_out)

    # Warm-up on a side stream (loads the Warp modules, primes the caching allocator and the Warp
    # view of that stream), then capture on it.
    side = torch.cuda.Stream()
    side.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(side):
        for _ in range(2):
            step()
    torch.cuda.current_stream().wait_stream(side)
    captured = []
    # bench's capture: a failed capture cleans up, so it cannot break the tests after this one.
    graph = capture(lambda: captured.extend(step()), side)
    outs, grads = captured

    new_inputs = [t.detach() for t in _case(op, "cuda", seed=1)[1]]  # new values, same factory
    assert not torch.equal(new_inputs[0], static[0].detach())
    with torch.no_grad():
        for s, n in zip(static, new_inputs):
            s.copy_(n)
    graph.replay()
    torch.cuda.synchronize()
    out_e, g_e = _forward_backward(fn, _leaves(new_inputs, wrt), wrt, grad_out)
    for k, (a, e) in enumerate(zip(outs, out_e)):
        assert_close(a, e, name=f"{op} replayed output {k}")
    for i, a, e in zip(wrt, grads, g_e):
        assert_close(a, e, name=f"{op} replayed grad of input {i}")
