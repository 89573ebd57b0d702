"""Camera poses and intrinsics as the loaders read them: checks, relative poses and matrix files.

Poses are camera-to-world (4, 4) ``T_wc`` (OpenCV cameras: x right, y down, z forward); the
relative pose of a pair is ``T_src_tgt = inv(T_wc_src) @ T_wc_tgt``. A check names the file or
line it came from.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np


def relative_pose(T_wc_src: np.ndarray, T_wc_tgt: np.ndarray) -> np.ndarray:
    """T_src_tgt = inv(T_wc_src) @ T_wc_tgt for camera-to-world poses (4, 4): X_src = T_src_tgt X_tgt."""
    return np.linalg.inv(T_wc_src) @ T_wc_tgt


def check_pose(T: np.ndarray, where: str, tol: float = 1e-3) -> np.ndarray:
    """A (4, 4) rigid transform, or ValueError naming ``where``: finite, last row 0 0 0 1, R orthonormal."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{where}: expected a 4x4 pose, got shape {T.shape}")
    if not np.isfinite(T).all():
        raise ValueError(f"{where}: pose has non-finite entries")
    if np.abs(T[3] - [0, 0, 0, 1]).max() > tol:
        raise ValueError(f"{where}: pose's last row is {T[3].tolist()}, expected [0, 0, 0, 1] (transposed?)")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > tol or np.linalg.det(R) < 0:
        raise ValueError(f"{where}: pose's rotation block is not a rotation (R^T R != I or det < 0)")
    return T


def check_intrinsics(K: np.ndarray, where: str) -> np.ndarray:
    """A (3, 3) pinhole matrix, or ValueError naming ``where``."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all():
        raise ValueError(f"{where}: expected a finite 3x3 intrinsics matrix, got shape {K.shape}")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or np.abs(K[2] - [0, 0, 1]).max() > 1e-9 or K[1, 0] != 0:
        raise ValueError(f"{where}: not a pinhole intrinsics matrix [[fx,s,cx],[0,fy,cy],[0,0,1]]: {K.tolist()}")
    return K


def read_matrix(path: Path, shape: tuple[int, int], layout: str) -> np.ndarray:
    """A whitespace-separated matrix file of ``shape`` (inf / nan allowed), or an error naming ``path``."""
    try:
        M = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path} is missing; expected {layout}") from None
    except ValueError as e:
        raise ValueError(f"{path}: not a {shape[0]}x{shape[1]} matrix of numbers ({e})") from None
    if M.shape != shape:
        raise ValueError(f"{path}: expected a {shape[0]}x{shape[1]} matrix, got shape {M.shape}")
    return M


def read_pose(path: Path, layout: str) -> np.ndarray | None:
    """A camera-to-world (4, 4) pose file; None where any entry is non-finite (ScanNet's -inf and
    3DMatch's inf / nan mark frames without a pose)."""
    T = read_matrix(path, (4, 4), layout)
    return check_pose(T, str(path)) if np.isfinite(T).all() else None
