"""CSPN propagation: a 3x3 affinity diffusion of a field with seeds re-imposed at every step.

Two implementations of one op, chosen per call by :func:`use_tiled` (module setting ``VARIANT``);
they share the checkpoint schedule and the per-pixel arithmetic, and agree to rounding (the
forwards bitwise on the CPU backend).

``tiled`` (CUDA; the CPU only with ``wp.config.enable_cpu_blocks``, see below): one launch per
checkpoint segment, each fusing up to ``FUSE`` = 4 steps in shared memory.

* ``cspn_fwd_tiled``  up to 4 steps of one tile (forward; the first launch also seeds ``flow0``).
* ``cspn_bwd_tiled``  one segment of the backward: recomputes the segment's states from its
  checkpoint, runs its adjoint steps, accumulates the weight gradient, and in the last launch
  chains it through the normalisation into the affinity gradient.

``step`` (the CPU default, and CUDA devices with too little shared memory): one thread per (b, y, x)
looping over the channels, so the nine weights of a pixel are read once for all channels.

* ``cspn_prepare``      normalised 3x3 weights ``w`` (B, 9, H, W) from the raw affinity, and the
  seeded initial state ``(1 - m) x + m s`` (or the masked ``(1 - m) x`` upstream gradient).
* ``cspn_step``         one propagation step with the seeds re-imposed on its output.
* ``cspn_step2``        two steps per launch (per-thread recompute of the 3x3 halo), forward only.
* ``cspn_step_bwd``     the adjoint of one step in gather form.
* ``cspn_grad_weights`` the per-pixel gradient of the 3x3 weights, accumulated over one segment.
* ``cspn_weights_bwd``  the per-pixel adjoint of the normalisation (through ``|a|`` and the max).

The weights are a 3x3 stencil, channel ``k`` at offset ``(k // 3 - 1, k % 3 - 1)``, so the centre
weight is channel 4 and the affinity channel ``n`` is stencil channel ``n + n // 4``.

Tiled kernels. A block of ``TILE_BLOCK`` threads owns a ``TILE_H`` x ``TILE_COLS`` = 32 x 40
tile: its ``INNER_H`` x ``INNER_W`` = 24 x 32 output pixels and a halo of ``FUSE`` = 4 pixels. Thread
``lane`` owns the ``TILE_ROWS`` pixels of column ``lane % 40`` in rows ``r * TILE_STRIPS + lane // 40``,
r < TILE_ROWS (described here for TILE_ROWS = 4, 320 threads, rows ``r * 8 + lane // 40``; the
other geometry is 2 pixels, 640 threads: ``FWD_TILE_ROWS`` = 4 and ``BWD_TILE_ROWS`` = 2 by default,
built per geometry by :func:`tiled_kernels`), and keeps their mask and seeds (and in the forward
their weights) in registers; only
the field, which the neighbours read, goes through shared memory (and in the backward the staged
weights, which in registers would spill). A slot (one field tile) is ``TILE_ROWS`` rows of 320
values, one per lane, which with that row interleaving is the tile in row-major order: a slot is
written with one ``tile_assign`` of the threads' values (whose barrier orders the steps) and every
3x3 tap is one shared load at a constant offset. Replicate padding: a tile pixel outside the image
computes its clamped image pixel (the weights, mask, seeds and taps of that pixel), so it holds
exactly the value that replicate padding reads there, and the taps need no clamping. Taps of the
tile's outer ring fall outside the tile (into a padding row or a neighbouring slot); that spoils one
more ring per step, so after n <= 4 steps the 24 x 32 interior is exact. The backward is the same
stencil run backwards: its gather weights ``A_j(p) = sum_k [clamp(p + r_j + off_k) = p] w_k(p + r_j)``
(the weights of the neighbours ``p + r_j`` whose clamped taps land on ``p``, replicate padding folded
in) are built once per launch from the weights staged in shared memory, after which every adjoint
step is ``U_t(p) = (1 - m(p)) sum_j A_j(p) U_{t+1}(p + r_j)`` (U held at 0 outside the image). The
segment's states F_s .. F_{s+L-1} are recomputed in shared memory (one slot each), and each thread
accumulates the nine weight gradients of its 3 output pixels in registers over the channels and
steps of the segment: no atomics anywhere. Shared memory per block: forward 2 slots (12.5 KiB
float32), backward 9 weight + 4 state + 2 adjoint slots (77.5 KiB float32, 155 KiB float64; CUDA
devices with less per block run the ``step`` kernels).

On the CPU, tiles run one thread per block unless ``wp.config.enable_cpu_blocks`` lets Warp run
the 320 lanes of a block as cooperative fibers; the tiled kernels need the real block (each lane
owns its pixels), so without it the CPU uses the ``step`` kernels. The tests turn it on to run the
tiled kernels, barriers included, on the CPU.

Performance notes (the paper's size B = 8, C = 2, 192 x 256, float32, S = 16 steps, one H100):

* Sizes: one state 3.1 MB, affinity 12.6 MB, the 9-channel weights 14.2 MB, seeds 3.1 MB, mask
  1.6 MB. A step is 9 FMAs per pixel and channel, 14 MFLOP: nothing for a GPU. The op is bound by
  launches, memory traffic and, once fused, shared-memory loads.
* ``step``: every step re-reads the 9-channel weights and the state and writes a state (~25 MB
  of L2/HBM traffic per step), and fwd + bwd takes ~47 launches (9 + 38) of 7-15 us host time each.
* Per-thread cone recompute (``cspn_step2`` for k = 2): fusing k steps that way costs
  sum_{i<k} (2i + 1)^2 pixel-steps per output pixel (84 for k = 4), each with the 9 weights of
  its pixel, against (32 * 40) / (24 * 32) * 4 = 6.7 pixel-steps for a shared-memory tile with a
  4-pixel halo. Rejected beyond k = 2.
* Registers (bench/ptxas_report.py, sm_90, float32): with 4 pixels per thread the forward takes 96
  and the backward 168 (1 block of 10 warps per SM, ncu: 16 % of the warps active, stalled at the
  barriers); with 2 pixels per thread (640-thread blocks, ``*_TILE_ROWS = 2``) 48 and 96:
  twice the warps per SM for both kernels, about the same shared memory per block (the two padding
  rows are a block wide: +3 % backward, +20 % forward).
* ``tiled``: a launch reads affinity, mask, seeds and the state of its tile once (13 floats per
  pixel and the 1.67x of the halo: ~34 MB, ~21 MB of it distinct and L2-resident across the
  launches of one call) and writes one state (3.1 MB); the 4 steps run in shared memory. Fwd + bwd
  = 8 launches for S = 16 (4 + 4) instead of ~47; the weights are normalised on the fly from the 8
  raw affinities (no 9-channel weight buffer), the first forward launch seeds ``flow0``, the first
  backward launch masks the upstream gradient and the last one does the normalisation adjoint.
* Inner loops (sm_90 SASS of the float32 kernels, compiled here with Warp's NVRTC): a forward step
  is 36 shared loads, 40 FFMA, 4 shared stores and one barrier per thread (4 pixels); a backward
  adjoint step 63 loads (27 for the weight gradient of 3 pixels, 36 for the adjoint) and 63 FFMA,
  a recompute step 72 loads (taps and staged weights) and 40 FFMA; no local-memory traffic in any
  of these loops (spilled setup values are reloaded once per channel: 27 in the forward, 21 in
  the backward). Forward 96 registers (2 blocks of 10 warps per SM), backward 168 (1 block).
  float64 (gradcheck) spills inside its loops too: correct, not tuned.
* Estimated from the shared-load counts (~1 warp load per clock per SM, 512 blocks at this size):
  forward ~8 us per launch (288 loads per thread), backward ~20-25 us per launch (~1050 loads per
  thread), fwd + bwd ~0.13 ms. Measured on an H100 (ncu, 4 pixels per thread): forward 38-43 us
  and backward 110-155 us per launch, 0.78 ms fwd + bwd graph-replayed (BENCHMARKS.md): the
  kernels run 4-6x slower than their loads predict, at 30 % (forward) and 16 % (backward) of the
  warps active and stalled mostly at the barriers. 2 pixels per thread (above) doubles the warps:
  graph-replayed on an H100 the backward went 0.632 -> 0.499 ms and the forward 0.156 -> 0.201 ms
  (16 steps, 8x192x256), fwd + bwd 0.786 -> 0.695 ms; so the forward runs 4 and the backward 2
  (estimated 0.655 ms; ``bench/bench_cspn.py --tiles`` times every pairing in one process).
  ``bench/gpu_sitting.sh a`` records ncu's per-instruction stall counters of both kernels.
"""
from __future__ import annotations

import functools
import math
import numbers
import os

import torch

from ._warp import warp_op, check_like, check_tensor, declare_float_overloads, launch, to_wp, wp, wp_device

CSPN_EPS = 1e-8  # the floor of the normaliser sum_m |a_m|, as in kernels.reference

# Which kernels run the op: "auto" (``tiled`` where it can run, else ``step``), "tiled" (raise where
# it cannot) or "step". A module setting read at call time, so tests and benchmarks can compare.
VARIANT = "auto"
# Forward steps per launch of the ``step`` variant: 2 (cspn_step2) or 1 (cspn_step).
STEPS_PER_LAUNCH = 2

# Tile geometry of the tiled kernels. A tile is TILE_H x TILE_COLS = 32 x 40 pixels: its INNER_H x
# INNER_W = 24 x 32 output pixels and a halo of FUSE pixels.
FUSE = 4  # the most steps per tiled launch = the tile halo = the cap of the checkpoint interval
TILE_H = 32
TILE_COLS = 40  # tile width = threads per strip
INNER_H = TILE_H - 2 * FUSE  # output rows per tile
INNER_W = TILE_COLS - 2 * FUSE  # output columns per tile
FWD_SLOTS = 2  # shared-memory slots (one field tile each) of the forward: a ping-pong pair
BWD_SLOTS = 9 + FUSE + 2  # the backward's: 9 weights, FUSE states, 2 adjoints (ping-pong)
# Pixels per thread, stacked in one column, of the forward and of the backward kernels: 2 (blocks of
# 640 threads) or 4 (320 threads, twice the registers per thread). Module settings read at call time
# (each geometry is its own pair of Warp modules, built on first use); the backward takes the
# geometry the forward call saw. H100, 8x192x256, 16 steps, graph-replayed
# (results/gpu_sitting_h100_s4/cspn_tiles.log): 2 pixels fwd 0.201 / bwd 0.499 ms, 4 pixels 0.156 /
# 0.632 ms, so the forward runs 4 and the backward 2. (Stepping two channels per pass, one barrier
# per step for both, was measured slower on an H200 and reverted: fwd 0.149 -> 0.190, bwd 0.466 ->
# 0.489 ms; BENCHMARKS.md, results/gpu_sitting_h200_s7/cspn_tiles.log, the code in 5ca9863.)
FWD_TILE_ROWS = 4
BWD_TILE_ROWS = 2
TILE_ROWS_CHOICES = (2, 4)
# CUDA launch bounds (blocks per SM the compiler must fit in registers): the forward's 2 cap it at
# 96 registers with 4 pixels per thread (float32: no spills in the step loop, checked in the sm_90
# SASS) and 48 with 2; the backward uses 168 / 96 at 1. Compile-time constants; the environment
# overrides them (read at import) so that a benchmark can compare settings in separate processes:
# MOVINGINDOOR_CSPN_{FWD,BWD}_BLOCKS.
FWD_BLOCKS_PER_SM = int(os.environ.get("MOVINGINDOOR_CSPN_FWD_BLOCKS", "2"))
BWD_BLOCKS_PER_SM = int(os.environ.get("MOVINGINDOOR_CSPN_BWD_BLOCKS", "1"))

# ----------------------------------------------------------------------------------------------
# per-pixel pieces shared by both variants


@wp.func
def _affinity_total(affinity: wp.array4d(dtype=wp.Float), b: int, y: int, x: int):
    """sum_n |a_n| of pixel (y, x)."""
    total = affinity.dtype(0.0)
    for n in range(8):
        total += wp.abs(affinity[b, n, y, x])
    return total


@wp.func
def _floored(total: wp.Float, eps: wp.Float):
    """max(total, eps) keeping a NaN total NaN, as the reference's ``torch.clamp`` does: ``wp.max``
    would return eps, and a NaN affinity would then spoil one weight instead of all nine."""
    return wp.where(total < eps, eps, total)


@wp.func
def _stencil_weights(affinity: wp.array4d(dtype=wp.Float), b: int, y: int, x: int):
    """The nine normalised weights of pixel (y, x) in stencil order (centre 4), as a vector."""
    w = wp.vector(length=9, dtype=affinity.dtype)
    norm = _floored(_affinity_total(affinity, b, y, x), affinity.dtype(CSPN_EPS))
    wsum = affinity.dtype(0.0)
    for n in range(8):
        wn = affinity[b, n, y, x] / norm
        wsum += wn
        w[n + n // 4] = wn
    w[4] = affinity.dtype(1.0) - wsum
    return w


@wp.func
def _affinity_grad(a: wp.Float, h: wp.Float, hw: wp.Float, total: wp.Float, eps: wp.Float, zero: wp.Float):
    """dL/da_n of w_n = a_n / max(total, eps), w_c = 1 - sum_n w_n, from h_n = g_n - g_c and
    hw = sum_m h_m w_m, g being dL/dw (the centre's share folded into h).

    d total / d a_n = sign(a_n) while the floor is inactive (torch: sign(0) = 0, clamp passes at ==).
    """
    g = h
    if total >= eps:
        if a > zero:
            g = g - hw
        elif a < zero:
            g = g + hw
    return g / _floored(total, eps)


# ----------------------------------------------------------------------------------------------
# step kernels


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
    wv = _stencil_weights(affinity, b, y, px)
    for k in range(9):
        w[b, k, y, px] = wv[k]
    m = seed_mask[b, 0, y, px]
    for c in range(x.shape[1]):
        v = (x.dtype(1.0) - m) * x[b, c, y, px]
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
    total = _affinity_total(affinity, b, y, x)
    # w_c = 1 - sum_n w_n, so the total gradient of w_n is h_n = g_n - g_c.
    gc = grad_w[b, 4, y, x]
    hw = zero
    for n in range(8):
        hw += (grad_w[b, n + n // 4, y, x] - gc) * w[b, n + n // 4, y, x]
    for n in range(8):
        h = grad_w[b, n + n // 4, y, x] - gc
        grad_affinity[b, n, y, x] = _affinity_grad(affinity[b, n, y, x], h, hw, total, w.dtype(CSPN_EPS), zero)


declare_float_overloads(cspn_prepare, cspn_step, cspn_step2, cspn_step_bwd, cspn_grad_weights, cspn_weights_bwd)

# ----------------------------------------------------------------------------------------------
# tiled kernels


@wp.func
def _lands(r: int, d: int, p: int, n: int) -> bool:
    """clamp(q + d, 0, n - 1) == p for the pixel q = p + r, given 0 <= q < n: the tap d of q lands
    on p. Written per case so that it folds to a constant wherever r and d are (unrolled) constants
    and only border pixels are tested."""
    if r != 0:
        return d == -r
    return d == 0 or (d == -1 and p == 0) or (d == 1 and p == n - 1)


@functools.cache
def tiled_kernels(rows: int):
    """The tiled forward and backward kernels for ``rows`` pixels per thread (blocks of
    ``tile_block(rows)`` threads): compile-time constants of their own Warp modules, built once."""
    if rows not in TILE_ROWS_CHOICES:
        raise ValueError(f"tile rows (pixels per thread) must be one of {TILE_ROWS_CHOICES}, got {rows!r}")
    TILE_ROWS = rows
    TILE_STRIPS = TILE_H // rows  # threads per tile column
    TILE_BLOCK = TILE_STRIPS * TILE_COLS
    # A thread's rows r * TILE_STRIPS + strip that are output rows (FUSE <= tile row < TILE_H - FUSE)
    # are consecutive, from its row first(strip) = ceil((FUSE - strip) / TILE_STRIPS) (0 for strips
    # >= FUSE); OUT_ROWS is the most a thread has (3 at 4 pixels per thread), which cspn_bwd_tiled's
    # weight-gradient accumulators hold.
    OUT_ROWS = max(
        sum(FUSE <= r * TILE_STRIPS + strip < TILE_H - FUSE for r in range(TILE_ROWS)) for strip in range(TILE_STRIPS)
    )
    assert TILE_STRIPS >= FUSE, "tile geometry (first(strip) is 0 or 1)"
    options = {"block_dim": TILE_BLOCK}

    @wp.func
    def _buf_row(slot: int, flat: int) -> int:
        """Shared-buffer row of the slot-relative flat index ``flat`` (row-major tile index, allowed up to
        one buffer row outside the slot: the tile's outer ring reads there, into a neighbouring slot or
        a padding row, values that never reach the interior)."""
        return slot + (flat + TILE_BLOCK) // TILE_BLOCK - 1

    @wp.func
    def _buf_col(slot: int, flat: int, row: int) -> int:
        """Shared-buffer column of ``flat`` given its row; row * TILE_BLOCK + column = slot * TILE_BLOCK
        + flat, which the compiler folds, so every tap is one shared load at a constant offset."""
        return flat - (row - slot) * TILE_BLOCK

    @wp.kernel(
        enable_backward=False,
        module="unique",
        module_options=options,
        launch_bounds=(TILE_BLOCK, FWD_BLOCKS_PER_SM),
    )
    def cspn_fwd_tiled(
        f_in: wp.array4d(dtype=wp.Float),
        affinity: wp.array4d(dtype=wp.Float),
        seeds: wp.array4d(dtype=wp.Float),
        seed_mask: wp.array4d(dtype=wp.Float),
        in_b0: int,
        n_steps: int,
        seed_input: int,
        out_b0: int,
        # outputs
        f_seeded: wp.array4d(dtype=wp.Float),
        f_out: wp.array4d(dtype=wp.Float),
    ):
        """``n_steps`` (<= FUSE) steps of one tile, from the seeded state ``f_in[in_b0 + b]`` (or, with
        ``seed_input``, from flow0, seeding it first and writing the seeded F_0 to ``f_seeded[b]``) to
        ``f_out[out_b0 + b]``. The batch offsets let all checkpoints be one array (one conversion).
        Grid (B, tiles_y, tiles_x)."""
        b, by, bx, lane = wp.tid()
        H = f_in.shape[2]
        W = f_in.shape[3]
        one = f_in.dtype(1.0)
        oy = by * INNER_H - FUSE  # image coordinates of tile pixel (0, 0)
        ox = bx * INNER_W - FUSE
        tx = lane % TILE_COLS
        lx = wp.clamp(ox + tx, 0, W - 1)
        out_x = tx >= FUSE and tx < TILE_COLS - FUSE and ox + tx < W
        # Row r of the thread is tile row r * TILE_STRIPS + lane // TILE_COLS, so that a slot's rows
        # (TILE_BLOCK values each, one per lane) are the tile in row-major order. A pixel outside the
        # image computes its clamped image pixel (weights, mask, seeds and taps of that pixel): it
        # then holds that pixel's value, which is what replicate padding reads there.
        base = wp.vector(length=TILE_ROWS, dtype=int)  # flat tile index of the clamped pixel
        w = wp.matrix(shape=(9, TILE_ROWS), dtype=f_in.dtype)
        m = wp.vector(length=TILE_ROWS, dtype=f_in.dtype)
        for r in range(TILE_ROWS):
            ly = wp.clamp(oy + r * TILE_STRIPS + lane // TILE_COLS, 0, H - 1)
            base[r] = (ly - oy) * TILE_COLS + lx - ox
            wr = _stencil_weights(affinity, b, ly, lx)
            for k in range(9):
                w[k, r] = wr[k]
            m[r] = seed_mask[b, 0, ly, lx]
        buf = wp.tile_zeros(
            shape=(wp.static(FWD_SLOTS * TILE_ROWS + 2), TILE_BLOCK), dtype=f_in.dtype, storage="shared"
        )
        for c in range(f_in.shape[1]):
            s = wp.vector(length=TILE_ROWS, dtype=f_in.dtype)
            v = wp.vector(length=TILE_ROWS, dtype=f_in.dtype)
            for r in range(TILE_ROWS):
                ly = wp.clamp(oy + r * TILE_STRIPS + lane // TILE_COLS, 0, H - 1)
                s[r] = seeds[b, c, ly, lx]
                v[r] = f_in[in_b0 + b, c, ly, lx]
                if seed_input != 0:
                    v[r] = (one - m[r]) * v[r]
                    v[r] = v[r] + m[r] * s[r]
                    ty = r * TILE_STRIPS + lane // TILE_COLS
                    if out_x and ty >= FUSE and ty < TILE_H - FUSE and oy + ty < H:
                        f_seeded[b, c, oy + ty, ox + tx] = v[r]
            wp.tile_assign(buf, wp.tile(v), offset=(1, 0))  # slot 0 (row 0 pads the slots' top)
            for i in range(n_steps):
                src = 1 + (i % 2) * TILE_ROWS  # slot i % 2 holds the state, the step writes the other
                for r in range(TILE_ROWS):
                    acc = f_in.dtype(0.0)
                    for k in range(9):
                        f = base[r] + (k // 3 - 1) * TILE_COLS + k % 3 - 1
                        row = _buf_row(src, f)
                        acc += w[k, r] * wp.tile_extract(buf, row, _buf_col(src, f, row))
                    v[r] = (one - m[r]) * acc + m[r] * s[r]
                wp.tile_assign(buf, wp.tile(v), offset=(2 + TILE_ROWS - src, 0))
            for r in range(TILE_ROWS):
                ty = r * TILE_STRIPS + lane // TILE_COLS
                if out_x and ty >= FUSE and ty < TILE_H - FUSE and oy + ty < H:
                    f_out[out_b0 + b, c, oy + ty, ox + tx] = v[r]

    @wp.kernel(
        enable_backward=False,
        module="unique",
        module_options=options,
        launch_bounds=(TILE_BLOCK, BWD_BLOCKS_PER_SM),
    )
    def cspn_bwd_tiled(
        f_start: wp.array4d(dtype=wp.Float),
        f_b0: int,
        u_top: wp.array4d(dtype=wp.Float),
        u_top_b0: int,
        affinity: wp.array4d(dtype=wp.Float),
        seeds: wp.array4d(dtype=wp.Float),
        seed_mask: wp.array4d(dtype=wp.Float),
        n_steps: int,
        top_is_grad: int,
        accumulate: int,
        finish: int,
        u_out_b0: int,
        # outputs
        u_out: wp.array4d(dtype=wp.Float),
        grad_w: wp.array4d(dtype=wp.Float),
        grad_affinity: wp.array4d(dtype=wp.Float),
    ):
        """The backward of one segment F_s -> F_{s+L} (L = ``n_steps`` <= FUSE) of one tile.

        In: the checkpoint F_s (``f_start[f_b0 + b]``) and U_{s+L} (``u_top[u_top_b0 + b]``; with
        ``top_is_grad`` the upstream gradient dL/dF_S, masked here into U_S = (1 - m) dL/dF_S). Out:
        U_s (``u_out[u_out_b0 + b]``) and the weight
        gradient of the segment, added to ``grad_w`` (read with ``accumulate``: the later segments' sum,
        each pixel read and written by its own thread), or with ``finish`` chained through the
        normalisation into ``grad_affinity`` instead. Same tile layout as ``cspn_fwd_tiled``; the
        adjoints of pixels outside the image are held at 0 (their gather weights are 0 anyway).
        """
        b, by, bx, lane = wp.tid()
        H = f_start.shape[2]
        W = f_start.shape[3]
        zero = f_start.dtype(0.0)
        one = f_start.dtype(1.0)
        oy = by * INNER_H - FUSE
        ox = bx * INNER_W - FUSE
        tx = lane % TILE_COLS
        gx = ox + tx
        lx = wp.clamp(gx, 0, W - 1)
        out_x = tx >= FUSE and tx < TILE_COLS - FUSE and gx < W
        # Buffer rows: a padding row, 9 weight slots (read-only once staged; in registers they would
        # spill), FUSE state slots, the adjoints' ping-pong pair, a padding row.
        buf = wp.tile_zeros(
            shape=(wp.static(BWD_SLOTS * TILE_ROWS + 2), TILE_BLOCK), dtype=f_start.dtype, storage="shared"
        )
        f0 = 1 + 9 * TILE_ROWS  # the first state slot
        u0 = f0 + FUSE * TILE_ROWS  # the first adjoint slot
        base = wp.vector(length=TILE_ROWS, dtype=int)
        inside = wp.vector(length=TILE_ROWS, dtype=f_start.dtype)  # 1 for pixels in the image, else 0
        w = wp.matrix(shape=(9, TILE_ROWS), dtype=f_start.dtype)
        m = wp.vector(length=TILE_ROWS, dtype=f_start.dtype)
        for r in range(TILE_ROWS):
            gy = oy + r * TILE_STRIPS + lane // TILE_COLS
            ly = wp.clamp(gy, 0, H - 1)
            base[r] = (ly - oy) * TILE_COLS + lx - ox
            if gy == ly and gx == lx:
                inside[r] = one
            wr = _stencil_weights(affinity, b, ly, lx)
            for k in range(9):
                w[k, r] = wr[k]
            m[r] = seed_mask[b, 0, ly, lx]
        for k in range(9):
            wp.tile_assign(buf, wp.tile(w[k]), offset=(1 + k * TILE_ROWS, 0))
        # The gather weights A_j(p), j over the neighbours q = p + r_j, from the staged weights of q.
        wt = wp.matrix(shape=(9, TILE_ROWS), dtype=f_start.dtype)
        for r in range(TILE_ROWS):
            gy = oy + r * TILE_STRIPS + lane // TILE_COLS
            for j in range(9):
                ry = j // 3 - 1
                rx = j % 3 - 1
                acc = zero
                if gy + ry >= 0 and gy + ry < H and gx + rx >= 0 and gx + rx < W:
                    f = base[r] + ry * TILE_COLS + rx
                    for k in range(9):
                        if _lands(ry, k // 3 - 1, gy, H) and _lands(rx, k % 3 - 1, gx, W):
                            row = _buf_row(1 + k * TILE_ROWS, f)
                            acc += wp.tile_extract(buf, row, _buf_col(1 + k * TILE_ROWS, f, row))
                wt[j, r] = acc
        # The thread's output rows (only they need a weight gradient): its rows first + o, o < OUT_ROWS,
        # where tile row (first + o) * TILE_STRIPS + strip lies in the output range (out_row[o]); rows
        # past that are clamped into range for indexing, and their sums never written. (first is 0 or
        # 1, so the register rows are picked with constant indices: a runtime index would put them in
        # local memory.)
        strip = lane // TILE_COLS
        first = wp.where(strip < FUSE, (FUSE - strip + TILE_STRIPS - 1) // TILE_STRIPS, 0)
        orow = wp.vector(length=OUT_ROWS, dtype=int)
        out_row = wp.vector(length=OUT_ROWS, dtype=int)
        obase = wp.vector(length=OUT_ROWS, dtype=int)
        for o in range(OUT_ROWS):
            orow[o] = wp.min(first + o, TILE_ROWS - 1)
            ty = (first + o) * TILE_STRIPS + strip
            out_row[o] = wp.where(first + o < TILE_ROWS and ty >= FUSE and ty < TILE_H - FUSE, 1, 0)
            obase[o] = base[orow[o]]
        g = wp.matrix(shape=(9, OUT_ROWS), dtype=f_start.dtype)
        for c in range(f_start.shape[1]):
            s = wp.vector(length=TILE_ROWS, dtype=f_start.dtype)
            v = wp.vector(length=TILE_ROWS, dtype=f_start.dtype)
            uv = wp.vector(length=TILE_ROWS, dtype=f_start.dtype)
            for r in range(TILE_ROWS):
                ly = wp.clamp(oy + r * TILE_STRIPS + lane // TILE_COLS, 0, H - 1)
                s[r] = seeds[b, c, ly, lx]
                v[r] = f_start[f_b0 + b, c, ly, lx]
                uv[r] = inside[r] * u_top[u_top_b0 + b, c, ly, lx]
                if top_is_grad != 0:
                    uv[r] = (one - m[r]) * uv[r]
            # State slot j holds F_{s+j}, j < n_steps, recomputed as in cspn_fwd_tiled.
            wp.tile_assign(buf, wp.tile(v), offset=(f0, 0))
            for j in range(1, n_steps):
                src = f0 + (j - 1) * TILE_ROWS
                for r in range(TILE_ROWS):
                    acc = zero
                    for k in range(9):
                        f = base[r] + (k // 3 - 1) * TILE_COLS + k % 3 - 1
                        row = _buf_row(src, f)
                        wk = wp.tile_extract(buf, 1 + k * TILE_ROWS + r, lane)  # staged weight k of the pixel
                        acc += wk * wp.tile_extract(buf, row, _buf_col(src, f, row))
                    v[r] = (one - m[r]) * acc + m[r] * s[r]
                wp.tile_assign(buf, wp.tile(v), offset=(src + TILE_ROWS, 0))
            wp.tile_assign(buf, wp.tile(uv), offset=(u0, 0))
            for i in range(n_steps):
                # Step t = s + n_steps - 1 - i: uv and slot us hold U_{t+1}, slot fs holds F_t.
                fs = f0 + (n_steps - 1 - i) * TILE_ROWS
                us = u0 + (i % 2) * TILE_ROWS
                for o in range(OUT_ROWS):
                    uo = wp.where(first != 0, uv[wp.min(o + 1, TILE_ROWS - 1)], uv[o])  # uv[orow[o]], registers
                    for k in range(9):
                        f = obase[o] + (k // 3 - 1) * TILE_COLS + k % 3 - 1
                        row = _buf_row(fs, f)
                        g[k, o] = g[k, o] + uo * wp.tile_extract(buf, row, _buf_col(fs, f, row))
                for r in range(TILE_ROWS):
                    acc = zero
                    for j in range(9):
                        f = base[r] + (j // 3 - 1) * TILE_COLS + j % 3 - 1
                        row = _buf_row(us, f)
                        acc += wt[j, r] * wp.tile_extract(buf, row, _buf_col(us, f, row))
                    uv[r] = inside[r] * ((one - m[r]) * acc)
                wp.tile_assign(buf, wp.tile(uv), offset=(2 * u0 + TILE_ROWS - us, 0))
            for r in range(TILE_ROWS):
                ty = r * TILE_STRIPS + lane // TILE_COLS
                if out_x and ty >= FUSE and ty < TILE_H - FUSE and oy + ty < H:
                    u_out[u_out_b0 + b, c, oy + ty, gx] = uv[r]
        for o in range(OUT_ROWS):
            r = orow[o]
            gy = oy + r * TILE_STRIPS + strip
            if out_x and out_row[o] != 0 and gy < H:
                gk = wp.vector(length=9, dtype=f_start.dtype)
                for k in range(9):
                    gk[k] = g[k, o]
                    if accumulate != 0:
                        gk[k] = grad_w[b, k, gy, gx] + gk[k]
                    if finish == 0:
                        grad_w[b, k, gy, gx] = gk[k]
                if finish != 0:
                    total = _affinity_total(affinity, b, gy, gx)
                    hw = zero
                    for n in range(8):
                        wn = wp.tile_extract(buf, 1 + (n + n // 4) * TILE_ROWS + r, lane)  # staged weight
                        hw += (gk[n + n // 4] - gk[4]) * wn
                    for n in range(8):
                        h = gk[n + n // 4] - gk[4]
                        grad_affinity[b, n, gy, gx] = _affinity_grad(
                            affinity[b, n, gy, gx], h, hw, total, f_start.dtype(CSPN_EPS), zero
                        )

    declare_float_overloads(cspn_fwd_tiled, cspn_bwd_tiled)
    return cspn_fwd_tiled, cspn_bwd_tiled


def tile_block(rows: int) -> int:
    """Threads per block of the tiled kernels with ``rows`` pixels per thread."""
    return TILE_H // rows * TILE_COLS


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


def _launch_tiled(kernel, rows: int, shape, inputs, device: torch.device, dtype: torch.dtype) -> None:
    """Launch a tiled kernel built for ``rows`` pixels per thread over the tiles of a (B, C, H, W)
    ``shape`` on torch's current stream (``kernels._warp.launch`` with its block size)."""
    B, _, H, W = shape
    grid = (B, -(-H // INNER_H), -(-W // INNER_W))
    launch(kernel, grid, inputs, device, dtype=dtype, block_dim=tile_block(rows))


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
