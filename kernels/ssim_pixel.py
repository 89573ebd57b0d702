"""The per-window SSIM arithmetic and the ``pixel`` kernels of :mod:`kernels.photometric`.

The ``@wp.func`` pieces here (reflection padding, window statistics, the dissimilarity, its
derivatives, the gather weights) are shared with the ``rows`` kernels (:mod:`kernels.ssim_rows`), so
both variants evaluate the same per-window expressions in the same order.

``pixel``: one thread per output element, every window read from memory.

* ``ssim_fwd`` / ``photometric_fwd``  the forward.
* ``ssim_bwd_stats``: at every window centre p, the derivatives of the loss with respect to the
  window statistics mu_x, mu_y, E[x^2], E[y^2], E[xy] (zero where the clamp is active);
  dL/dE[x^2] = dL/dE[y^2], so 4 numbers per pixel and channel, into a (B, 4C, H, W) buffer.
* ``ssim_bwd_gather``: every input pixel q sums the contributions of the 3x3 windows that read it.
"""
from __future__ import annotations

from typing import Any

from ._warp import declare_float_overloads, wp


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


# One module build for both float dtypes (instead of one rebuild per first launch of each).
declare_float_overloads(ssim_fwd, photometric_fwd, ssim_bwd_stats, ssim_bwd_gather)
