"""The relative pose a flow implies, by geometry: no network, no depth for its rotation and direction.

For a flow F (flow_tgt_src, pixels) with target pixels p and source pixels q = p + F(p), bearings
b_t = K^-1 [p, 1] and b_s = K^-1 [q, 1] (unit length):

1. rotation: the trimmed Kabsch fit R = argmin sum w ||R b_t - b_s||^2 (an SVD of sum w b_s b_t^T),
   refitted ``iters`` times on the ``keep`` share of points it explains best. Indoor pairs a few
   frames apart move a few centimetres against metres of depth, so the flow is mostly rotation and
   the parallax biases R little;
2. translation direction: the epipolar constraint t . (R b_t x b_s) = 0, linear in t given R, solved
   by the smallest eigenvector of sum w c c^T, c = R b_t x b_s, trimmed the same way; then R and t
   together by undamped Gauss-Newton on the Huber-weighted Sampson residuals (the epipolar residual
   over the norm of its gradient in the four pixel coordinates: a first-order geometric error in
   pixels), from that direction and from 13 fixed ones (the best after half the steps on a third of
   the points goes on); its sign puts the points in front of the camera. A room is a few planes, and
   on planes a rotation about an image axis and a translation along the other move the pixels almost
   alike (the bas-relief ambiguity): the residuals have a flat valley with more than one minimum,
   where a damped or single-start fit stops short, and where the algebraic residual, which weighs the
   points unequally, moves its minimum with any noise;
3. translation length, without a depth (``length="parallax"``): the least-squares ratio of the flow
   the rotation leaves to the flow of a unit translation at unit depth, i.e. in units of the mean
   inverse depth (a DepthNet normalised to mean disparity 1); or given a depth d, in d's units: s = argmin sum rho(|pi(K (R X + s t)) - q|),
   X = d(p) K^-1 [p, 1], by Gauss-Newton on the one unknown (rho: Huber with ``huber_px``).

On the synthetic ``quick`` set's translating training pairs (scripts/flow_pose_limits.py, RESULTS.md
"What sets the pose"): 0.000 deg from the exact rigid flow, 0.01 / 0.03 / 0.09 deg (median) and
0.4 / 1.3 / 5.0 deg of direction with 0.05 / 0.15 / 0.3 px of white noise on it (the algebraic fit:
0.5 / 0.6 / 0.7 deg and 29-42 deg), but 1.2 deg and 61 deg from SF-Net's flow, whose errors are
not white. Everything runs under ``no_grad``: the pose is a constant for the losses.
"""
from __future__ import annotations

import torch

from .transforms import axis_angle_to_matrix

__all__ = ["flow_length", "flow_pose", "flow_rotation"]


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


def _directions() -> torch.Tensor:
    """The 13 starting directions of the joint fit besides the linear solution: the axes, the face
    and the space diagonals of a cube, one of each +-t pair (the residuals change sign with t)."""
    v = torch.tensor([(x, y, z) for x in (-1, 0, 1) for y in (-1, 0, 1) for z in (-1, 0, 1)], dtype=torch.float64)
    first = (v[:, 2] > 0) | ((v[:, 2] == 0) & ((v[:, 1] > 0) | ((v[:, 1] == 0) & (v[:, 0] > 0))))
    return torch.nn.functional.normalize(v[first], dim=-1)


_STARTS = _directions()


def _tangent(t: torch.Tensor) -> torch.Tensor:
    """(..., 3, 2): an orthonormal basis of the plane normal to the unit vectors t (..., 3)."""
    a = torch.zeros_like(t)
    a[..., 0] = (t[..., 0].abs() < 0.9).to(t.dtype)
    a[..., 1] = 1 - a[..., 0]
    e1 = torch.nn.functional.normalize(torch.linalg.cross(t, a, dim=-1), dim=-1)
    return torch.stack([e1, torch.linalg.cross(t, e1, dim=-1)], -1)


def _skew(v: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) cross-product matrices [v]x of the vectors v (..., 3)."""
    z = torch.zeros_like(v[..., 0])
    return torch.stack([torch.stack([z, -v[..., 2], v[..., 1]], -1), torch.stack([v[..., 2], z, -v[..., 0]], -1),
                        torch.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def _sampson(R, t, rt, rs, f):
    """The Sampson residuals (B, N), in pixels, of the epipolar constraint of (R, t) on the rays rt, rs
    (B, N, 3; z = 1) and their Jacobian (B, N, 5) in (dw, dt): R <- exp([dw]) R, t <- normalise(t +
    E dt) with E the tangent basis of t. f (B, 2): the focal lengths (pixels per unit of x and y).

    The algebraic residual r = t . (R rt x rs) = rs^T E rt (E = [t]x R) divided by its gradient's
    norm in the four pixel coordinates: the first-order distance of the match to the nearest pair of
    points that satisfy the constraint. The algebraic residual alone weighs points unequally (little
    near the epipole) and, fitted to a noisy flow, slides along the rotation-translation valley."""
    a = rt @ R.transpose(1, 2)  # R rt
    c = torch.linalg.cross(a, rs, dim=-1)
    r = (c * t[:, None, :]).sum(-1)
    Eb = _tangent(t)  # (B, 3, 2)
    dr = torch.cat([(a * t[:, None, :]).sum(-1, keepdim=True) * rs - (a * rs).sum(-1, keepdim=True) * t[:, None, :],
                    c @ Eb], -1)  # (B, N, 5)
    E = _skew(t) @ R
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    dE = torch.cat([_skew(t)[:, None] @ _skew(eye)[None] @ R[:, None],  # d E / d dw_k = [t]x [e_k]x R
                    _skew(Eb.transpose(1, 2)) @ R[:, None]], 1)  # d E / d dt_j = [E_j]x R; (B, 5, 3, 3)
    gs, gt = rt @ E.transpose(1, 2), rs @ E  # d r / d rs, d r / d rt
    dgs = torch.einsum("bkij,bnj->bnki", dE, rt)[..., :2]  # (B, N, 5, 2)
    dgt = torch.einsum("bkji,bnj->bnki", dE, rs)[..., :2]
    inv_f2 = (1 / f ** 2)[:, None, :]  # (B, 1, 2)
    den = ((gs[..., :2] ** 2 + gt[..., :2] ** 2) * inv_f2).sum(-1).clamp_min(1e-30)
    dden = 2 * ((gs[..., None, :2] * dgs + gt[..., None, :2] * dgt) * inv_f2[:, :, None]).sum(-1)
    sq = den.sqrt()
    return r / sq, dr / sq[..., None] - (0.5 * r / (den * sq))[..., None] * dden


def _gauss_newton(R, t, rt, rs, f, ok, robust_px, iters):
    """``iters`` Gauss-Newton steps of the Huber-weighted Sampson residuals; returns R, t and the mean
    Huber cost. Undamped: on a room's few planes the rotation-translation valley is flat, and any fixed
    damping stops the steps short of its minimum; steps are capped instead."""
    for _ in range(iters):
        r, J = _sampson(R, t, rt, rs, f)
        w = ok * torch.where(r.abs() <= robust_px, torch.ones_like(r), robust_px / r.abs().clamp_min(1e-12))
        A = torch.einsum("bn,bni,bnj->bij", w, J, J)
        eps = torch.finfo(A.dtype).eps
        A = A + (eps * A.diagonal(dim1=1, dim2=2).amax(-1) + 1e-30)[:, None, None] * torch.eye(5, dtype=A.dtype, device=A.device)
        d = -torch.linalg.solve(A, torch.einsum("bn,bni,bn->bi", w, J, r))
        # at most 0.1 rad of rotation and 0.5 of direction a step: a pure rotation leaves the
        # direction free (A nearly singular)
        d = torch.cat([d[:, :3] * (0.1 / d[:, :3].norm(dim=1, keepdim=True).clamp_min(0.1)),
                       d[:, 3:] * (0.5 / d[:, 3:].norm(dim=1, keepdim=True).clamp_min(0.5))], 1)
        R = axis_angle_to_matrix(d[:, :3]) @ R
        t = torch.nn.functional.normalize(t + (_tangent(t) @ d[:, 3:, None])[..., 0], dim=-1)
    a = _sampson(R, t, rt, rs, f)[0].abs()
    cost = torch.where(a <= robust_px, 0.5 * a * a, robust_px * (a - 0.5 * robust_px))
    return R, t, (ok * cost).sum(1) / ok.sum(1).clamp_min(1)


def _joint_fit(R, t, rt, rs, f, ok, robust_px, iters):
    """R and t together, from the rotation R with the linear direction t and with each direction of
    _STARTS (the valley has more than one minimum): the fit with the smallest cost after half the
    steps on a third of the points wins and takes ``iters`` steps on all of them. All starts run as
    one batch."""
    if iters <= 0:
        return R, t
    B, S = ok.shape[0], 1 + len(_STARTS)
    t0 = torch.cat([t[:, None], _STARTS.to(t).expand(B, -1, -1)], 1).reshape(B * S, 3)
    rep = lambda x: x[:, None].expand(B, S, *x.shape[1:]).reshape(B * S, *x.shape[1:])
    Rs, ts, cost = _gauss_newton(rep(R), t0, rep(rt[:, ::3]), rep(rs[:, ::3]), rep(f), rep(ok[:, ::3]),
                                 robust_px, max(2, iters // 2))
    best = cost.reshape(B, S).argmin(1) + torch.arange(B, device=ok.device) * S
    return _gauss_newton(Rs[best], ts[best], rt, rs, f, ok, robust_px, iters)[:2]


def _points(flow: torch.Tensor, K: torch.Tensor, valid: torch.Tensor | None, stride: int):
    """For every ``stride``-th target pixel p: K in the flow's dtype, the source pixel q = p + F(p)
    (B, N, 2; p where the flow is not usable), the usable mask ok (B, N), the rows and columns, and the
    rays K^-1 [p, 1] and K^-1 [q, 1] (B, N, 3; z = 1)."""
    if flow.dim() != 4 or flow.shape[1] != 2:
        raise ValueError(f"flow must be (B, 2, H, W); got {tuple(flow.shape)}")
    B, _, H, W = flow.shape
    if K.shape != (B, 3, 3):
        raise ValueError(f"K must be (B, 3, 3) = ({B}, 3, 3); got {tuple(K.shape)}")
    dev = flow.device
    ys, xs = torch.meshgrid(torch.arange(0, H, stride, device=dev), torch.arange(0, W, stride, device=dev), indexing="ij")
    ys, xs = ys.reshape(-1), xs.reshape(-1)
    p = torch.stack([xs, ys], -1).to(flow.dtype).expand(B, -1, -1)
    q = p + flow[:, :, ys, xs].transpose(1, 2)
    ok = torch.isfinite(q).all(-1)
    if valid is not None:
        ok = ok & (valid[:, 0, ys, xs] > 0.5)
    q = torch.where(ok[..., None], q, p)
    K = K.to(flow.dtype)
    K_inv_t = torch.linalg.inv(K).transpose(1, 2)
    ones = torch.ones_like(p[..., :1])
    return K, q, ok, ys, xs, torch.cat([p, ones], -1) @ K_inv_t, torch.cat([q, ones], -1) @ K_inv_t


def _rotation(bt: torch.Tensor, bs: torch.Tensor, ok: torch.Tensor, keep: float, iters: int) -> torch.Tensor:
    """The trimmed Kabsch fit of R b_t to b_s (step 1 of the module docstring)."""
    w = ok.to(bt.dtype)
    for _ in range(iters):
        R = _kabsch(bt, bs, w)
        w = _trim((bt @ R.transpose(1, 2) - bs).norm(dim=-1), ok, keep)
    return R


@torch.no_grad()
def flow_rotation(flow: torch.Tensor, K: torch.Tensor, valid: torch.Tensor | None = None, stride: int = 2,
                  keep: float = 0.7, iters: int = 5) -> torch.Tensor:
    """T_src_tgt (B, 4, 4) = [R | 0] of a pair known to be a pure rotation: the rotation that maps the
    target's bearings onto the source's (the trimmed Kabsch fit of step 1), no translation. Under a
    pure rotation the flow is the homography K R K^-1 whatever the depth, so this R is exact for an
    exact flow (``loss.pure_rotation_pose``: the pairs the filter drops teach PoseNet the rotation)."""
    _, _, ok, _, _, rays_t, rays_s = _points(flow, K, valid, stride)
    unit = torch.nn.functional.normalize
    T = torch.eye(4, dtype=flow.dtype, device=flow.device).repeat(flow.shape[0], 1, 1)
    T[:, :3, :3] = _rotation(unit(rays_t, dim=-1), unit(rays_s, dim=-1), ok, keep, iters)
    return T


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
    rotation: torch.Tensor | None = None,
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
        huber_px: the Huber threshold of the epipolar fit's Sampson residuals and of the length's fit, pixels.
        length: without ``depth``, ``unit`` (a unit translation) or ``parallax`` (the translation in
            units of the mean inverse depth, from the flow the rotation leaves; no depth involved).
        rotation: optional (B, 3, 3) rotation to use as it is (steps 1 and the joint fit skipped): the
            translation given that rotation (scripts/translation_given_rotation.py).
    """
    B = flow.shape[0]
    K, q, ok, ys, xs, rays_t, rays_s = _points(flow, K, valid, stride)
    dt, dev = flow.dtype, flow.device
    bt = torch.nn.functional.normalize(rays_t, dim=-1)
    bs = torch.nn.functional.normalize(rays_s, dim=-1)

    if rotation is not None:
        if rotation.shape != (B, 3, 3):
            raise ValueError(f"rotation must be (B, 3, 3) = ({B}, 3, 3); got {tuple(rotation.shape)}")
        R, joint = rotation.to(dt), 0
    else:
        R = _rotation(bt, bs, ok, keep, iters)
    # Translation direction given R, then R and t together: Gauss-Newton on the epipolar residuals
    # r = t . (R b_t x b_s) over (dw, dt), R <- exp([dw]) R, t <- normalise(t + dt) (with dt . t = 0).
    # Rotation about an image axis and translation along the other move a narrow view's pixels alike
    # (the bas-relief ambiguity), so R and t are solved together, not in turn.
    c = torch.linalg.cross(bt @ R.transpose(1, 2), bs, dim=-1)
    w = ok.to(dt)
    for _ in range(iters):
        t = torch.linalg.eigh(torch.einsum("bn,bni,bnj->bij", w, c, c)).eigenvectors[..., 0]  # (B, 3)
        w = _trim((c @ t[..., None])[..., 0].abs(), ok, keep)
    f = torch.stack([K[:, 0, 0], K[:, 1, 1]], -1)
    R, t = _joint_fit(R, t, rays_t, rays_s, f, ok.to(dt), huber_px, joint)
    w = (ok & (_sampson(R, t, rays_t, rays_s, f)[0].abs() <= huber_px)).to(dt)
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
    T = torch.eye(4, dtype=dt, device=dev).repeat(B, 1, 1)
    T[:, :3, :3] = R
    T[:, :3, 3] = t
    if depth is not None:
        return flow_length(flow, K, depth, T, valid, stride, iters, huber_px)
    return T


@torch.no_grad()
def flow_length(flow: torch.Tensor, K: torch.Tensor, depth: torch.Tensor, T: torch.Tensor,
                valid: torch.Tensor | None = None, stride: int = 2, iters: int = 5,
                huber_px: float = 1.0) -> torch.Tensor:
    """``T`` (B, 4, 4) with its translation's length fitted to ``flow`` given ``depth`` (step 3 of the
    module docstring, in ``depth``'s units); its rotation and translation direction are kept, its
    length is not used (a zero translation stays zero). ``pose.flow_length: depth`` runs this at every
    step on each sample's cached rotation and direction, which need no depth."""
    B = flow.shape[0]
    if T.shape != (B, 4, 4):
        raise ValueError(f"T must be (B, 4, 4) = ({B}, 4, 4); got {tuple(T.shape)}")
    if depth.shape != (B, 1, *flow.shape[-2:]):
        raise ValueError(f"depth must be (B, 1, H, W) = ({B}, 1, {flow.shape[-2]}, {flow.shape[-1]}); "
                         f"got {tuple(depth.shape)}")
    K, q, ok, ys, xs, rays_t, _ = _points(flow, K, valid, stride)
    dt = flow.dtype
    R = T[:, :3, :3].to(dt)
    t = T[:, :3, 3].to(dt)
    t = t / t.norm(dim=1, keepdim=True).clamp_min(torch.finfo(dt).tiny)  # a zero translation stays zero
    X = depth.to(dt)[:, 0, ys, xs][..., None] * rays_t  # (B, N, 3)
    RX = X @ R.transpose(1, 2)
    Kt = (K @ t[..., None])[..., 0]  # (B, 3)
    s = torch.zeros(B, dtype=dt, device=flow.device)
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
    out = T.to(dt).clone()
    out[:, :3, 3] = t * s[:, None]
    return out
