"""Writers and helpers shared by the loader tests (test_loaders.py, test_loaders_public.py): PNG
writers, random images from one seeded generator, rotations and rigid transforms, block means."""
from __future__ import annotations

import cv2
import numpy as np

RNG = np.random.default_rng(0)


# ------------------------------------------------------------------------------------------------
# writers and helpers
# ------------------------------------------------------------------------------------------------


def write_rgb_png(path, img_u8):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), img_u8[..., ::-1])


def write_u16_png(path, arr):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), arr.astype(np.uint16))


def rand_rgb(h, w):
    return RNG.integers(0, 256, (h, w, 3), dtype=np.uint8)


def rot(axis, deg):
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def rigid(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def block_mean(img, f):
    """Mean over f x f blocks: what an area resize by 1/f must give (an independent definition)."""
    h, w = img.shape[0] // f, img.shape[1] // f
    return img[: h * f, : w * f].reshape(h, f, w, f, *img.shape[2:]).mean(axis=(1, 3))


def truncate(path, keep=0.5):
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])
