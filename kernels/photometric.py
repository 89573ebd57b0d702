"""SSIM dissimilarity and the photometric error of view synthesis (monodepth2's definitions).

Two implementations of each op, chosen per call by the module setting ``VARIANT``; they evaluate the
same per-window expressions in the same order (bitwise-equal results on the CPU backend):

``pixel`` (the default) and ``rows``. Measured on an H100 (``bench/results/nvidia-h100-80gb-hbm3_20261212-170809.json``,
8x192x256, CUDA-graph replayed): the ``rows`` forward is faster (0.022 vs 0.028 ms), its backward
4.8x slower (0.536 vs 0.111 ms: each thread runs 8 rows one after the other and recomputes three
columns of statistics, 93 registers), so ``pixel`` runs both passes by default.

``rows``: one thread per column of ``ROWS`` = 8 output rows, sliding the 3x3 window
down the column with the last rows' pixels in registers: the forward loads 3 (ROWS + 2) / ROWS =
3.75 pixels of each image per output instead of 9, the backward 5 (ROWS + 4) / ROWS = 7.5 (plus the
upstream gradients) instead of the statistics buffer's 36 and the images' 9.

* ``ssim_fwd_rows`` / ``photometric_fwd_rows``  the forward (photometric: all channels, one output).
* ``ssim_bwd_rows``  the whole backward in one kernel: each thread recomputes the statistics of the
  3 x (ROWS + 2) windows its outputs read (3 columns), their loss derivatives with respect to the
  window statistics, and sums what flows into each of its pixels: no intermediate buffer.

``pixel``: one thread per output element, every window read from memory.

* ``ssim_fwd`` / ``photometric_fwd``  the forward.
* ``ssim_bwd_stats``: at every window centre p, the derivatives of the loss with respect to the
  window statistics mu_x, mu_y, E[x^2], E[y^2], E[xy] (zero where the clamp is active);
  dL/dE[x^2] = dL/dE[y^2], so 4 numbers per pixel and channel, into a (B, 4C, H, W) buffer.
* ``ssim_bwd_gather``: every input pixel q sums the contributions of the 3x3 windows that read it.

Both backwards are gather form and use no atomics: every input pixel sums the contributions of the
3x3 windows that read it, counting a window twice where reflection padding makes it read q twice,
plus (photometric error) the L1 term of q itself; gradients are bit-reproducible on every device.
"""
from __future__ import annotations

import math
from typing import Any

import torch

from ._warp import warp_op, check_like, check_min_size, check_tensor, launch, scalar, wp, declare_float_overloads
from .reference import SSIM_C1, SSIM_C2


@wp.func
def _reflect(i: int, n: int):
    """Index ``i`` in [-1, n] reflected into [0, n - 1] without repeating the edge (n >= 2)."""
    if i < 0:
        return -i
    if i > n - 1:
        return 2 * (n - 1) - i
    return i


@wp.func
def _window_stats(x: wp.array4d(dtype=Any), y: wp.array4d(dtype=Any), b: int, c: int, py: int, px: int):
    """mu_x, mu_y, E[x^2], E[y^2], E[xy] over the reflection-padded 3x3 window centred at (py, px)."""
    H = x.shape[2]
    W = x.shape[3]
    sx = x.dtype(0.0)
    sy = x.dtype(0.0)
    sxx = x.dtype(0.0)
    syy = x.dtype(0.0)
    sxy = x.dtype(0.0)
    for dy in range(-1, 2):
        r = _reflect(py + dy, H)
        for dx in range(-1, 2):
            q = _reflect(px + dx, W)
            a = x[b, c, r, q]
            t = y[b, c, r, q]
            sx += a
            sy += t
            sxx += a * a
            syy += t * t
            sxy += a * t
    nine = x.dtype(9.0)
    return sx / nine, sy / nine, sxx / nine, syy / nine, sxy / nine


@wp.func
def _dissimilarity(mx: Any, my: Any, exx: Any, eyy: Any, exy: Any, c1: Any, c2: Any):
    """(1 - SSIM) / 2 before the clamp."""
    two = type(mx)(2.0)
    sx = exx - mx * mx
    sy = eyy - my * my
    sxy = exy - mx * my
    n = (two * mx * my + c1) * (two * sxy + c2)
    d = (mx * mx + my * my + c1) * (sx + sy + c2)
    return (type(mx)(1.0) - n / d) / two


@wp.func
def _clamp01(v: Any):
    """clamp(v, 0, 1) that keeps a NaN (as torch.clamp does); wp.clamp(NaN, 0, 1) is finite, which
    would turn a NaN or Inf pixel into a plausible dissimilarity."""
    if v < type(v)(0.0):
        return type(v)(0.0)
    if v > type(v)(1.0):
        return type(v)(1.0)
    return v


@wp.func
def _sign(v: Any):
    # torch's |.| has derivative sign(v) with sign(0) = 0; wp.sign(0) is 1.
    zero = type(v)(0.0)
    if v > zero:
        return type(v)(1.0)
    if v < zero:
        return type(v)(-1.0)
    return zero


@wp.kernel(enable_backward=False)
def ssim_fwd(
    x: wp.array4d(dtype=wp.Float),
    y: wp.array4d(dtype=wp.Float),
    c1: wp.Float,
    c2: wp.Float,
    # outputs
    out: wp.array4d(dtype=wp.Float),
):
    b, c, py, px = wp.tid()
    mx, my, exx, eyy, exy = _window_stats(x, y, b, c, py, px)
    v = _dissimilarity(mx, my, exx, eyy, exy, c1, c2)
    out[b, c, py, px] = _clamp01(v)


@wp.kernel(enable_backward=False)
def photometric_fwd(
    target: wp.array4d(dtype=wp.Float),
    warped: wp.array4d(dtype=wp.Float),
    c1: wp.Float,
    c2: wp.Float,
    alpha: wp.Float,
    one_minus_alpha: wp.Float,
    # outputs
    out: wp.array4d(dtype=wp.Float),
):
    b, py, px = wp.tid()
    C = target.shape[1]
    s = target.dtype(0.0)
    l1 = target.dtype(0.0)
    for c in range(C):
        mx, my, exx, eyy, exy = _window_stats(target, warped, b, c, py, px)
        v = _dissimilarity(mx, my, exx, eyy, exy, c1, c2)
        s += _clamp01(v)
        l1 += wp.abs(target[b, c, py, px] - warped[b, c, py, px])
    n = target.dtype(C)
    out[b, 0, py, px] = alpha * (s / n) + one_minus_alpha * (l1 / n)


@wp.func
def _stat_grads(mx: Any, my: Any, exx: Any, eyy: Any, exy: Any, g: Any, c1: Any, c2: Any):
    """dL/d(mu_x, mu_y, E[x^2] (= dL/dE[y^2]), E[xy]) of one window whose dissimilarity receives the
    upstream gradient ``g``; zero where the clamp is active."""
    zero = type(mx)(0.0)
    one = type(mx)(1.0)
    two = type(mx)(2.0)
    sx = exx - mx * mx
    sy = eyy - my * my
    sxy = exy - mx * my
    A = two * mx * my + c1
    Bn = two * sxy + c2
    P = mx * mx + my * my + c1
    Q = sx + sy + c2
    S = (A * Bn) / (P * Q)
    v = (one - S) / two
    g_mx = zero
    g_my = zero
    g_e = zero
    g_xy = zero
    # clamp passes the gradient on [0, 1] inclusive, as torch.clamp does; a NaN window (NaN or Inf
    # in its pixels) passes it too, so the NaN reaches the gradient as it does in torch's chain.
    if not (v < zero or v > one):
        gS = -g / two
        gA = gS * Bn / (P * Q)
        gB = gS * A / (P * Q)
        gP = -gS * S / P
        gQ = -gS * S / Q
        g_mx = two * (my * (gA - gB) + mx * (gP - gQ))
        g_my = two * (mx * (gA - gB) + my * (gP - gQ))
        g_e = gQ
        g_xy = two * gB
    return g_mx, g_my, g_e, g_xy


@wp.kernel(enable_backward=False)
def ssim_bwd_stats(
    grad: wp.array4d(dtype=wp.Float),
    x: wp.array4d(dtype=wp.Float),
    y: wp.array4d(dtype=wp.Float),
    c1: wp.Float,
    c2: wp.Float,
    scale: wp.Float,
    # outputs
    gstat: wp.array4d(dtype=wp.Float),
):
    """gstat[b, 4c + k] = dL/d(stat k) of the window at (py, px): k = mu_x, mu_y, E[x^2] (= E[y^2]),
    E[xy]. The upstream gradient is ``scale * grad[b, c % grad.shape[1]]`` (one channel broadcasts)."""
    b, c, py, px = wp.tid()
    mx, my, exx, eyy, exy = _window_stats(x, y, b, c, py, px)
    g_mx, g_my, g_e, g_xy = _stat_grads(mx, my, exx, eyy, exy, scale * grad[b, c % grad.shape[1], py, px], c1, c2)
    gstat[b, 4 * c + 0, py, px] = g_mx
    gstat[b, 4 * c + 1, py, px] = g_my
    gstat[b, 4 * c + 2, py, px] = g_e
    gstat[b, 4 * c + 3, py, px] = g_xy


@wp.func
def _reads(q: int, d: int, n: int):
    """How often the window at q + d (inside [0, n)) reads pixel q: twice where reflection padding
    folds its far tap back onto q (the window at 0 reads 1 as rows -1 and 1; at n-1 it reads n-2
    twice), else once."""
    return 1 + wp.where(q == 1 and d == -1, 1, 0) + wp.where(q == n - 2 and d == 1, 1, 0)


@wp.func
def _pixel_grads(
    a_mx: Any, a_my: Any, a_e: Any, a_xy: Any, xq: Any, yq: Any, l1_scale: Any, grad: Any, b: int, c: int, qy: int, qx: int
):
    """dL/dx(q), dL/dy(q) from the summed stat gradients of the windows reading q, plus the L1 term
    ``l1_scale * grad[b, c, qy, qx] * sign(x - y)`` (the upstream gradient is not read at l1_scale 0)."""
    two = type(xq)(2.0)
    nine = type(xq)(9.0)
    gx = (a_mx + two * xq * a_e + yq * a_xy) / nine
    gy = (a_my + two * yq * a_e + xq * a_xy) / nine
    if l1_scale != type(xq)(0.0):
        s = l1_scale * grad[b, c, qy, qx] * _sign(xq - yq)
        gx += s
        gy -= s
    return gx, gy


@wp.kernel(enable_backward=False)
def ssim_bwd_gather(
    gstat: wp.array4d(dtype=wp.Float),
    x: wp.array4d(dtype=wp.Float),
    y: wp.array4d(dtype=wp.Float),
    grad: wp.array4d(dtype=wp.Float),
    l1_scale: wp.Float,
    # outputs
    grad_x: wp.array4d(dtype=wp.Float),
    grad_y: wp.array4d(dtype=wp.Float),
):
    """dL/dx(q), dL/dy(q) from the windows that read q, plus ``l1_scale * grad * sign(x - y)``."""
    b, c, qy, qx = wp.tid()
    H = x.shape[2]
    W = x.shape[3]
    a_mx = x.dtype(0.0)
    a_my = x.dtype(0.0)
    a_e = x.dtype(0.0)
    a_xy = x.dtype(0.0)
    for dy in range(-1, 2):
        py = qy + dy
        if py >= 0 and py < H:
            wy = _reads(qy, dy, H)
            for dx in range(-1, 2):
                px = qx + dx
                if px >= 0 and px < W:
                    m = x.dtype(wy * _reads(qx, dx, W))
                    a_mx += m * gstat[b, 4 * c + 0, py, px]
                    a_my += m * gstat[b, 4 * c + 1, py, px]
                    a_e += m * gstat[b, 4 * c + 2, py, px]
                    a_xy += m * gstat[b, 4 * c + 3, py, px]
    gx, gy = _pixel_grads(a_mx, a_my, a_e, a_xy, x[b, c, qy, qx], y[b, c, qy, qx], l1_scale,
                          grad, b, c % grad.shape[1], qy, qx)  # fmt: skip
    grad_x[b, c, qy, qx] = gx
    grad_y[b, c, qy, qx] = gy


# ----------------------------------------------------------------------------------------------
# row-blocked kernels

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


# Which kernels run the ops: "pixel" (the default, the faster fwd+bwd on an H100) or "rows". A module
# setting read at call time, so tests and benchmarks can compare; the two agree to rounding.
VARIANT = "pixel"


def _use_rows() -> bool:
    if VARIANT not in ("rows", "pixel"):
        raise ValueError(f"kernels.photometric.VARIANT must be 'rows' or 'pixel', got {VARIANT!r}")
    return VARIANT == "rows"


def _backward(
    grad: torch.Tensor, x: torch.Tensor, y: torch.Tensor, scale: float, l1_scale: float, rows: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    """The gradients of both images, by the ``rows`` kernel or the ``pixel`` pair (``rows``: the
    forward op's own argument, so the backward runs the forward's variant)."""
    B, C, H, W = x.shape
    c1, c2 = scalar(SSIM_C1, x.dtype), scalar(SSIM_C2, x.dtype)
    grad_x = torch.empty_like(x)
    grad_y = torch.empty_like(y)
    if rows:
        args = [grad, x, y, c1, c2, scalar(scale, x.dtype), scalar(l1_scale, x.dtype), grad_x, grad_y]
        launch(ssim_bwd_rows, (B, C, -(-H // ROWS), W), args, x.device)
        return grad_x, grad_y
    gstat = x.new_empty((B, 4 * C, H, W))
    launch(ssim_bwd_stats, (B, C, H, W), [grad, x, y, c1, c2, scalar(scale, x.dtype), gstat], x.device)
    launch(
        ssim_bwd_gather, (B, C, H, W), [gstat, x, y, grad, scalar(l1_scale, x.dtype), grad_x, grad_y], x.device
    )
    return grad_x, grad_y


# ----------------------------------------------------------------------------------------------
# ssim


@warp_op("ssim")
def _ssim(x: torch.Tensor, y: torch.Tensor, rows: bool) -> torch.Tensor:
    """``rows``: the ``rows`` kernels (else ``pixel``), an argument so that the forward and its
    backward run one variant, eagerly and as traced by torch.compile alike."""
    B, C, H, W = x.shape
    out = torch.empty_like(x)
    c1, c2 = scalar(SSIM_C1, x.dtype), scalar(SSIM_C2, x.dtype)
    if rows:
        launch(ssim_fwd_rows, (B, C, -(-H // ROWS), W), [x, y, c1, c2, out], x.device)
    else:
        launch(ssim_fwd, (B, C, H, W), [x, y, c1, c2, out], x.device)
    return out


@_ssim.register_fake
def _(x, y, rows):
    return torch.empty_like(x)


@warp_op("ssim_bwd")
def _ssim_backward(
    grad: torch.Tensor, x: torch.Tensor, y: torch.Tensor, rows: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    return _backward(grad, x, y, 1.0, 0.0, rows)


@_ssim_backward.register_fake
def _(grad, x, y, rows):
    return torch.empty_like(x), torch.empty_like(y)


def _ssim_setup(ctx, inputs, output):
    x, y, rows = inputs
    ctx.save_for_backward(x, y)
    ctx.rows = rows


def _ssim_grad(ctx, grad):
    x, y = ctx.saved_tensors
    return *_ssim_backward(grad.contiguous(), x, y, ctx.rows), None


_ssim.register_autograd(_ssim_grad, setup_context=_ssim_setup)


def _check_pair(name_a: str, a, name_b: str, b) -> tuple[torch.Tensor, torch.Tensor]:
    a = check_tensor(name_a, a)
    b = check_tensor(name_b, b)
    check_like(name_b, b, name_a, a, dims=(0, 1, 2, 3))
    check_min_size(name_a, a, 2, 2, "3x3 windows with reflection padding")
    return a, b


def ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Per-pixel SSIM dissimilarity clamp((1 - SSIM) / 2, 0, 1) (monodepth2's definition).

    SSIM = (2 mu_x mu_y + C1)(2 s_xy + C2) / ((mu_x^2 + mu_y^2 + C1)(s_x + s_y + C2)) with means and
    biased (co)variances s_x = E[x^2] - mu_x^2, s_xy = E[xy] - mu_x mu_y over the 3x3 window,
    reflection padding, C1 = 0.01^2, C2 = 0.03^2; each channel on its own.

    Args:
        x: (B, C, H, W) float32 or float64, H, W >= 2.
        y: (B, C, H, W), same shape, dtype and device as ``x``.

    Returns:
        (B, C, H, W). Gradients to ``x`` and ``y``; gather-form backward, no atomics,
        bit-reproducible.
    """
    x, y = _check_pair("x", x, "y", y)
    return _ssim(x, y, _use_rows())


# ----------------------------------------------------------------------------------------------
# photometric error


@warp_op("photometric_error")
def _photometric_error(target: torch.Tensor, warped: torch.Tensor, alpha: float, rows: bool) -> torch.Tensor:
    B, C, H, W = target.shape
    out = target.new_empty((B, 1, H, W))
    dt = target.dtype
    args = [target, warped, scalar(SSIM_C1, dt), scalar(SSIM_C2, dt), scalar(alpha, dt), scalar(1 - alpha, dt), out]
    if rows:
        launch(photometric_fwd_rows, (B, -(-H // ROWS), W), args, target.device)
    else:
        launch(photometric_fwd, (B, H, W), args, target.device)
    return out


@_photometric_error.register_fake
def _(target, warped, alpha, rows):
    B, C, H, W = target.shape
    return target.new_empty((B, 1, H, W))


@warp_op("photometric_error_bwd")
def _photometric_error_backward(
    grad: torch.Tensor, target: torch.Tensor, warped: torch.Tensor, alpha: float, rows: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    C = target.shape[1]
    return _backward(grad, target, warped, alpha / C, (1 - alpha) / C, rows)


@_photometric_error_backward.register_fake
def _(grad, target, warped, alpha, rows):
    return torch.empty_like(target), torch.empty_like(warped)


def _photometric_setup(ctx, inputs, output):
    target, warped, alpha, rows = inputs
    ctx.save_for_backward(target, warped)
    ctx.alpha = alpha
    ctx.rows = rows


def _photometric_grad(ctx, grad):
    target, warped = ctx.saved_tensors
    grad_target, grad_warped = _photometric_error_backward(grad.contiguous(), target, warped, ctx.alpha, ctx.rows)
    return grad_target, grad_warped, None, None


_photometric_error.register_autograd(_photometric_grad, setup_context=_photometric_setup)


def photometric_error(target: torch.Tensor, warped: torch.Tensor, alpha: float = 0.85) -> torch.Tensor:
    """Per-pixel photometric error of a synthesized view (monodepth2's reprojection loss).

    pe = alpha * mean_c ssim(target, warped) + (1 - alpha) * mean_c |target - warped|, with
    :func:`ssim` above; one fused kernel forward, one gather-form backward.

    Args:
        target: (B, C, H, W) float32 or float64, H, W >= 2.
        warped: (B, C, H, W), same shape, dtype and device as ``target``.
        alpha: finite weight of the SSIM term.

    Returns:
        (B, 1, H, W). Gradients to ``target`` and ``warped``; no atomics, bit-reproducible. The L1
        term's derivative at target == warped is 0 (torch's convention for |.|).
    """
    target, warped = _check_pair("target", target, "warped", warped)
    # (Under torch.compile a float argument may arrive as a symbolic float: the check is for eager.)
    if not torch.compiler.is_compiling() and (
        isinstance(alpha, bool) or not isinstance(alpha, (int, float)) or not math.isfinite(alpha)
    ):
        raise TypeError(f"alpha must be a finite float, got {alpha!r} ({type(alpha).__name__})")
    return _photometric_error(target, warped, float(alpha), _use_rows())


# One module build for both float dtypes (instead of one rebuild per first launch of each).
declare_float_overloads(
    ssim_fwd, photometric_fwd, ssim_bwd_stats, ssim_bwd_gather, ssim_fwd_rows, photometric_fwd_rows, ssim_bwd_rows
)
