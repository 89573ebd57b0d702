"""CSPN propagation: a 3x3 affinity diffusion of a field with seeds re-imposed at every step.

This module holds the op: its settings, the choice of kernels, the checkpoint schedule, the torch
custom ops (forward, backward, autograd) and the public :func:`cspn_propagate`. The kernels live in
two modules below it, and every name of theirs is re-exported here:

* :mod:`kernels.cspn_tiled`: ``tiled`` (CUDA; the CPU only with ``wp.config.enable_cpu_blocks``):
  one launch per checkpoint segment, each fusing up to ``FUSE`` = 4 steps in shared memory
  (``cspn_fwd_tiled``, ``cspn_bwd_tiled``, built per tile geometry by :func:`tiled_kernels`); its
  docstring has the tile layout and the performance notes.
* :mod:`kernels.cspn_step`: ``step`` (the CPU default, and CUDA devices with too little shared
  memory): one thread per (b, y, x) looping over the channels, one or two steps per launch
  (``cspn_prepare``, ``cspn_step``, ``cspn_step2``, ``cspn_step_bwd``, ``cspn_grad_weights``,
  ``cspn_weights_bwd``), and the per-pixel weight pieces both variants share.

The two implementations are chosen per call by :func:`use_tiled` (module setting ``VARIANT``); they
share the checkpoint schedule and the per-pixel arithmetic, and agree to rounding (the forwards
bitwise on the CPU backend).

The weights are a 3x3 stencil, channel ``k`` at offset ``(k // 3 - 1, k % 3 - 1)``, so the centre
weight is channel 4 and the affinity channel ``n`` is stencil channel ``n + n // 4``.
"""
from __future__ import annotations

import math
import numbers

import torch

from ._warp import warp_op, check_like, check_tensor, launch, to_wp, wp, wp_device
# The kernels and their constants, re-exported by name: this module was their home, and tests and
# benchmarks reach them here.
from .cspn_step import (
    CSPN_EPS,
    _affinity_grad,
    _affinity_total,
    _floored,
    _stencil_weights,
    clamp_source,
    cspn_grad_weights,
    cspn_prepare,
    cspn_step,
    cspn_step2,
    cspn_step_bwd,
    cspn_weights_bwd,
    propagate_at,
)
from .cspn_tiled import (
    BWD_BLOCKS_PER_SM,
    BWD_SLOTS,
    FUSE,
    FWD_BLOCKS_PER_SM,
    FWD_SLOTS,
    INNER_H,
    INNER_W,
    TILE_COLS,
    TILE_H,
    TILE_ROWS_CHOICES,
    _launch_tiled,
    _lands,
    tile_block,
    tiled_kernels,
)

# Which kernels run the op: "auto" (``tiled`` where it can run, else ``step``), "tiled" (raise where
# it cannot) or "step". A module setting read at call time, so tests and benchmarks can compare.
VARIANT = "auto"
# Forward steps per launch of the ``step`` variant: 2 (cspn_step2) or 1 (cspn_step).
STEPS_PER_LAUNCH = 2

# Pixels per thread, stacked in one column, of the forward and of the backward kernels: 2 (blocks of
# 640 threads) or 4 (320 threads, twice the registers per thread). Module settings read at call time
# (each geometry is its own pair of Warp modules, built on first use); the backward takes the
# geometry the forward call saw. H100, 8x192x256, 16 steps, graph-replayed
# (H100, `bench/gpu_bench.sh t`): 2 pixels fwd 0.201 / bwd 0.499 ms, 4 pixels 0.156 /
# 0.632 ms, so the forward runs 4 and the backward 2. (Stepping two channels per pass, one barrier
# per step for both, was measured slower on an H200 and reverted: fwd 0.149 -> 0.190, bwd 0.466 ->
# 0.489 ms, fwd + bwd 0.611 -> 0.675 ms; bench/results/profiles/h200_cspn_tiles_8x192x256.log, the
# log BENCHMARKS.md quotes; the code in 5ca9863.)
FWD_TILE_ROWS = 4
BWD_TILE_ROWS = 2


def tile_rows() -> tuple[int, int]:
    """The pixels per thread of the tiled forward and backward (``FWD_TILE_ROWS``, ``BWD_TILE_ROWS``).

    Raises:
        ValueError: a setting is not one of ``TILE_ROWS_CHOICES``.
    """
    for name in ("FWD_TILE_ROWS", "BWD_TILE_ROWS"):
        v = globals()[name]
        if isinstance(v, bool) or not isinstance(v, int) or v not in TILE_ROWS_CHOICES:
            raise ValueError(f"kernels.cspn.{name} must be one of {TILE_ROWS_CHOICES}, got {v!r}")
    return FWD_TILE_ROWS, BWD_TILE_ROWS


def tiled_smem_bytes(dtype: torch.dtype, rows: int | None = None) -> int:
    """Shared memory of the tiled backward block (the larger of the two kernels) for ``dtype`` with
    ``rows`` pixels per thread (default ``BWD_TILE_ROWS``)."""
    rows = tile_rows()[1] if rows is None else rows
    return (BWD_SLOTS * rows + 2) * tile_block(rows) * torch.tensor([], dtype=dtype).element_size()


def _tiled_runs(t: torch.Tensor, rows: int | None = None) -> tuple[bool, str]:
    """Whether the tiled kernels (the backward with ``rows`` pixels per thread, default
    ``BWD_TILE_ROWS``) can run on ``t``'s device and dtype, and if not why."""
    if t.device.type == "cuda":
        have = wp.get_device(wp_device(t)).max_shared_memory_per_block
        need = tiled_smem_bytes(t.dtype, rows)
        return have >= need, f"their blocks need {need} bytes of shared memory, {t.device} has {have}"
    # Without cooperative CPU blocks Warp would run them with one thread per block: wrong results.
    return bool(wp.config.enable_cpu_blocks), "on the CPU they need wp.config.enable_cpu_blocks = True"


def use_tiled(t: torch.Tensor) -> bool:
    """Whether the op on ``t``'s device and dtype runs the tiled kernels (see ``VARIANT``).

    Raises:
        ValueError: ``VARIANT`` is not "auto", "tiled" or "step", or a tile-rows setting is invalid.
        RuntimeError: ``VARIANT`` is "tiled" where the tiled kernels cannot run.
    """
    if VARIANT not in ("auto", "tiled", "step"):
        raise ValueError(f"kernels.cspn.VARIANT must be 'auto', 'tiled' or 'step', got {VARIANT!r}")
    if VARIANT == "step":
        return False
    tile_rows()
    ok, why = _tiled_runs(t)
    if VARIANT == "tiled" and not ok:
        raise RuntimeError(f"kernels.cspn.VARIANT = 'tiled' cannot run on {t.device} ({t.dtype}): {why}")
    return ok


# ----------------------------------------------------------------------------------------------
# checkpoint schedule (shared by both variants)


def checkpoint_interval(steps: int) -> int:
    """Checkpoint spacing k = min(ceil(sqrt(steps)), FUSE): ceil(sqrt) minimises the buffers
    ceil(steps / k) + k - 1 of the step variant; FUSE lets a tiled launch do a whole segment."""
    return max(1, min(math.ceil(math.sqrt(steps)), FUSE))


def _n_checkpoints(steps: int) -> int:
    return -(-steps // checkpoint_interval(steps))


def _segments(steps: int) -> list[tuple[int, int]]:
    """(first step, length) of each checkpoint segment."""
    k = checkpoint_interval(steps)
    return [(s, min(k, steps - s)) for s in range(0, steps, k)]


# ----------------------------------------------------------------------------------------------
# torch ops


def _forward_tiled(flow0, affinity, seeds, seed_mask, steps, out, ckpt) -> None:
    # Each tensor is converted once per call (a conversion costs about as much host time as a
    # launch); the checkpoints travel as one (n * B, C, H, W) array with batch offsets.
    B = flow0.shape[0]
    rows = tile_rows()[0]
    kernel = tiled_kernels(rows)[0]
    shared = [to_wp(t) for t in (affinity, seeds, seed_mask)]
    states = to_wp(ckpt.view(-1, *flow0.shape[1:]))
    segments = _segments(steps)
    for j, (_, n) in enumerate(segments):
        src, src_b0 = (to_wp(flow0), 0) if j == 0 else (states, j * B)
        dst, dst_b0 = (to_wp(out), 0) if j == len(segments) - 1 else (states, (j + 1) * B)
        inputs = [src, *shared, src_b0, n, int(j == 0), dst_b0, states, dst]
        _launch_tiled(kernel, rows, flow0.shape, inputs, flow0.device, flow0.dtype)


def _forward_steps(flow0, affinity, seeds, seed_mask, steps, out, ckpt) -> None:
    B, C, H, W = flow0.shape
    dev = flow0.device
    k = checkpoint_interval(steps)
    w = flow0.new_empty((B, 9, H, W))
    launch(cspn_prepare, (B, H, W), [affinity, flow0, seeds, seed_mask, 1, w, ckpt[0]], dev)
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


@warp_op("cspn_propagate")
def _cspn(
    flow0: torch.Tensor, affinity: torch.Tensor, seeds: torch.Tensor, seed_mask: torch.Tensor, steps: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Returns the output F_S and the checkpoints (ceil(S / k), B, C, H, W) = F_0, F_k, F_2k, ..."""
    B, C, H, W = flow0.shape
    ckpt = flow0.new_empty((_n_checkpoints(steps), B, C, H, W))
    out = torch.empty_like(flow0)
    forward = _forward_tiled if use_tiled(flow0) else _forward_steps
    forward(flow0, affinity, seeds, seed_mask, steps, out, ckpt)
    return out, ckpt


@_cspn.register_fake
def _(flow0, affinity, seeds, seed_mask, steps):
    B, C, H, W = flow0.shape
    return flow0.new_empty(flow0.shape), flow0.new_empty((_n_checkpoints(steps), B, C, H, W))


def _backward_tiled(grad_out, affinity, seeds, seed_mask, ckpt, steps, rows, grad_flow0, grad_affinity) -> None:
    B, C, H, W = grad_out.shape
    kernel = tiled_kernels(rows)[1]
    segments = _segments(steps)
    n_seg = len(segments)
    # grad_w carries the weight gradient of the later segments to the earlier ones; with one
    # segment the (only) launch finishes straight into grad_affinity and never touches it.
    grad_w = grad_out.new_empty((B, 9, H, W) if n_seg > 1 else (1, 9, 1, 1))
    # The adjoints between segments ping-pong between the two halves of one (2B, C, H, W) buffer.
    # (to_wp's descriptors do not own memory: u_pair_t keeps the buffer alive through the launches)
    u_pair_t = grad_out.new_empty((2 * B if n_seg > 2 else B, C, H, W)) if n_seg > 1 else None
    u_pair = to_wp(u_pair_t) if n_seg > 1 else None
    states = to_wp(ckpt.view(-1, C, H, W))
    shared = [to_wp(t) for t in (affinity, seeds, seed_mask)]
    outputs = [to_wp(grad_w), to_wp(grad_affinity)]
    u_top, u_top_b0 = to_wp(grad_out), 0
    for i, j in enumerate(reversed(range(n_seg))):
        u_out, u_out_b0 = (to_wp(grad_flow0), 0) if j == 0 else (u_pair, (i % 2) * B)
        flags = [int(i == 0), int(i > 0), int(j == 0)]  # top_is_grad, accumulate, finish
        inputs = [states, j * B, u_top, u_top_b0, *shared, segments[j][1], *flags, u_out_b0, u_out, *outputs]
        _launch_tiled(kernel, rows, grad_out.shape, inputs, grad_out.device, grad_out.dtype)
        u_top, u_top_b0 = u_out, u_out_b0


def _backward_steps(grad_out, affinity, seeds, seed_mask, ckpt, steps, grad_flow0, grad_affinity) -> None:
    B, C, H, W = grad_out.shape
    dev = grad_out.device
    k = checkpoint_interval(steps)
    n_seg = ckpt.shape[0]
    # One segment's states F_s .. F_{s+L-1} and gradients U_{s+1} .. U_{s+L} (slot i = step s + i).
    f_seg = grad_out.new_empty((k, B, C, H, W))
    u_seg = grad_out.new_empty((k, B, C, H, W))
    w = grad_out.new_empty((B, 9, H, W))
    grad_w = grad_out.new_empty((B, 9, H, W))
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
    launch(cspn_weights_bwd, (B, H, W), [affinity, w, grad_w, grad_affinity], dev)


@warp_op("cspn_propagate_bwd")
def _cspn_backward(
    grad_out: torch.Tensor,
    affinity: torch.Tensor,
    seeds: torch.Tensor,
    seed_mask: torch.Tensor,
    ckpt: torch.Tensor,
    steps: int,
    tile_rows: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The gradients of flow0 and affinity; ``tile_rows``: the tiled backward's pixels per thread
    when the forward ran the tiled variant (``BWD_TILE_ROWS`` at the forward call), 0 when it ran
    the step kernels (either backward works from either forward's checkpoints, but the one of the
    forward's variant is the one benchmarked)."""
    grad_flow0 = torch.empty_like(grad_out)
    grad_affinity = torch.empty_like(affinity)
    if tile_rows:
        ok, why = _tiled_runs(grad_out, tile_rows)
        if not ok:
            raise RuntimeError(f"the CSPN forward ran the tiled kernels, but its backward cannot: {why}")
        _backward_tiled(grad_out, affinity, seeds, seed_mask, ckpt, steps, tile_rows, grad_flow0, grad_affinity)
    else:
        _backward_steps(grad_out, affinity, seeds, seed_mask, ckpt, steps, grad_flow0, grad_affinity)
    return grad_flow0, grad_affinity


@_cspn_backward.register_fake
def _(grad_out, affinity, seeds, seed_mask, ckpt, steps, tile_rows):
    return torch.empty_like(grad_out), torch.empty_like(affinity)


def _cspn_setup(ctx, inputs, output):
    flow0, affinity, seeds, seed_mask, steps = inputs
    _, ckpt = output
    ctx.mark_non_differentiable(ckpt)
    ctx.save_for_backward(affinity, seeds, seed_mask, ckpt)
    ctx.steps = steps
    # the forward's choice (module settings may change before the backward)
    ctx.tile_rows = tile_rows()[1] if use_tiled(flow0) else 0


def _cspn_grad(ctx, grad_out, _grad_ckpt):
    affinity, seeds, seed_mask, ckpt = ctx.saved_tensors
    grad_flow0, grad_affinity = _cspn_backward(
        grad_out.contiguous(), affinity, seeds, seed_mask, ckpt, ctx.steps, ctx.tile_rows
    )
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
    in a fixed order: no atomics, and the same inputs give bitwise-identical outputs and gradients
    (on one device and variant; the two variants sum in different orders and agree to rounding).
    First-order only (the backward op is not itself differentiable).

    Memory and compute (S = steps, k = min(ceil(sqrt(S)), 4), one buffer = B*C*H*W elements): exact
    checkpointing. The forward keeps only ceil(S / k) seeded states F_0, F_k, F_2k, ... for the
    backward (4 buffers for S = 16, instead of the 16 of storing every step; the plain-torch
    reference's autograd graph keeps several per step), besides references to ``affinity``,
    ``seeds`` and ``seed_mask``. The backward walks the segments last to first, recomputing each
    segment's states from its checkpoint before running its adjoint steps and accumulating its
    weight gradient. On CUDA (the ``tiled`` kernels, see the module docstring) one launch does a
    whole segment in shared memory: S / k launches forward and S / k backward (4 + 4 for S = 16),
    with a backward scratch of 2 buffers and one (B, 9, H, W) weight gradient. The ``step`` kernels
    (the CPU) do one or two steps per launch, ~2S - S / k step evaluations per training step (9
    forward and 38 backward launches for S = 16) with a scratch of 2k buffers and two (B, 9, H, W)
    weight buffers. The checkpoints are written under ``torch.no_grad()`` too (they are an output
    of the custom op).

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
