"""CSPN propagation: a 3x3 affinity diffusion of a field with seeds re-imposed at every step.

Kernels (all ``enable_backward=False``, generic over ``wp.Float``, one thread per (b, y, x) looping
over the channels, so the nine weights of a pixel are read once for all channels):

* ``cspn_prepare``      normalised 3x3 weights ``w`` (B, 9, H, W) from the raw affinity, and the
  seeded initial state ``(1 - m) x + m s`` (or the masked ``(1 - m) x`` upstream gradient).
* ``cspn_step``         one propagation step with the seeds re-imposed on its output.
* ``cspn_step2``        two steps per launch (per-thread recompute of the 3x3 halo), forward only.
* ``cspn_step_bwd``     the adjoint of one step in gather form.
* ``cspn_grad_weights`` the per-pixel gradient of the 3x3 weights, accumulated over one segment.
* ``cspn_weights_bwd``  the per-pixel adjoint of the normalisation (through ``|a|`` and the max).

The weights are stored as a 3x3 stencil, channel ``k`` at offset ``(k // 3 - 1, k % 3 - 1)``, so
the centre weight is channel 4 and the affinity channel ``n`` is stencil channel ``n + n // 4``.
"""
from __future__ import annotations

import math
import numbers

import torch

from ._warp import check_like, check_tensor, launch, wp

CSPN_EPS = 1e-8  # the floor of the normaliser sum_m |a_m|, as in kernels.reference
# Forward steps per launch between stored states: 2 (cspn_step2) or 1 (cspn_step). A module
# setting, read at call time, so benchmarks can compare the two; results agree to rounding.
STEPS_PER_LAUNCH = 2

# ----------------------------------------------------------------------------------------------
# kernels


@wp.kernel(enable_backward=False)
def cspn_prepare(
    affinity: wp.array4d(dtype=wp.Float),
    x: wp.array4d(dtype=wp.Float),
    seeds: wp.array4d(dtype=wp.Float),
    seed_mask: wp.array4d(dtype=wp.Float),
    use_seeds: int,
    # outputs
    w: wp.array4d(dtype=wp.Float),
    x_seeded: wp.array4d(dtype=wp.Float),
):
    b, y, px = wp.tid()
    zero = x.dtype(0.0)
    one = x.dtype(1.0)
    total = zero
    for n in range(8):
        total += wp.abs(affinity[b, n, y, px])
    norm = wp.max(total, x.dtype(CSPN_EPS))
    wsum = zero
    for n in range(8):
        wn = affinity[b, n, y, px] / norm
        wsum += wn
        w[b, n + n // 4, y, px] = wn
    w[b, 4, y, px] = one - wsum
    m = seed_mask[b, 0, y, px]
    for c in range(x.shape[1]):
        v = (one - m) * x[b, c, y, px]
        if use_seeds != 0:
            v = v + m * seeds[b, c, y, px]
        x_seeded[b, c, y, px] = v


@wp.func
def propagate_at(
    f: wp.array4d(dtype=wp.Float),
    w: wp.array4d(dtype=wp.Float),
    seeds: wp.array4d(dtype=wp.Float),
    seed_mask: wp.array4d(dtype=wp.Float),
    b: int,
    c: int,
    y: int,
    x: int,
):
    """One step at one pixel: (1 - m) sum_k w_k f(clamp(p + off_k)) + m seeds."""
    acc = f.dtype(0.0)
    for k in range(9):
        yy = wp.clamp(y + k // 3 - 1, 0, f.shape[2] - 1)
        xx = wp.clamp(x + k % 3 - 1, 0, f.shape[3] - 1)
        acc += w[b, k, y, x] * f[b, c, yy, xx]
    m = seed_mask[b, 0, y, x]
    return (f.dtype(1.0) - m) * acc + m * seeds[b, c, y, x]


@wp.kernel(enable_backward=False)
def cspn_step(
    f: wp.array4d(dtype=wp.Float),
    w: wp.array4d(dtype=wp.Float),
    seeds: wp.array4d(dtype=wp.Float),
    seed_mask: wp.array4d(dtype=wp.Float),
    # outputs
    f_next: wp.array4d(dtype=wp.Float),
):
    b, y, x = wp.tid()
    for c in range(f.shape[1]):
        f_next[b, c, y, x] = propagate_at(f, w, seeds, seed_mask, b, c, y, x)


@wp.kernel(enable_backward=False)
def cspn_step2(
    f: wp.array4d(dtype=wp.Float),
    w: wp.array4d(dtype=wp.Float),
    seeds: wp.array4d(dtype=wp.Float),
    seed_mask: wp.array4d(dtype=wp.Float),
    # outputs
    f_next2: wp.array4d(dtype=wp.Float),
):
    """Two steps in one launch: each thread recomputes the first step at its 3x3 (clamped) taps.

    Nine times the arithmetic of the second step, half the launches and half the global-memory
    round trips of two ``cspn_step``; the same expression per pixel as two ``cspn_step``.
    """
    b, y, x = wp.tid()
    H = f.shape[2]
    W = f.shape[3]
    m = seed_mask[b, 0, y, x]
    for c in range(f.shape[1]):
        acc = f.dtype(0.0)
        for k in range(9):
            yy = wp.clamp(y + k // 3 - 1, 0, H - 1)
            xx = wp.clamp(x + k % 3 - 1, 0, W - 1)
            acc += w[b, k, y, x] * propagate_at(f, w, seeds, seed_mask, b, c, yy, xx)
        f_next2[b, c, y, x] = (f.dtype(1.0) - m) * acc + m * seeds[b, c, y, x]


@wp.func
def clamp_source(p: int, d: int, slot: int, n: int) -> int:
    """The ``slot``-th index q in [0, n) with clamp(q + d, 0, n - 1) == p, or -1.

    Slot 0 is the interior solution q = p - d. Slot 1 is the border pixel q = p itself when its
    offset d leaves the image and replicate padding clamps it back onto p. These are all solutions.
    """
    if slot == 0:
        q = p - d
        if q >= 0 and q < n:
            return q
        return -1
    if d != 0 and (p + d < 0 or p + d >= n):
        return p
    return -1


@wp.kernel(enable_backward=False)
def cspn_step_bwd(
    u_next: wp.array4d(dtype=wp.Float),
    w: wp.array4d(dtype=wp.Float),
    seed_mask: wp.array4d(dtype=wp.Float),
    # outputs
    u: wp.array4d(dtype=wp.Float),
):
    """u(p) = (1 - m(p)) sum over every (k, q) whose clamped tap lands on p of w_k(q) u_next(q)."""
    b, y, x = wp.tid()
    H = u.shape[2]
    W = u.shape[3]
    keep = u.dtype(1.0) - seed_mask[b, 0, y, x]
    for c in range(u.shape[1]):
        acc = u.dtype(0.0)
        for k in range(9):
            for sy in range(2):
                qy = clamp_source(y, k // 3 - 1, sy, H)
                for sx in range(2):
                    qx = clamp_source(x, k % 3 - 1, sx, W)
                    if qy >= 0 and qx >= 0:
                        acc += w[b, k, qy, qx] * u_next[b, c, qy, qx]
        u[b, c, y, x] = keep * acc


@wp.kernel(enable_backward=False)
def cspn_grad_weights(
    u_seg: wp.array4d(dtype=wp.Float),
    f_seg: wp.array4d(dtype=wp.Float),
    n_steps: int,
    accumulate: int,
    # outputs
    grad_w: wp.array4d(dtype=wp.Float),
):
    """grad_w_k(p) (+)= sum_i sum_c U_{s+i+1}(p) F_{s+i}(clamp(p + off_k)) over one segment.

    ``u_seg`` and ``f_seg`` hold the segment's steps i = 0..n_steps-1 stacked along the batch
    dimension (row i * B + b). The weight sits at p, so this is per pixel; one read-modify-write of
    ``grad_w`` per segment instead of one per step.
    """
    b, y, x = wp.tid()
    B = grad_w.shape[0]
    H = grad_w.shape[2]
    W = grad_w.shape[3]
    for k in range(9):
        yy = wp.clamp(y + k // 3 - 1, 0, H - 1)
        xx = wp.clamp(x + k % 3 - 1, 0, W - 1)
        g = grad_w.dtype(0.0)
        for i in range(n_steps):
            for c in range(u_seg.shape[1]):
                g += u_seg[i * B + b, c, y, x] * f_seg[i * B + b, c, yy, xx]
        if accumulate != 0:
            g = grad_w[b, k, y, x] + g
        grad_w[b, k, y, x] = g


@wp.kernel(enable_backward=False)
def cspn_weights_bwd(
    affinity: wp.array4d(dtype=wp.Float),
    w: wp.array4d(dtype=wp.Float),
    grad_w: wp.array4d(dtype=wp.Float),
    # outputs
    grad_affinity: wp.array4d(dtype=wp.Float),
):
    b, y, x = wp.tid()
    zero = w.dtype(0.0)
    total = zero
    for n in range(8):
        total += wp.abs(affinity[b, n, y, x])
    eps = w.dtype(CSPN_EPS)
    norm = wp.max(total, eps)
    # w_c = 1 - sum_n w_n, so the total gradient of w_n is h_n = g_n - g_c.
    gc = grad_w[b, 4, y, x]
    hw = zero
    for n in range(8):
        hw += (grad_w[b, n + n // 4, y, x] - gc) * w[b, n + n // 4, y, x]
    for n in range(8):
        a = affinity[b, n, y, x]
        g = grad_w[b, n + n // 4, y, x] - gc
        # d norm / d a_n = sign(a_n) while the floor is inactive (torch: sign(0) = 0, clamp passes at ==).
        if total >= eps:
            if a > zero:
                g = g - hw
            elif a < zero:
                g = g + hw
        grad_affinity[b, n, y, x] = g / norm


# Declare the float32 and float64 overloads up front, so the module compiles once with both instead
# of being rebuilt the first time each dtype is launched.
_KERNELS = (cspn_prepare, cspn_step, cspn_step2, cspn_step_bwd, cspn_grad_weights, cspn_weights_bwd)
for _kernel in _KERNELS:
    for _dtype in (wp.float32, wp.float64):
        _arrays = [a.label for a in _kernel.adj.args if wp.types.is_array(a.type)]
        wp.overload(_kernel, {name: wp.array4d(dtype=_dtype) for name in _arrays})

# ----------------------------------------------------------------------------------------------
# checkpoint schedule


def checkpoint_interval(steps: int) -> int:
    """Checkpoint spacing k = ceil(sqrt(steps)), which minimises ceil(steps / k) + k - 1 buffers."""
    return max(1, math.ceil(math.sqrt(steps)))


def _n_checkpoints(steps: int) -> int:
    return -(-steps // checkpoint_interval(steps))


# ----------------------------------------------------------------------------------------------
# torch ops


@torch.library.custom_op("movingindoor::cspn_propagate", mutates_args=())
def _cspn(
    flow0: torch.Tensor, affinity: torch.Tensor, seeds: torch.Tensor, seed_mask: torch.Tensor, steps: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Returns the output F_S and the checkpoints (ceil(S / k), B, C, H, W) = F_0, F_k, F_2k, ..."""
    B, C, H, W = flow0.shape
    dev = flow0.device
    k = checkpoint_interval(steps)
    ckpt = flow0.new_empty((_n_checkpoints(steps), B, C, H, W))
    w = flow0.new_empty((B, 9, H, W))
    launch(cspn_prepare, (B, H, W), [affinity, flow0, seeds, seed_mask, 1, w, ckpt[0]], dev)
    out = torch.empty_like(flow0)
    # The states the backward needs are F_k, F_2k, ... (checkpoints) and the output F_S; between
    # two of them the steps go through scratch buffers, two at a time when fused.
    stops = [(j * k, ckpt[j]) for j in range(1, ckpt.shape[0])] + [(steps, out)]
    tmp = [torch.empty_like(flow0) for _ in range(min(2, k - 1))]
    n_tmp = 0
    src = ckpt[0]
    t = 0
    for stop, target in stops:
        while t < stop:
            n = 2 if STEPS_PER_LAUNCH == 2 and stop - t >= 2 else 1
            if t + n == stop:
                dst = target
            else:  # never src: src is the previous scratch buffer or a checkpoint
                dst = tmp[n_tmp % len(tmp)]
                n_tmp += 1
            launch(cspn_step2 if n == 2 else cspn_step, (B, H, W), [src, w, seeds, seed_mask, dst], dev)
            src = dst
            t += n
    return out, ckpt


@_cspn.register_fake
def _(flow0, affinity, seeds, seed_mask, steps):
    B, C, H, W = flow0.shape
    return flow0.new_empty(flow0.shape), flow0.new_empty((_n_checkpoints(steps), B, C, H, W))


@torch.library.custom_op("movingindoor::cspn_propagate_bwd", mutates_args=())
def _cspn_backward(
    grad_out: torch.Tensor,
    affinity: torch.Tensor,
    seeds: torch.Tensor,
    seed_mask: torch.Tensor,
    ckpt: torch.Tensor,
    steps: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    B, C, H, W = grad_out.shape
    dev = grad_out.device
    k = checkpoint_interval(steps)
    n_seg = ckpt.shape[0]
    # One segment's states F_s .. F_{s+L-1} and gradients U_{s+1} .. U_{s+L} (slot i = step s + i).
    f_seg = grad_out.new_empty((k, B, C, H, W))
    u_seg = grad_out.new_empty((k, B, C, H, W))
    w = grad_out.new_empty((B, 9, H, W))
    grad_w = grad_out.new_empty((B, 9, H, W))
    grad_flow0 = torch.empty_like(grad_out)
    # U_S = (1 - m) grad_out, the gradient of the last step's propagated value, tops the last segment.
    last = steps - (n_seg - 1) * k
    launch(cspn_prepare, (B, H, W), [affinity, grad_out, seeds, seed_mask, 0, w, u_seg[last - 1]], dev)
    for j in reversed(range(n_seg)):
        start = j * k
        n = min(k, steps - start)
        f_seg[0].copy_(ckpt[j])
        for i in range(1, n):  # recompute the segment's states from its checkpoint
            launch(cspn_step, (B, H, W), [f_seg[i - 1], w, seeds, seed_mask, f_seg[i]], dev)
        for i in reversed(range(1, n)):  # U_{s+i} from U_{s+i+1}
            launch(cspn_step_bwd, (B, H, W), [u_seg[i], w, seed_mask, u_seg[i - 1]], dev)
        u_flat, f_flat = u_seg.view(k * B, C, H, W), f_seg.view(k * B, C, H, W)
        launch(cspn_grad_weights, (B, H, W), [u_flat, f_flat, n, int(j != n_seg - 1), grad_w], dev)
        # U_s tops the previous (full) segment, whose slot k - 1 this segment no longer needs;
        # U_0 = (1 - m) dL/dF_0 is the gradient of flow0. (k = 1 only for S = 1, where j = 0.)
        dst = grad_flow0 if j == 0 else u_seg[k - 1]
        launch(cspn_step_bwd, (B, H, W), [u_seg[0], w, seed_mask, dst], dev)
    grad_affinity = torch.empty_like(affinity)
    launch(cspn_weights_bwd, (B, H, W), [affinity, w, grad_w, grad_affinity], dev)
    return grad_flow0, grad_affinity


@_cspn_backward.register_fake
def _(grad_out, affinity, seeds, seed_mask, ckpt, steps):
    return torch.empty_like(grad_out), torch.empty_like(affinity)


def _cspn_setup(ctx, inputs, output):
    _, affinity, seeds, seed_mask, steps = inputs
    _, ckpt = output
    ctx.mark_non_differentiable(ckpt)
    ctx.save_for_backward(affinity, seeds, seed_mask, ckpt)
    ctx.steps = steps


def _cspn_grad(ctx, grad_out, _grad_ckpt):
    affinity, seeds, seed_mask, ckpt = ctx.saved_tensors
    grad_flow0, grad_affinity = _cspn_backward(grad_out.contiguous(), affinity, seeds, seed_mask, ckpt, ctx.steps)
    return grad_flow0, grad_affinity, None, None, None


_cspn.register_autograd(_cspn_grad, setup_context=_cspn_setup)


# ----------------------------------------------------------------------------------------------
# public function


def cspn_propagate(
    flow0: torch.Tensor,
    affinity: torch.Tensor,
    seeds: torch.Tensor,
    seed_mask: torch.Tensor,
    steps: int = 16,
) -> torch.Tensor:
    """Convolutional spatial propagation (CSPN, 3x3, replicate padding) with seeds re-imposed.

    With the neighbour offsets (dy, dx) of the affinity channels n = 0..7 in row-major order
    (-1,-1), (-1,0), (-1,1), (0,-1), (0,1), (1,-1), (1,0), (1,1)::

        w_n = a_n / max(sum_m |a_m|, 1e-8),   w_c = 1 - sum_n w_n
        F <- (1 - m) F + m seeds                                     (before every step)
        F'(y, x) = w_c F(y, x) + sum_n w_n F(clamp(y + dy_n), clamp(x + dx_n))
        output = (1 - m) F_S + m seeds

    so the output equals ``seeds`` exactly where ``seed_mask == 1``. Equals
    :func:`kernels.reference.cspn_propagate_ref`.

    Backward (gather form, bit-reproducible): with U_S = (1 - m) dL/doutput, each step back is
    U_t(p) = (1 - m(p)) sum_{k, q : clamp(q + off_k) = p} w_k(q) U_{t+1}(q), k over the 3x3 stencil
    with the centre, which folds the replicate padding in (a border pixel also receives the taps
    that clamp onto it); dL/dflow0 = U_0 and dL/dw_k(q) = sum_t sum_c U_{t+1}(q) F_t(clamp(q + off_k)),
    then chained through the normalisation per pixel. Every output element is written by one thread
    in a fixed order: no atomics, and the same inputs give bitwise-identical outputs and gradients.
    First-order only (the backward op is not itself differentiable).

    Memory and compute (S = steps, k = ceil(sqrt(S)), one buffer = B*C*H*W elements): exact
    checkpointing. The forward keeps only ceil(S / k) seeded states F_0, F_k, F_2k, ... for the
    backward (4 buffers for S = 16, instead of the 16 of storing every step; the plain-torch
    reference's autograd graph keeps several per step), besides references to ``affinity``,
    ``seeds`` and ``seed_mask``. The backward walks the segments last to first: it recomputes a
    segment's states from its checkpoint, runs the segment's adjoint steps, then accumulates the
    weight gradient of the whole segment in one pass (one read-modify-write of the (B, 9, H, W)
    weight gradient per segment, not per step); its scratch is one segment's states and gradients
    (2k buffers) and two (B, 9, H, W) weight buffers. Cost: the forward does S steps
    (``STEPS_PER_LAUNCH`` = 2 fuses pairs: 8 launches for S = 16), the backward S - ceil(S / k)
    recomputed steps, S adjoint steps and ceil(S / k) weight-gradient passes, plus one
    normalisation kernel each way and one normalisation-adjoint kernel: about 2S - sqrt(S) step
    evaluations per training step; for S = 16, 9 forward and 38 backward launches (4 of them
    checkpoint copies). The checkpoints are written under ``torch.no_grad()`` too (they are an
    output of the custom op).

    Args:
        flow0: (B, C, H, W) initial field.
        affinity: (B, 8, H, W) raw neighbour affinities, any sign.
        seeds: (B, C, H, W) values imposed where the mask is set.
        seed_mask: (B, 1, H, W) in [0, 1] (binary in CSPN), broadcast over the channels.
        steps: number of propagation steps, an int >= 1.

    Returns:
        (B, C, H, W) propagated field. Differentiable in ``flow0`` and ``affinity`` (``seeds`` and
        ``seed_mask`` get no gradient). All inputs share one float dtype and one device;
        non-contiguous inputs are made contiguous.

    Raises:
        TypeError: a non-tensor or non-float input, mixed dtypes, or ``steps`` not an int.
        ValueError: wrong rank or channel count (affinity 8, seed_mask 1, seeds as flow0), batch /
            height / width or device mismatch against ``flow0``, or ``steps`` < 1.
    """
    flow0 = check_tensor("flow0", flow0)
    affinity = check_tensor("affinity", affinity, channels=8)
    seeds = check_tensor("seeds", seeds, channels=flow0.shape[1])
    seed_mask = check_tensor("seed_mask", seed_mask, channels=1)
    for name, t in (("affinity", affinity), ("seeds", seeds), ("seed_mask", seed_mask)):
        check_like(name, t, "flow0", flow0)
    if isinstance(steps, bool) or not isinstance(steps, numbers.Integral):
        raise TypeError(f"steps must be an int >= 1, got {type(steps).__name__} {steps!r}")
    steps = int(steps)
    if steps < 1:
        raise ValueError(f"steps must be an int >= 1, got {steps}")
    return _cspn(flow0, affinity, seeds.detach(), seed_mask.detach(), steps)[0]
