"""The ``step`` kernels of CSPN propagation (:mod:`kernels.cspn`), and the per-pixel pieces they share
with the tiled kernels (:mod:`kernels.cspn_tiled`).

One thread per (b, y, x) looping over the channels, so the nine weights of a pixel are read once for
all channels; the CPU default, and the fallback on CUDA devices with too little shared memory.

* ``cspn_prepare``      normalised 3x3 weights ``w`` (B, 9, H, W) from the raw affinity, and the
  seeded initial state ``(1 - m) x + m s`` (or the masked ``(1 - m) x`` upstream gradient).
* ``cspn_step``         one propagation step with the seeds re-imposed on its output.
* ``cspn_step2``        two steps per launch (per-thread recompute of the 3x3 halo), forward only.
* ``cspn_step_bwd``     the adjoint of one step in gather form.
* ``cspn_grad_weights`` the per-pixel gradient of the 3x3 weights, accumulated over one segment.
* ``cspn_weights_bwd``  the per-pixel adjoint of the normalisation (through ``|a|`` and the max).

The weights are a 3x3 stencil, channel ``k`` at offset ``(k // 3 - 1, k % 3 - 1)``, so the centre
weight is channel 4 and the affinity channel ``n`` is stencil channel ``n + n // 4``.
"""
from __future__ import annotations

from ._warp import declare_float_overloads, wp

CSPN_EPS = 1e-8  # the floor of the normaliser sum_m |a_m|, as in kernels.reference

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
