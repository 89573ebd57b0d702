"""Rigid transforms: axis-angle pose vectors <-> 4x4 matrices, and the pose error of a prediction.

Conventions: ``T_src_tgt`` (..., 4, 4) maps target-camera points to source-camera points,
``X_src = R X_tgt + t``. An axis-angle vector ``w`` (..., 3) is the rotation by angle ``|w|`` about
``w / |w|`` (right-handed), i.e. ``R = exp([w]_x)``.
"""
from __future__ import annotations

import math

import torch

__all__ = ["skew", "axis_angle_to_matrix", "matrix_to_axis_angle", "pose_vec_to_mat", "mat_to_pose_vec",
           "projection_jacobian", "relative_pose_error"]

# Below this angle (radians) the Rodrigues coefficients use their Taylor series: sin(t)/t and
# (1 - cos t)/t^2 lose precision and their autograd gradients become 0/0 at t = 0. Series truncated
# after the t^6 term are exact to ~3e-14 (relative) at t = 0.1.
_SERIES_ANGLE = 0.1


def _check_last(name: str, t, size: int, rank_extra: int = 0) -> None:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.ndim < 1 + rank_extra or t.shape[-1] != size or (rank_extra and t.shape[-2] != size):
        want = f"(..., {size}, {size})" if rank_extra else f"(..., {size})"
        raise ValueError(f"{name} must have shape {want}, got shape {tuple(t.shape)}, dtype {t.dtype}")
    if not t.is_floating_point():
        raise TypeError(f"{name} must be a float tensor, got dtype {t.dtype}")


def skew(v: torch.Tensor) -> torch.Tensor:
    """The cross-product matrix [v]_x (..., 3, 3) of v (..., 3): [v]_x u = v x u."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], -1).reshape(*v.shape[:-1], 3, 3)


def projection_jacobian(Xs: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """d q / d(w, v) (B, N, 2, 6) of the pixels q = pi(K X') of camera points ``Xs`` (B, N, 3) under a left
    increment X' <- exp([w, v]) X' at zero: dq/dX' [-[X']_x | I], dq/dX' = (K[:2] - q K[2]) / z for
    intrinsics ``K`` (B, 3, 3) whose last row is [0, 0, 1]; z clamped at 1e-3 as the Gauss-Newton fits do."""
    z = Xs[..., 2].clamp_min(1e-3)[..., None, None]
    q = Xs @ K[:, :2, :].transpose(1, 2) / z[..., 0]  # (B, N, 2)
    dq = (K[:, None, :2, :] - q[..., None] * K[:, None, 2:3, :]) / z  # (B, N, 2, 3)
    eye = torch.eye(3, dtype=Xs.dtype, device=Xs.device).expand(*Xs.shape[:-1], 3, 3)
    return dq @ torch.cat([-skew(Xs), eye], -1)


def axis_angle_to_matrix(axisangle: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula R = I + (sin t / t) K + ((1 - cos t) / t^2) K^2, K = [w]_x, t = |w|.

    Differentiable everywhere, including w = 0 (Taylor series below t = 0.1).

    Args:
        axisangle: (..., 3).

    Returns:
        R: (..., 3, 3) rotation matrices.
    """
    _check_last("axisangle", axisangle, 3)
    t2 = (axisangle * axisangle).sum(-1)
    small = t2 < _SERIES_ANGLE**2
    t = torch.sqrt(torch.where(small, torch.ones_like(t2), t2))  # never sqrt(0): finite gradients
    half = 0.5 * t
    a_big = torch.sin(t) / t
    b_big = 2 * (torch.sin(half) / t) ** 2  # (1 - cos t)/t^2 without the cancellation of 1 - cos t
    a_small = 1 - t2 / 6 * (1 - t2 / 20 * (1 - t2 / 42))
    b_small = 0.5 - t2 / 24 * (1 - t2 / 30 * (1 - t2 / 56))
    a = torch.where(small, a_small, a_big)[..., None, None]
    b = torch.where(small, b_small, b_big)[..., None, None]
    K = skew(axisangle)
    eye = torch.eye(3, dtype=axisangle.dtype, device=axisangle.device)
    return eye + a * K + b * (K @ K)


def matrix_to_axis_angle(R: torch.Tensor) -> torch.Tensor:
    """The axis-angle vector w (..., 3), |w| in [0, pi], of rotation matrices R (..., 3, 3).

    t = atan2(|v|, (tr R - 1) / 2) with v = vee(R - R^T) / 2 = sin(t) * axis; w = v * t / sin t.
    Near t = pi (where v vanishes) the axis comes from the symmetric part instead,
    (R + R^T)/2 - cos(t) I = (1 - cos t) axis axis^T, its sign from v.
    """
    _check_last("R", R, 3, rank_extra=1)
    v = 0.5 * torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    s = v.norm(dim=-1)
    c = 0.5 * (R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1)
    t = torch.atan2(s, c)
    small = t < _SERIES_ANGLE
    t2 = t * t
    # t / sin t; the series branch also covers s = 0 at t = 0.
    ratio = torch.where(small, 1 + t2 / 6 * (1 + 7 * t2 / 60), t / torch.where(small, torch.ones_like(s), s))
    w_regular = v * ratio[..., None]
    # Near pi: the column of the symmetric part with the largest diagonal is the best-conditioned.
    S = 0.5 * (R + R.transpose(-1, -2)) - c[..., None, None] * torch.eye(3, dtype=R.dtype, device=R.device)
    i = S.diagonal(dim1=-2, dim2=-1).argmax(-1)
    col = torch.gather(S, -1, i[..., None, None].expand(*S.shape[:-1], 1)).squeeze(-1)
    axis = col / col.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    sign = torch.where((axis * v).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(R.dtype)
    w_pi = axis * sign * t[..., None]
    return torch.where((c < 0)[..., None], w_pi, w_regular)


def pose_vec_to_mat(axisangle: torch.Tensor, translation: torch.Tensor) -> torch.Tensor:
    """T = [[R(axisangle), translation], [0, 0, 0, 1]].

    Args:
        axisangle: (..., 3) rotation as axis-angle (radians).
        translation: (..., 3).

    Returns:
        T: (..., 4, 4), e.g. ``T_src_tgt`` for a PoseNet output.
    """
    _check_last("translation", translation, 3)
    R = axis_angle_to_matrix(axisangle)
    if translation.shape != axisangle.shape:
        raise ValueError(
            f"translation must have the shape of axisangle {tuple(axisangle.shape)}, got {tuple(translation.shape)}"
        )
    top = torch.cat([R, translation[..., None]], -1)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1
    return torch.cat([top, bottom], -2)


def mat_to_pose_vec(T: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Inverse of :func:`pose_vec_to_mat`: T (..., 4, 4) -> (axisangle (..., 3), translation (..., 3))."""
    _check_last("T", T, 4, rank_extra=1)
    return matrix_to_axis_angle(T[..., :3, :3]), T[..., :3, 3]


def relative_pose_error(T_pred: torch.Tensor, T_gt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Translation and rotation error of a predicted relative pose.

    E = T_gt^-1 T_pred; trans_err = |t_E| = |t_pred - t_gt|; rot_err = angle of R_E in degrees,
    atan2(|vee(R_E - R_E^T)| / 2, (tr R_E - 1) / 2) (stable at 0 and 180 degrees). No scale alignment:
    align a monocular prediction's translation before calling this if the scales differ.

    Args:
        T_pred, T_gt: (..., 4, 4) rigid transforms in the same frame convention.

    Returns:
        trans_err (...), rot_err_deg (...).
    """
    _check_last("T_pred", T_pred, 4, rank_extra=1)
    _check_last("T_gt", T_gt, 4, rank_extra=1)
    R_err = T_gt[..., :3, :3].transpose(-1, -2) @ T_pred[..., :3, :3]
    trans_err = (T_pred[..., :3, 3] - T_gt[..., :3, 3]).norm(dim=-1)
    v = torch.stack(
        [R_err[..., 2, 1] - R_err[..., 1, 2], R_err[..., 0, 2] - R_err[..., 2, 0], R_err[..., 1, 0] - R_err[..., 0, 1]],
        -1,
    )
    c = 0.5 * (R_err.diagonal(dim1=-2, dim2=-1).sum(-1) - 1)
    rot_err = torch.atan2(0.5 * v.norm(dim=-1), c) * (180.0 / math.pi)
    return trans_err, rot_err
