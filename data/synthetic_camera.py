"""The synthetic set's cameras: NYU-like intrinsics and handheld trajectories with pure-rotation segments.

A handheld camera moves along a smooth random path, turning all the time, and stops now and then to
pan in place (pure-rotation segments, camera centre fixed). Adjacent frames move by about 3-6 cm and
1-4 degrees, like NYU's +-10-frame pairs. Cameras follow OpenCV (x right, y down, z forward) in a
world with z up.
"""
from __future__ import annotations

import math

import numpy as np

from data.synthetic_scene import Room

# Camera: NYU Kinect's field of view (fx 518.86 at 640 px, about 63 x 49 degrees).
FOCAL_PER_WIDTH = 518.8579 / 640.0
# Motion per adjacent frame, in metres and degrees.
STEP_M = (0.03, 0.06)
YAW_RATE_DEG = (3.0, 4.5)
PURE_PAIR_FRACTION = (0.28, 0.38)
# Camera heights in metres (the distance from the walls is the room's, WALL_MARGIN_M).
CAMERA_HEIGHT_M = (1.3, 1.6)


def _smooth(rng: np.random.Generator, n: int, periods=(15.0, 60.0), terms: int = 3) -> np.ndarray:
    """A smooth random signal over frames 0..n-1 reaching +-1: a few sines with random periods."""
    k = np.arange(max(n, 2))
    amp = rng.uniform(0.3, 1.0, terms)
    per = rng.uniform(*periods, terms)
    ph = rng.uniform(0, 2 * np.pi, terms)
    wave = (amp[:, None] * np.sin(2 * np.pi * k[None] / per[:, None] + ph[:, None])).sum(0)
    return (wave / np.abs(wave).max())[:n]


def make_segments(rng: np.random.Generator, n_frames: int) -> list[tuple[int, int, str]]:
    """Alternating general / pure-rotation segments covering frames 0..n_frames-1.

    About 28-38 % of the adjacent pairs fall inside pure-rotation segments (at least 2 pairs per
    segment, one segment per ~35 pairs); general segments between them are at least 2 frames long
    and the sequence starts with one.
    """
    n_pairs = n_frames - 1
    n_pure = max(2, int(round(rng.uniform(*PURE_PAIR_FRACTION) * n_pairs)))
    m = max(1, min(int(round(n_pairs / 35)), n_pure // 2))
    while m > 1 and n_frames - (n_pure + m) < 1 + 2 * (m - 1):
        m -= 1
    if n_frames - (n_pure + m) < 1:
        raise ValueError(f"n_frames = {n_frames} is too short for a pure-rotation segment (need >= 4)")
    pure = 2 + rng.multinomial(n_pure - 2 * m, np.ones(m) / m)  # pairs per pure segment
    spare = n_frames - int((pure + 1).sum())  # frames left to general segments
    gaps = np.array([1] + [2] * (m - 1) + [0])
    gaps += rng.multinomial(spare - int(gaps.sum()), np.ones(m + 1) / (m + 1))
    segments, f = [], 0
    for i in range(m + 1):
        if gaps[i]:
            segments.append((f, f + int(gaps[i]) - 1, "general"))
            f += int(gaps[i])
        if i < m:
            segments.append((f, f + int(pure[i]), "pure_rotation"))
            f += int(pure[i]) + 1
    assert f == n_frames
    return segments


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


# Camera looking along world +x with world z up: x_cam = -y_world, y_cam = -z_world, z_cam = +x_world.
_R_LEVEL = np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])


def make_trajectory(rng: np.random.Generator, room: Room, n_frames: int):
    """Camera-to-world poses (N, 4, 4) and the segment list of one handheld sequence.

    The camera centre runs along a smooth closed random curve inside the room's free box, by 3-6 cm
    a frame in general segments and not at all in pure-rotation segments. The heading turns by a
    smooth random 1-3 deg a frame, panning harder inside pure-rotation segments; the pitch (mostly
    looking down a little) and roll wander slowly. R_wc = Rz(yaw) R_level Rx(pitch) Rz(roll).
    """
    segments = make_segments(rng, n_frames)
    moving = np.ones(n_frames - 1, bool)  # pair k -> k + 1 translates
    pan = np.zeros(n_frames)
    for first, last, kind in segments:
        if kind == "pure_rotation":
            moving[first:last] = False
            k = np.arange(first, last + 1)
            pan[k] = rng.choice([-1.0, 1.0]) * np.sin(np.pi * (k - first + 0.5) / (last - first + 1))

    steps = rng.uniform(*STEP_M) * (1 + 0.25 * _smooth(rng, n_frames - 1)) * moving
    travelled = np.concatenate([[0.0], np.cumsum(steps)])
    # A closed loop around the free box's centre: radius r(theta) = 1 + small harmonics, so the path
    # never stops or reverses (|dq/dtheta| >= r > 0), scaled into the box.
    theta = np.linspace(0, 2 * np.pi, 4001) * rng.choice([-1.0, 1.0])
    harm = rng.uniform(0, 0.15, 2)
    r = 1 + sum(a * np.cos((k + 2) * theta + rng.uniform(0, 2 * np.pi)) for k, a in enumerate(harm))
    r /= 1 + harm.sum()
    centre = (room.free_lo + room.free_hi) / 2
    half = (room.free_hi - room.free_lo) / 2 * rng.uniform(0.6, 1.0)
    curve = centre + half * r[:, None] * np.stack([np.cos(theta), np.sin(theta)], -1)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(curve, axis=0), axis=1))])
    start = rng.uniform(0, arc[-1])
    pos = (start + travelled) % arc[-1]
    xy = np.stack([np.interp(pos, arc, curve[:, i]) for i in range(2)], -1)
    z0 = rng.uniform(*CAMERA_HEIGHT_M)
    z = np.clip(z0 + 0.08 * np.sin(2 * np.pi * travelled / rng.uniform(1.5, 3.0) + rng.uniform(0, 6.3)),
                *CAMERA_HEIGHT_M)

    # tanh keeps the turn rate near its maximum most of the time and reverses it smoothly.
    rate = np.radians(rng.uniform(*YAW_RATE_DEG)) * (0.8 * np.tanh(2.5 * _smooth(rng, n_frames)) + 0.5 * pan)
    yaw = rng.uniform(0, 2 * np.pi) + np.concatenate([[0.0], np.cumsum(rate[:-1])])
    pitch = np.radians(rng.uniform(-15, -5) + 8 * _smooth(rng, n_frames, (20, 60)))
    roll = np.radians(3 * _smooth(rng, n_frames, (30, 90)))

    T = np.tile(np.eye(4), (n_frames, 1, 1))
    for k in range(n_frames):
        T[k, :3, :3] = _rot_z(yaw[k]) @ _R_LEVEL @ _rot_x(pitch[k]) @ _rot_z(roll[k])
        T[k, :3, 3] = (xy[k, 0], xy[k, 1], z[k])
    return T, segments


def intrinsics(height: int, width: int) -> np.ndarray:
    """NYU's field of view at (height, width), principal point at the image centre."""
    f = FOCAL_PER_WIDTH * width
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
