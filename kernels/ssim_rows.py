"""The ``rows`` kernels of :mod:`kernels.photometric`: one thread per column of ``ROWS`` = 8 output rows.

The thread slides the 3x3 window down the column with the last rows' pixels in registers: the
forward loads 3 (ROWS + 2) / ROWS = 3.75 pixels of each image per output instead of 9, the backward
5 (ROWS + 4) / ROWS = 7.5 (plus the upstream gradients) instead of the statistics buffer's 36 and
the images' 9. The per-window arithmetic is that of :mod:`kernels.ssim_pixel`.

* ``ssim_fwd_rows`` / ``photometric_fwd_rows``  the forward (photometric: all channels, one output).
* ``ssim_bwd_rows``  the whole backward in one kernel: each thread recomputes the statistics of the
  3 x (ROWS + 2) windows its outputs read (3 columns), their loss derivatives with respect to the
  window statistics, and sums what flows into each of its pixels: no intermediate buffer.
"""
from __future__ import annotations

from typing import Any

from ._warp import declare_float_overloads, wp
from .ssim_pixel import _clamp01, _dissimilarity, _pixel_grads, _reads, _reflect, _stat_grads

ROWS = 8  # output rows per thread of the ``rows`` kernels (a compile-time constant of the module)


@wp.func
def _window_regs(xs: Any, ys: Any, t: int, j: int, zero: Any):
    """mu_x, mu_y, E[x^2], E[y^2], E[xy] of the window whose rows are the register rows (t - 2, t - 1,
    t) mod 3 and whose columns are register columns j .. j + 2, summed in _window_stats's order.
    (Called with constant t and j from unrolled loops, so every index folds to a register.)"""
    sx = zero
    sy = zero
    sxx = zero
    syy = zero
    sxy = zero
    for dy in range(3):
        r = (t - 2 + dy) % 3
        for dx in range(3):
            a = xs[r, j + dx]
            b = ys[r, j + dx]
            sx += a
            sy += b
            sxx += a * a
            syy += b * b
            sxy += a * b
    nine = type(sx)(9.0)
    return sx / nine, sy / nine, sxx / nine, syy / nine, sxy / nine


@wp.kernel(enable_backward=False)
def ssim_fwd_rows(
    x: wp.array4d(dtype=wp.Float),
    y: wp.array4d(dtype=wp.Float),
    c1: wp.Float,
    c2: wp.Float,
    # outputs
    out: wp.array4d(dtype=wp.Float),
):
    """Rows by * ROWS .. + ROWS - 1 of column px: the window slides down, the pixels of its last three
    (reflected) rows in registers. Grid (B, C, ceil(H / ROWS), W)."""
    b, c, by, px = wp.tid()
    H = x.shape[2]
    W = x.shape[3]
    y0 = by * ROWS
    xs = wp.matrix(shape=(3, 3), dtype=x.dtype)
    ys = wp.matrix(shape=(3, 3), dtype=x.dtype)
    for t in range(wp.static(ROWS + 2)):  # input row y0 - 1 + t
        r = _reflect(wp.clamp(y0 - 1 + t, -1, H), H)  # rows past the image feed no output
        for d in range(3):
            q = _reflect(px - 1 + d, W)
            xs[t % 3, d] = x[b, c, r, q]
            ys[t % 3, d] = y[b, c, r, q]
        if t >= 2 and y0 + t - 2 < H:
            mx, my, exx, eyy, exy = _window_regs(xs, ys, t, 0, x.dtype(0.0))
            out[b, c, y0 + t - 2, px] = _clamp01(_dissimilarity(mx, my, exx, eyy, exy, c1, c2))


@wp.kernel(enable_backward=False)
def photometric_fwd_rows(
    target: wp.array4d(dtype=wp.Float),
    warped: wp.array4d(dtype=wp.Float),
    c1: wp.Float,
    c2: wp.Float,
    alpha: wp.Float,
    one_minus_alpha: wp.Float,
    # outputs
    out: wp.array4d(dtype=wp.Float),
):
    """``photometric_fwd`` for ROWS rows of one column, channel by channel. Grid (B, ceil(H / ROWS), W)."""
    b, by, px = wp.tid()
    C = target.shape[1]
    H = target.shape[2]
    W = target.shape[3]
    y0 = by * ROWS
    s = wp.vector(length=ROWS, dtype=target.dtype)
    l1 = wp.vector(length=ROWS, dtype=target.dtype)
    xs = wp.matrix(shape=(3, 3), dtype=target.dtype)
    ys = wp.matrix(shape=(3, 3), dtype=target.dtype)
    for c in range(C):
        for t in range(wp.static(ROWS + 2)):
            r = _reflect(wp.clamp(y0 - 1 + t, -1, H), H)
            for d in range(3):
                q = _reflect(px - 1 + d, W)
                xs[t % 3, d] = target[b, c, r, q]
                ys[t % 3, d] = warped[b, c, r, q]
            if t >= 2:
                mx, my, exx, eyy, exy = _window_regs(xs, ys, t, 0, target.dtype(0.0))
                s[t - 2] += _clamp01(_dissimilarity(mx, my, exx, eyy, exy, c1, c2))
                l1[t - 2] += wp.abs(xs[(t - 1) % 3, 1] - ys[(t - 1) % 3, 1])
    n = target.dtype(C)
    for o in range(ROWS):
        if y0 + o < H:
            out[b, 0, y0 + o, px] = alpha * (s[o] / n) + one_minus_alpha * (l1[o] / n)


@wp.kernel(enable_backward=False)
def ssim_bwd_rows(
    grad: wp.array4d(dtype=wp.Float),
    x: wp.array4d(dtype=wp.Float),
    y: wp.array4d(dtype=wp.Float),
    c1: wp.Float,
    c2: wp.Float,
    scale: wp.Float,
    l1_scale: wp.Float,
    # outputs
    grad_x: wp.array4d(dtype=wp.Float),
    grad_y: wp.array4d(dtype=wp.Float),
):
    """dL/dx, dL/dy of rows by * ROWS .. + ROWS - 1 of column qx in one pass (what ``ssim_bwd_stats``
    then ``ssim_bwd_gather`` compute): input row y0 - 2 + t enters the registers at step t (its five
    columns qx - 2 .. qx + 2), the stat gradients of the three windows of row y0 - 3 + t (columns
    qx - 1 .. qx + 1, upstream gradient ``scale * grad[b, c % grad.shape[1]]``) follow, and pixel
    row y0 - 4 + t gathers from its 3x3 windows, plus ``l1_scale * grad * sign(x - y)``.
    Grid (B, C, ceil(H / ROWS), W)."""
    b, c, by, qx = wp.tid()
    H = x.shape[2]
    W = x.shape[3]
    cg = c % grad.shape[1]
    y0 = by * ROWS
    zero = x.dtype(0.0)
    xs = wp.matrix(shape=(3, 5), dtype=x.dtype)  # pixels of the last three input rows
    ys = wp.matrix(shape=(3, 5), dtype=x.dtype)
    gs = wp.matrix(shape=(3, 12), dtype=x.dtype)  # stat gradients (4 per window) of the last three window rows
    for t in range(wp.static(ROWS + 4)):
        r = _reflect(wp.clamp(y0 - 2 + t, -1, H), H)  # rows outside [-1, H] feed only windows outside
        for d in range(5):
            q = _reflect(wp.clamp(qx - 2 + d, -1, W), W)
            xs[t % 3, d] = x[b, c, r, q]
            ys[t % 3, d] = y[b, c, r, q]
        if t >= 2:
            py = y0 - 3 + t
            for j in range(3):
                px = qx - 1 + j
                g_mx = zero
                g_my = zero
                g_e = zero
                g_xy = zero
                if py >= 0 and py < H and px >= 0 and px < W:
                    mx, my, exx, eyy, exy = _window_regs(xs, ys, t, j, zero)
                    g_mx, g_my, g_e, g_xy = _stat_grads(mx, my, exx, eyy, exy, scale * grad[b, cg, py, px], c1, c2)
                gs[t % 3, 4 * j + 0] = g_mx
                gs[t % 3, 4 * j + 1] = g_my
                gs[t % 3, 4 * j + 2] = g_e
                gs[t % 3, 4 * j + 3] = g_xy
        if t >= 4 and y0 - 4 + t < H:
            qy = y0 - 4 + t
            a_mx = zero
            a_my = zero
            a_e = zero
            a_xy = zero
            for k in range(3):  # window row py = qy + dy, dy = k - 1, in gs row (t - 2 + k) % 3
                dy = k - 1
                if qy + dy >= 0 and qy + dy < H:
                    wy = _reads(qy, dy, H)
                    for j in range(3):
                        dx = j - 1
                        if qx + dx >= 0 and qx + dx < W:
                            m = x.dtype(wy * _reads(qx, dx, W))
                            g = (t - 2 + k) % 3
                            a_mx += m * gs[g, 4 * j + 0]
                            a_my += m * gs[g, 4 * j + 1]
                            a_e += m * gs[g, 4 * j + 2]
                            a_xy += m * gs[g, 4 * j + 3]
            gx, gy = _pixel_grads(a_mx, a_my, a_e, a_xy, xs[(t - 2) % 3, 2], ys[(t - 2) % 3, 2], l1_scale,
                                  grad, b, cg, qy, qx)  # fmt: skip
            grad_x[b, c, qy, qx] = gx
            grad_y[b, c, qy, qx] = gy


# One module build for both float dtypes (instead of one rebuild per first launch of each).
declare_float_overloads(ssim_fwd_rows, photometric_fwd_rows, ssim_bwd_rows)
