"""The relative pose a flow implies, by geometry: no network, no depth for its rotation and direction.

For a flow F (flow_tgt_src, pixels) with target pixels p and source pixels q = p + F(p), bearings
b_t = K^-1 [p, 1] and b_s = K^-1 [q, 1] (unit length):

1. rotation: the trimmed Kabsch fit R = argmin sum w ||R b_t - b_s||^2 (an SVD of sum w b_s b_t^T),
   refitted ``iters`` times on the ``keep`` share of points it explains best. Indoor pairs a few
   frames apart move a few centimetres against metres of depth, so the flow is mostly rotation and
   the parallax biases R little;
2. translation direction: the epipolar constraint t . (R b_t x b_s) = 0, linear in t given R, solved
   by the smallest eigenvector of sum w c c^T, c = R b_t x b_s, trimmed the same way; then R and t
   together by undamped, trimmed Gauss-Newton on the epipolar residuals, from that direction and from
   seven fixed ones (the best after a third of the steps goes on); its sign puts the points in front
   of the camera. A room is a few planes, and on planes a rotation about an image axis and a
   translation along the other move the pixels almost alike (the bas-relief ambiguity): the residuals
   have a flat valley with more than one minimum, where a damped or single-start fit stops short;
3. translation length, without a depth (``length="parallax"``): the least-squares ratio of the flow
   the rotation leaves to the flow of a unit translation at unit depth, i.e. in units of the mean
   inverse depth (a DepthNet normalised to mean disparity 1); or given a depth d, in d's units: s = argmin sum rho(|pi(K (R X + s t)) - q|),
   X = d(p) K^-1 [p, 1], by Gauss-Newton on the one unknown (rho: Huber with ``huber_px``).

On the exact rigid flows of the synthetic ``quick`` set's training pairs the pose is recovered to
0.005 deg (median; a tenth of the pairs stop at a second minimum about 0.8 deg off). With noise the
fit slides along the valley: 0.5 deg at 0.05 px of white noise, 0.7 deg at 0.3 px, 0.8 deg and 50 deg
with SF-Net's flow; OpenCV's essential matrix does no better (scripts/flow_pose_limits.py, RESULTS.md
"Why two frames do not give the pose"). Everything runs under ``no_grad``: the pose is a constant
for the losses.
"""
from __future__ import annotations

import torch

from .transforms import axis_angle_to_matrix

__all__ = ["flow_pose"]


def _trim(r: torch.Tensor, valid: torch.Tensor, keep: float) -> torch.Tensor:
    """Weights (B, N): 1 on the ``keep`` share of the valid points with the smallest residual r."""
    r = torch.where(valid, r, torch.full_like(r, float("inf")))
    k = (valid.sum(1) * keep).long().clamp(min=1)
    thr = r.sort(dim=1).values.gather(1, (k - 1)[:, None])
    return (valid & (r <= thr)).to(r.dtype)


def _kabsch(bt: torch.Tensor, bs: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """R (B, 3, 3), a rotation, minimising sum_n w_n ||R bt_n - bs_n||^2."""
    M = torch.einsum("bn,bni,bnj->bij", w, bs, bt)
    U, _, Vh = torch.linalg.svd(M)
    d = torch.det(U @ Vh)
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1))
    return U @ D @ Vh


# Starting directions of the joint fit besides the linear solution: the axes and the diagonals, one
# of each +-t pair (the residuals are linear in t; the sign is chosen afterwards).
_STARTS = torch.nn.functional.normalize(torch.tensor(
    [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1], [1, -1, 1], [-1, 1, 1], [-1, -1, 1]], dtype=torch.float64), dim=-1)


def _tangent(t: torch.Tensor) -> torch.Tensor:
    """(..., 3, 2): an orthonormal basis of the plane normal to the unit vectors t (..., 3)."""
    a = torch.zeros_like(t)
    a[..., 0] = (t[..., 0].abs() < 0.9).to(t.dtype)
    a[..., 1] = 1 - a[..., 0]
    e1 = torch.nn.functional.normalize(torch.linalg.cross(t, a, dim=-1), dim=-1)
    return torch.stack([e1, torch.linalg.cross(t, e1, dim=-1)], -1)


def _epipolar(R, t, bt, bs):
    """The epipolar residuals t . (R b_t x b_s) (B, N) and their Jacobian (B, N, 5) in (dw, dt):
    R <- exp([dw]) R, t <- normalise(t + E dt) with E the tangent basis of t (dt has 2 entries)."""
    Rbt = bt @ R.transpose(1, 2)
    c = torch.linalg.cross(Rbt, bs, dim=-1)
    r = (c @ t[..., None])[..., 0]
    # d r / d dw = (t . R b_t) b_s - (R b_t . b_s) t;  d r / d dt = c E
    J = torch.cat([(Rbt @ t[..., None]) * bs - (Rbt * bs).sum(-1, keepdim=True) * t[:, None, :],
                   c @ _tangent(t)], -1)
    return r, J


def _gauss_newton(R, t, bt, bs, ok, keep, iters):
    """``iters`` trimmed Gauss-Newton steps of the epipolar residuals; returns R, t and the trimmed
    mean squared residual. Undamped: on a room's few planes the rotation-translation valley is so flat
    that any fixed damping stops the steps short of the minimum."""
    for _ in range(iters):
        r, J = _epipolar(R, t, bt, bs)
        w = _trim(r.abs(), ok, keep)
        A = torch.einsum("bn,bni,bnj->bij", w, J, J)
        eps = torch.finfo(A.dtype).eps
        A = A + (eps * A.diagonal(dim1=1, dim2=2).amax(-1) + 1e-30)[:, None, None] * torch.eye(5, dtype=A.dtype, device=A.device)
        d = -torch.linalg.solve(A, torch.einsum("bn,bni,bn->bi", w, J, r))
        # at most 0.1 rad of rotation a step: a pure rotation leaves the direction free (A nearly singular)
        d = d * (0.1 / d[:, :3].norm(dim=1, keepdim=True).clamp_min(0.1))
        R = axis_angle_to_matrix(d[:, :3]) @ R
        t = torch.nn.functional.normalize(t + (_tangent(t) @ d[:, 3:, None])[..., 0], dim=-1)
    r = _epipolar(R, t, bt, bs)[0]
    w = _trim(r.abs(), ok, keep)
    return R, t, (w * r * r).sum(1) / w.sum(1).clamp_min(1)


def _joint_fit(R, t, bt, bs, ok, keep, iters):
    """R and t together, from the rotation R and the linear direction t and from the rotation with
    each of the directions in _STARTS (the valley has more than one minimum): the fit with the smallest
    trimmed residual after a third of the steps, on a quarter of the points, wins and takes the
    rest on all of them. All starts run as one batch."""
    if iters <= 0:
        return R, t
    B, S = ok.shape[0], 1 + len(_STARTS)
    t0 = torch.cat([t[:, None], _STARTS.to(t).expand(B, -1, -1)], 1).reshape(B * S, 3)
    rep = lambda x: x[:, None].expand(B, S, *x.shape[1:]).reshape(B * S, *x.shape[1:])
    Rs, ts, cost = _gauss_newton(rep(R), t0, rep(bt[:, ::4]), rep(bs[:, ::4]), rep(ok[:, ::4]), keep, max(2, iters // 3))
    best = cost.reshape(B, S).argmin(1) + torch.arange(B, device=ok.device) * S
    return _gauss_newton(Rs[best], ts[best], bt, bs, ok, keep, iters)[:2]


@torch.no_grad()
def flow_pose(
    flow: torch.Tensor,
    K: torch.Tensor,
    depth: torch.Tensor | None = None,
    valid: torch.Tensor | None = None,
    stride: int = 2,
    keep: float = 0.7,
    iters: int = 5,
    joint: int = 20,
    huber_px: float = 1.0,
    length: str = "unit",
) -> torch.Tensor:
    """T_src_tgt (B, 4, 4) from a flow: rotation, translation direction, and with ``depth`` its length.

    Args:
        flow: (B, 2, H, W) flow_tgt_src in pixels.
        K: (B, 3, 3) intrinsics in pixels.
        depth: optional (B, 1, H, W) target depth; without it the translation has unit length.
        valid: optional (B, 1, H, W) mask of the pixels whose flow may be used.
        stride: every ``stride``-th pixel in x and y is used.
        keep: the share of points each trimmed refit keeps.
        iters: refits of the rotation and of the translation direction; Gauss-Newton steps of the length.
        huber_px: the Huber threshold of the length's fit, pixels.
        length: without ``depth``, ``unit`` (a unit translation) or ``parallax`` (the translation in
            units of the mean inverse depth, from the flow the rotation leaves; no depth involved).
    """
    if flow.dim() != 4 or flow.shape[1] != 2:
        raise ValueError(f"flow must be (B, 2, H, W); got {tuple(flow.shape)}")
    B, _, H, W = flow.shape
    dt, dev = flow.dtype, flow.device
    K = K.to(dt)
    ys, xs = torch.meshgrid(torch.arange(0, H, stride, device=dev), torch.arange(0, W, stride, device=dev), indexing="ij")
    ys, xs = ys.reshape(-1), xs.reshape(-1)
    p = torch.stack([xs, ys], -1).to(dt).expand(B, -1, -1)  # (B, N, 2)
    q = p + flow[:, :, ys, xs].transpose(1, 2)
    ok = torch.isfinite(q).all(-1)
    if valid is not None:
        ok = ok & (valid[:, 0, ys, xs] > 0.5)
    q = torch.where(ok[..., None], q, p)
    K_inv = torch.linalg.inv(K)
    ones = torch.ones_like(p[..., :1])
    rays_t = torch.cat([p, ones], -1) @ K_inv.transpose(1, 2)  # (B, N, 3), z = 1
    bt = torch.nn.functional.normalize(rays_t, dim=-1)
    bs = torch.nn.functional.normalize(torch.cat([q, ones], -1) @ K_inv.transpose(1, 2), dim=-1)

    w = ok.to(dt)
    for _ in range(iters):
        R = _kabsch(bt, bs, w)
        w = _trim((bt @ R.transpose(1, 2) - bs).norm(dim=-1), ok, keep)
    # Translation direction given R, then R and t together: Gauss-Newton on the epipolar residuals
    # r = t . (R b_t x b_s) over (dw, dt), R <- exp([dw]) R, t <- normalise(t + dt) (with dt . t = 0).
    # Rotation about an image axis and translation along the other move a narrow view's pixels alike
    # (the bas-relief ambiguity), so R and t are solved together, not in turn.
    c = torch.linalg.cross(bt @ R.transpose(1, 2), bs, dim=-1)
    w = ok.to(dt)
    for _ in range(iters):
        t = torch.linalg.eigh(torch.einsum("bn,bni,bnj->bij", w, c, c)).eigenvectors[..., 0]  # (B, 3)
        w = _trim((c @ t[..., None])[..., 0].abs(), ok, keep)
    R, t = _joint_fit(R, t, bt, bs, ok, keep, joint)
    w = _trim(_epipolar(R, t, bt, bs)[0].abs(), ok, keep)
    Rbt = bt @ R.transpose(1, 2)
    # Sign: the depth z along b_s with z_s b_s = z_t R b_t + t is positive for most points.
    a = torch.linalg.cross(bs, Rbt, dim=-1)
    bb = torch.linalg.cross(bs, t[:, None, :].expand_as(bs), dim=-1)
    z = -(a * bb).sum(-1) / (a * a).sum(-1).clamp_min(1e-12)
    z = torch.where(w > 0, z, torch.full_like(z, float("nan")))
    t = torch.where((z.nanmedian(dim=1).values < 0)[:, None], -t, t)

    if depth is None and length == "parallax":
        # The flow left after the rotation, against the flow of a unit translation at unit depth:
        # their least-squares ratio is the translation in units of the pixels' mean inverse depth,
        # the units of a DepthNet normalised to mean disparity 1 (depth.normalize: mean_disp).
        P1 = rays_t @ R.transpose(1, 2) @ K.transpose(1, 2)
        z1 = P1[..., 2:].clamp_min(1e-6)
        rot = P1[..., :2] / z1
        Kt = (K @ t[..., None])[..., 0][:, None, :]
        g = (Kt[..., :2] * z1 - P1[..., :2] * Kt[..., 2:]) / z1 ** 2  # d pixel / d (length / depth)
        u = q - rot
        wq = w * (P1[..., 2] > 1e-6).to(dt)
        s = (wq[..., None] * u * g).sum((1, 2)) / (wq[..., None] * g * g).sum((1, 2)).clamp_min(1e-12)
        t = t * s.clamp_min(0)[:, None]
    if depth is not None:
        X = depth.to(dt)[:, 0, ys, xs][..., None] * rays_t  # (B, N, 3)
        RX = X @ R.transpose(1, 2)
        Kt = (K @ t[..., None])[..., 0]  # (B, 3)
        s = torch.zeros(B, dtype=dt, device=dev)
        for _ in range(max(iters, 1)):
            P = (RX + s[:, None, None] * t[:, None, :]) @ K.transpose(1, 2)  # (B, N, 3)
            z = P[..., 2:]
            front = ok & (z[..., 0] > 1e-3)
            z = z.clamp_min(1e-3)
            r = P[..., :2] / z - q  # (B, N, 2)
            J = (Kt[:, None, :2] * z - P[..., :2] * Kt[:, None, 2:]) / z ** 2  # d(pixel)/ds
            rn = r.norm(dim=-1)
            hw = torch.where(rn <= huber_px, torch.ones_like(rn), huber_px / rn.clamp_min(1e-12)) * front.to(dt)
            num = (hw[..., None] * J * r).sum((1, 2))
            den = (hw[..., None] * J * J).sum((1, 2)).clamp_min(1e-12)
            s = s - num / den
        t = t * s[:, None]
    T = torch.eye(4, dtype=dt, device=dev).repeat(B, 1, 1)
    T[:, :3, :3] = R
    T[:, :3, 3] = t
    return T
