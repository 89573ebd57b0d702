"""The ``tiled`` kernels of CSPN propagation (:mod:`kernels.cspn`): one launch per checkpoint segment,
each fusing up to ``FUSE`` = 4 steps in shared memory (CUDA; the CPU only with
``wp.config.enable_cpu_blocks``, see below).

* ``cspn_fwd_tiled``  up to 4 steps of one tile (forward; the first launch also seeds ``flow0``).
* ``cspn_bwd_tiled``  one segment of the backward: recomputes the segment's states from its
  checkpoint, runs its adjoint steps, accumulates the weight gradient, and in the last launch
  chains it through the normalisation into the affinity gradient.

Both are built per tile geometry (pixels per thread) by :func:`tiled_kernels`; the per-pixel weight
pieces (``_stencil_weights``, ``_affinity_grad``) are those of :mod:`kernels.cspn_step`, so the two
variants share the per-pixel arithmetic.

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
  thread), fwd + bwd ~0.13 ms. Measured on an H100 (ncu at the default 4 / 2 pixels per thread,
  ``bench/results/profiles/h100_ncu_cspn_{fwd,bwd}_8x192x256.txt.gz``, quoted in BENCHMARKS.md):
  forward 37.7-43.2 us and backward 87.4 and 122.2 us per launch, about 30 % occupancy for both
  and the warps stalled mostly on loads and barriers: the kernels run 4-6x slower than their loads
  predict. 2 pixels per thread (above) doubles the warps: graph-replayed on an H100
  (H100, ``bench/gpu_bench.sh t``) the backward went 0.632 -> 0.499 ms and the
  forward 0.156 -> 0.201 ms (16 steps, 8x192x256), fwd + bwd 0.786 -> 0.695 ms; so the forward runs
  4 and the backward 2 (estimated 0.655 ms, measured 0.653 ms in
  ``bench/results/nvidia-h100-80gb-hbm3_20261212-212139.json``; ``bench/bench_cspn.py --tiles``
  times every pairing in one process).
  ``bench/gpu_bench.sh a`` records ncu's per-instruction stall counters of both kernels.
"""
from __future__ import annotations

import functools
import os

import torch

from ._warp import declare_float_overloads, launch, wp
from .cspn_step import CSPN_EPS, _affinity_grad, _affinity_total, _stencil_weights

# Tile geometry of the tiled kernels. A tile is TILE_H x TILE_COLS = 32 x 40 pixels: its INNER_H x
# INNER_W = 24 x 32 output pixels and a halo of FUSE pixels.
FUSE = 4  # the most steps per tiled launch = the tile halo = the cap of the checkpoint interval
TILE_H = 32
TILE_COLS = 40  # tile width = threads per strip
INNER_H = TILE_H - 2 * FUSE  # output rows per tile
INNER_W = TILE_COLS - 2 * FUSE  # output columns per tile
FWD_SLOTS = 2  # shared-memory slots (one field tile each) of the forward: a ping-pong pair
BWD_SLOTS = 9 + FUSE + 2  # the backward's: 9 weights, FUSE states, 2 adjoints (ping-pong)
# Pixels per thread a tile geometry may have (kernels.cspn's FWD_TILE_ROWS / BWD_TILE_ROWS pick one).
TILE_ROWS_CHOICES = (2, 4)
# CUDA launch bounds (blocks per SM the compiler must fit in registers): the forward's 2 cap it at
# 96 registers with 4 pixels per thread (float32: no spills in the step loop, checked in the sm_90
# SASS) and 48 with 2; the backward uses 168 / 96 at 1. Compile-time constants; the environment
# overrides them (read at import) so that a benchmark can compare settings in separate processes:
# MOVINGINDOOR_CSPN_{FWD,BWD}_BLOCKS.
FWD_BLOCKS_PER_SM = int(os.environ.get("MOVINGINDOOR_CSPN_FWD_BLOCKS", "2"))
BWD_BLOCKS_PER_SM = int(os.environ.get("MOVINGINDOOR_CSPN_BWD_BLOCKS", "1"))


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



def _launch_tiled(kernel, rows: int, shape, inputs, device: torch.device, dtype: torch.dtype) -> None:
    """Launch a tiled kernel built for ``rows`` pixels per thread over the tiles of a (B, C, H, W)
    ``shape`` on torch's current stream (``kernels._warp.launch`` with its block size)."""
    B, _, H, W = shape
    grid = (B, -(-H // INNER_H), -(-W // INNER_W))
    launch(kernel, grid, inputs, device, dtype=dtype, block_dim=tile_block(rows))
