"""Pinhole-camera Warp device functions shared by the geometry ops (:mod:`kernels.geometry`,
:mod:`kernels.normals`): a (B, 3, 3) matrix as a Warp 3x3, the pixel ray K^-1 [x, y, 1]^T and the
backprojected point depth(p) K^-1 [x, y, 1]^T.
"""
from __future__ import annotations

from ._warp import wp


@wp.func
def load_mat33(M: wp.array3d(dtype=wp.Float), b: int):
    return wp.matrix(
        M[b, 0, 0], M[b, 0, 1], M[b, 0, 2],
        M[b, 1, 0], M[b, 1, 1], M[b, 1, 2],
        M[b, 2, 0], M[b, 2, 1], M[b, 2, 2],
        shape=(3, 3),
    )  # fmt: skip


@wp.func
def pixel_ray(K_inv: wp.array3d(dtype=wp.Float), b: int, y: int, x: int):
    """K_inv [x, y, 1]^T."""
    one = K_inv.dtype(1.0)
    return load_mat33(K_inv, b) @ wp.vector(K_inv.dtype(x), K_inv.dtype(y), one)


@wp.func
def point_at(depth: wp.array4d(dtype=wp.Float), K_inv: wp.array3d(dtype=wp.Float), b: int, y: int, x: int):
    return depth[b, 0, y, x] * pixel_ray(K_inv, b, y, x)
