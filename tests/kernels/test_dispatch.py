"""The two call paths of every op (kernels._warp.WarpOp): the direct eager path and the custom op.

Eager calls skip torch's dispatcher (an autograd.Function around the same implementation); the
compiler, tensor subclasses and opcheck see the custom op. Both must give the same values and
gradients, bit for bit on the CPU, and neither may be silently differentiable twice.
"""
from __future__ import annotations

import pytest
import torch
from torch._subclasses.fake_tensor import FakeTensorMode

import kernels
from kernels import _warp

g = torch.Generator().manual_seed(3)


def _r(*shape, lo=0.0, hi=1.0):
    return torch.rand(*shape, generator=g, dtype=torch.float64) * (hi - lo) + lo


def _cases():
    B, H, W = 2, 7, 9
    K = torch.tensor([[5.0, 0, 4.0], [0, 5.0, 3.0], [0, 0, 1]], dtype=torch.float64).expand(B, 3, 3).contiguous()
    T = torch.eye(4, dtype=torch.float64).expand(B, 4, 4).clone()
    T[:, :3, 3] = torch.tensor([0.1, -0.05, 0.02], dtype=torch.float64)
    return {
        "bilinear_warp": (lambda a: kernels.bilinear_warp(*a)[0], [_r(B, 3, H, W), _r(B, 2, H, W, lo=-2, hi=2)]),
        "ssim": (lambda a: kernels.ssim(*a), [_r(B, 3, H, W), _r(B, 3, H, W)]),
        "photometric_error": (lambda a: kernels.photometric_error(*a), [_r(B, 3, H, W), _r(B, 3, H, W)]),
        "berhu": (lambda a: kernels.berhu(*a), [_r(B, 2, H, W), _r(B, 2, H, W)]),
        "edge_aware_smoothness": (lambda a: kernels.edge_aware_smoothness(*a), [_r(B, 1, H, W), _r(B, 3, H, W)]),
        "backproject": (lambda a: kernels.backproject(a[0], torch.linalg.inv(K)), [_r(B, 1, H, W, lo=1, hi=3)]),
        "rigid_flow": (lambda a: kernels.rigid_flow(a[0], K, T)[0], [_r(B, 1, H, W, lo=1, hi=3)]),
        "depth_normals": (lambda a: kernels.depth_normals(a[0], torch.linalg.inv(K)), [_r(B, 1, H, W, lo=1, hi=3)]),
        "cspn_propagate": (
            lambda a: kernels.cspn_propagate(a[0], a[1], a[2], (a[3] > 0.8).double(), 5),
            [_r(B, 2, H, W), _r(B, 8, H, W, lo=-1, hi=1), _r(B, 2, H, W), _r(B, 1, H, W)],
        ),
    }


def _run(fn, inputs):
    leaves = [t.clone().requires_grad_() for t in inputs]
    out = fn(leaves)
    grad_out = torch.linspace(-1, 1, out.numel(), dtype=out.dtype).view_as(out)
    grads = torch.autograd.grad(out, leaves, grad_out, allow_unused=True)
    return out.detach(), grads


@pytest.fixture
def op_path(monkeypatch):
    """Every WarpOp call through the custom op (as under the compiler)."""
    monkeypatch.setattr(_warp.WarpOp, "__call__", lambda self, *args: self.op(*args))


@pytest.mark.parametrize("name", sorted(_cases()))
def test_paths_agree_bitwise(name, monkeypatch):
    fn, inputs = _cases()[name]
    out_eager, grads_eager = _run(fn, inputs)
    monkeypatch.setattr(_warp.WarpOp, "__call__", lambda self, *args: self.op(*args))
    out_op, grads_op = _run(fn, inputs)
    assert torch.equal(out_eager, out_op)
    for a, b in zip(grads_eager, grads_op):
        assert (a is None and b is None) or torch.equal(a, b)


def test_eager_path_skips_the_dispatcher(monkeypatch):
    """An eager call must not reach the custom op (that is the point of the eager path)."""
    def refuse(*args, **kwargs):
        raise AssertionError("the custom op was called")

    op = kernels.warping._bilinear_warp
    monkeypatch.setattr(op, "op", refuse)
    image, flow = _r(1, 3, 5, 6).requires_grad_(), _r(1, 2, 5, 6)
    kernels.bilinear_warp(image, flow)[0].sum().backward()
    kernels.bilinear_warp(image.detach(), flow)
    image0 = image.detach()
    with pytest.raises(AssertionError, match="custom op was called"):
        with FakeTensorMode() as mode:
            kernels.bilinear_warp(mode.from_tensor(image0), mode.from_tensor(flow))


def test_fake_tensors_take_the_custom_op():
    """Tracing (fake tensors) goes through the op's fake implementation: shapes, no kernel."""
    with FakeTensorMode() as mode:
        image = mode.from_tensor(_r(2, 3, 5, 6))
        flow = mode.from_tensor(_r(2, 2, 5, 6))
        warped, valid = kernels.bilinear_warp(image, flow)
    assert warped.shape == (2, 3, 5, 6) and valid.shape == (2, 1, 5, 6)


@pytest.mark.parametrize("path", ["eager", "op"])
def test_double_backward_is_an_error(path, request):
    """Second derivatives are not implemented: both paths must refuse, never return zeros."""
    if path == "op":
        request.getfixturevalue("op_path")
    x, y = _r(1, 3, 5, 6).requires_grad_(), _r(1, 3, 5, 6)
    (gx,) = torch.autograd.grad(kernels.ssim(x, y).sum(), x, create_graph=True)
    with pytest.raises(RuntimeError):
        torch.autograd.grad(gx.sum(), x)


def test_rigid_flow_checks_values_once_per_unchanged_pair(monkeypatch):
    """The value check (a host sync) runs once for a (K, T) pair reused unchanged across calls,
    again after an in-place change, and still catches bad values in a new pair."""
    from kernels import geometry

    calls = []
    real = geometry._det3
    monkeypatch.setattr(geometry, "_det3", lambda M: calls.append(1) or real(M))
    monkeypatch.setattr(_warp, "_CHECKED", {})
    depth = _r(2, 1, 5, 6, lo=1, hi=2)
    K = torch.tensor([[5.0, 0, 2.5], [0, 5.0, 2.0], [0, 0, 1]], dtype=torch.float64).repeat(2, 1, 1)
    T = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
    for _ in range(3):
        kernels.rigid_flow(depth, K, T)
    assert len(calls) == 1
    T[0, 0, 3] = float("nan")  # in place: the version counter moves, the check runs again
    with pytest.raises(ValueError, match="T_src_tgt"):
        kernels.rigid_flow(depth, K, T)
    K2 = K.clone()
    K2[1] = 0.0
    with pytest.raises(ValueError, match="K"):
        kernels.rigid_flow(depth, K2, torch.eye(4, dtype=torch.float64).repeat(2, 1, 1))


def test_vmap_takes_the_custom_op():
    """torch.vmap's batched tensors have no storage of their own: they must reach the custom op
    (torch's per-sample fallback), not the kernels, and give the reference's values."""
    import warnings

    from kernels.reference import ssim_ref

    x, y = _r(2, 1, 3, 5, 6), _r(2, 1, 3, 5, 6)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the fallback's performance warning
        out = torch.vmap(kernels.ssim)(x, y)
    torch.testing.assert_close(out, torch.vmap(ssim_ref)(x, y), rtol=1e-9, atol=1e-12)


def test_matrix_finiteness_checked_once_per_unchanged_tensor(monkeypatch):
    """check_matrices' finiteness check (a host sync) runs once for a K_inv reused unchanged, again
    after an in-place change, and still refuses a non-finite one."""
    counted = []
    real = _warp.remember_checked
    monkeypatch.setattr(_warp, "remember_checked", lambda t, what: counted.append(what) or real(t, what))
    monkeypatch.setattr(_warp, "_CHECKED", {})
    depth = _r(2, 1, 5, 6, lo=1, hi=2)
    K_inv = torch.linalg.inv(torch.tensor([[5.0, 0, 2.5], [0, 5.0, 2.0], [0, 0, 1]], dtype=torch.float64)).repeat(2, 1, 1)
    for _ in range(3):
        kernels.depth_normals(depth, K_inv)
        kernels.backproject(depth, K_inv)
    assert counted == ["finite"]
    K_inv[1, 0, 0] = float("inf")
    with pytest.raises(ValueError, match="K_inv must be finite"):
        kernels.depth_normals(depth, K_inv)


def test_inference_mode_tensors_are_checked_every_time():
    """Inference tensors have no version counter: their value checks run on every call (no memo)."""
    depth = _r(1, 1, 5, 6, lo=1, hi=2)
    with torch.inference_mode():
        K_inv = torch.eye(3, dtype=torch.float64).repeat(1, 1, 1)
        ref = kernels.reference.backproject_ref(depth, K_inv)
        torch.testing.assert_close(kernels.backproject(depth, K_inv), ref)
        K_inv[0, 0, 0] = float("nan")
        with pytest.raises(ValueError, match="K_inv must be finite"):
            kernels.backproject(depth, K_inv)


@pytest.mark.filterwarnings("ignore::torch.jit.TracerWarning")  # the shape checks, constant in a trace
def test_dispatch_modes_and_jit_trace_see_the_custom_op():
    """make_fx (a dispatch mode) and torch.jit.trace record movingindoor::ssim, not a bare empty_like."""
    from torch.fx.experimental.proxy_tensor import make_fx

    x, y = _r(1, 3, 5, 6), _r(1, 3, 5, 6)
    gm = make_fx(lambda a, b: kernels.ssim(a, b) * 2)(x, y)
    assert "movingindoor.ssim" in gm.code
    torch.testing.assert_close(gm(x, y), kernels.reference.ssim_ref(x, y) * 2)
    traced = torch.jit.trace(lambda a, b: kernels.ssim(a, b), (x, y), check_trace=False)
    assert "movingindoor::ssim" in str(traced.graph)


@pytest.mark.parametrize("bad", ["bool", "half", "int64", "rank"])
def test_direct_op_calls_refuse_other_dtypes_and_ranks(bad):
    """Called directly (as opcheck does), an op's launch refuses a mask of another dtype or rank
    instead of reading it as floats (the descriptors carry no type)."""
    p, t = _r(1, 2, 4, 5).float(), _r(1, 2, 4, 5).float()
    mask = {"bool": torch.ones(1, 1, 4, 5, dtype=torch.bool), "half": torch.ones(1, 1, 4, 5, dtype=torch.half),
            "int64": torch.ones(1, 1, 4, 5, dtype=torch.int64), "rank": torch.ones(1, 4, 5)}[bad]
    match = "3-D array|4-D array" if bad == "rank" else "one floating dtype"
    with pytest.raises(ValueError, match=match):
        torch.ops.movingindoor.berhu(p, t, mask, 0.2)


def test_berhu_ref_is_zero_at_threshold_zero():
    """c = threshold * max|d| = 0 gives 0 and a zero gradient (the docstring's promise), NaN stays NaN."""
    from kernels.reference import berhu_ref

    p, t = _r(1, 2, 3, 4).requires_grad_(), _r(1, 2, 3, 4)
    loss = berhu_ref(p, t, threshold=0.0)
    (g,) = torch.autograd.grad(loss, p)
    assert loss.item() == 0.0 and torch.equal(g, torch.zeros_like(g))
    q = p.detach().clone()
    q[0, 0, 0, 0] = float("nan")
    assert torch.isnan(berhu_ref(q, t))


def test_launch_replay_sets_every_argument():
    """Repeated launches of one kernel replay one recorded wp.Launch: each call's tensors, whether
    laid out as the previous call's (only the data pointer changes), with other strides or shapes,
    or passed as prebuilt descriptors, must reach the kernel (against torch; scalars: the next test)."""
    from kernels.geometry import backproject_fwd

    def expected(depth, K_inv):
        B, _, H, W = depth.shape
        ys, xs = torch.meshgrid(torch.arange(H, dtype=depth.dtype), torch.arange(W, dtype=depth.dtype), indexing="ij")
        rays = torch.einsum("bij,jhw->bihw", K_inv, torch.stack([xs, ys, torch.ones_like(xs)]))
        return depth * rays

    calls = [(2, 5, 6, False, False), (2, 5, 6, False, False), (2, 5, 6, True, False), (3, 4, 7, False, True),
             (2, 5, 6, False, False)]  # fmt: skip
    for B, H, W, transposed, descriptors in calls:
        depth = _r(B, 1, W, H).transpose(2, 3) if transposed else _r(B, 1, H, W)
        K_inv = _r(B, 3, 3)
        points = torch.empty(B, 3, H, W, dtype=torch.float64)
        args = [depth, K_inv, points]
        if descriptors:
            args = [_warp.to_wp(t) for t in args]
        _warp.launch(backproject_fwd, (B, H, W), args, depth.device, dtype=depth.dtype)
        torch.testing.assert_close(points, expected(depth, K_inv), rtol=1e-12, atol=1e-12)


@_warp.wp.kernel(enable_backward=False)
def _scaled_sum(v: _warp.wp.vec3d, s: float, x: _warp.wp.array2d(dtype=_warp.wp.float64),
                out: _warp.wp.array1d(dtype=_warp.wp.float64)):  # fmt: skip
    i = _warp.wp.tid()
    out[i] = _warp.wp.float64(s) * (v[0] * x[i, 0] + v[1] * x[i, 1] + v[2] * x[i, 2])


def test_launch_replay_scalars_and_warp_values():
    """Float, Warp-vector and tensor arguments of repeated launches all reach the kernel."""
    for n, s, v in ((5, 2.0, (1.0, 2.0, 3.0)), (5, -1.0, (0.5, 0.0, 1.0)), (7, 3.0, (2.0, 1.0, 0.0))):
        x = _r(n, 3)
        out = torch.empty(n, dtype=torch.float64)
        _warp.launch(_scaled_sum, (n,), [_warp.wp.vec3d(*v), s, x, out], x.device, dtype=torch.float64)
        torch.testing.assert_close(out, s * (x @ torch.tensor(v, dtype=torch.float64)), rtol=1e-6, atol=1e-12)


def test_launch_refuses_misplaced_arguments():
    """What a replayed launch could not tell apart is refused before it: a tensor where the kernel
    takes a scalar, a number where it takes an array, a wrong argument count; an empty launch is a
    no-op."""
    x, out = _r(4, 3), torch.empty(4, dtype=torch.float64)
    v = _warp.wp.vec3d(1.0, 1.0, 1.0)
    _warp.launch(_scaled_sum, (4,), [v, 1.0, x, out], x.device, dtype=torch.float64)
    with pytest.raises(ValueError, match="takes a scalar for s, got a tensor"):
        _warp.launch(_scaled_sum, (4,), [v, torch.tensor(1.0, dtype=torch.float64), x, out], x.device)
    with pytest.raises(TypeError, match="takes a 2-D array .* for x, got int"):
        _warp.launch(_scaled_sum, (4,), [v, 1.0, 3, out], x.device, dtype=torch.float64)
    with pytest.raises(ValueError, match="takes 4 arguments, got 3"):
        _warp.launch(_scaled_sum, (4,), [v, 1.0, x], x.device, dtype=torch.float64)
    before = out.clone()
    _warp.launch(_scaled_sum, (0,), [v, 2.0, x, out], x.device, dtype=torch.float64)
    assert torch.equal(out, before)
