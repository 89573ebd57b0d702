"""The synthetic set's scenes: procedural furnished rooms as triangles, materials and lights.

A room (:func:`make_room`) is 4-6.5 m wide and 2.5-3 m high: plainly painted walls, floor and
ceiling, furniture-like boxes (cabinets, shelves, sofas, tables) and wall / floor panels (posters,
doors, rugs) with procedural textures, lit by ambient light, one distant light and 1-3 point lights
under the ceiling. The world has z up and its origin at a floor corner. Rendering is
:mod:`data.synthetic_render`'s job; this module is NumPy only.
"""
from __future__ import annotations

import colorsys
from dataclasses import dataclass

import numpy as np

# Where the camera may be: this far from the walls (furniture is at most 0.8 m deep).
WALL_MARGIN_M = 1.2

# Material kinds (the renderer's albedo function, data.synthetic_render._albedo, dispatches on
# them; Warp reads these module-level ints as compile-time constants, as wp.constant would give).
PLAIN, CHECKER, WOOD, FABRIC, POSTER = range(5)


@dataclass
class Room:
    """A room's triangles, materials and lights (NumPy), and the box the camera may move in.

    face_frame (F, 4, 3): per triangle the texture origin, the unit texture axes u and v, and the
    unit normal. Materials are rows of mat_kind (M,), mat_c0 / mat_c1 (M, 3) colours, mat_prm
    (M, 4) kind-specific parameters and mat_seed (M,).
    """

    size: np.ndarray  # (3,) x, y, z extent in metres
    points: np.ndarray  # (V, 3) float32
    indices: np.ndarray  # (F * 3,) int32
    face_mat: np.ndarray  # (F,) int32
    face_frame: np.ndarray  # (F, 4, 3) float32
    mat_kind: np.ndarray
    mat_c0: np.ndarray
    mat_c1: np.ndarray
    mat_prm: np.ndarray
    mat_seed: np.ndarray
    light_pos: np.ndarray  # (L, 3)
    light_rgb: np.ndarray  # (L, 3)
    ambient: np.ndarray  # (3,)
    falloff: float
    sun_dir: np.ndarray  # (3,) unit vector towards a distant light (shades each plane uniformly)
    sun_rgb: np.ndarray  # (3,)
    free_lo: np.ndarray  # (2,) x, y lower corner of the camera's region
    free_hi: np.ndarray  # (2,)


class RoomBuilder:
    """Collects quads and boxes with their materials into a :class:`Room` (see :func:`make_room`)."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.points, self.tris, self.face_mat, self.frames = [], [], [], []
        self.materials = []  # (kind, c0, c1, prm, seed)

    def material(self, kind: int, c0, c1=(0.0, 0.0, 0.0), prm=(0.0, 0.0, 0.0, 0.0)) -> int:
        """A new material (kind PLAIN / CHECKER / WOOD / FABRIC / POSTER, see ``_albedo``); its index."""
        self.materials.append((kind, c0, c1, prm, int(self.rng.integers(0, 2**30))))
        return len(self.materials) - 1

    def quad(self, o, a, b, mat: int) -> None:
        """The parallelogram o, o + a, o + a + b, o + b; texture u along a, v along b (metres)."""
        o, a, b = (np.asarray(t, np.float64) for t in (o, a, b))
        base = len(self.points)
        self.points += [o, o + a, o + a + b, o + b]
        self.tris += [(base, base + 1, base + 2), (base, base + 2, base + 3)]
        n = np.cross(a, b)
        frame = np.stack([o, a / np.linalg.norm(a), b / np.linalg.norm(b), n / np.linalg.norm(n)])
        self.frames += [frame, frame]
        self.face_mat += [mat, mat]

    def box(self, lo, hi, mat: int, bottom: bool = False) -> None:
        """An axis-aligned box; side textures run horizontally (u) and up (v)."""
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        dx, dy, dz = hi - lo
        ex, ey, ez = np.eye(3)
        self.quad(lo, ex * dx, ez * dz, mat)  # y = lo
        self.quad(lo + ey * dy, ex * dx, ez * dz, mat)  # y = hi
        self.quad(lo, ey * dy, ez * dz, mat)  # x = lo
        self.quad(lo + ex * dx, ey * dy, ez * dz, mat)  # x = hi
        self.quad(lo + ez * dz, ex * dx, ey * dy, mat)  # top
        if bottom:
            self.quad(lo, ex * dx, ey * dy, mat)

    def build(self, **rest) -> Room:
        kinds, c0, c1, prm, seeds = zip(*self.materials)
        return Room(
            points=np.asarray(self.points, np.float32),
            indices=np.asarray(self.tris, np.int32).reshape(-1),
            face_mat=np.asarray(self.face_mat, np.int32),
            face_frame=np.asarray(self.frames, np.float32),
            mat_kind=np.asarray(kinds, np.int32),
            mat_c0=np.asarray(c0, np.float32),
            mat_c1=np.asarray(c1, np.float32),
            mat_prm=np.asarray(prm, np.float32),
            mat_seed=np.asarray(seeds, np.int32),
            **rest,
        )


def _colour(rng: np.random.Generator, sat: tuple[float, float], val: tuple[float, float], hue=None) -> tuple:
    h = rng.uniform() if hue is None else hue
    return colorsys.hsv_to_rgb(h, rng.uniform(*sat), rng.uniform(*val))


def _wood(b: RoomBuilder, rng: np.random.Generator, contrast: float = 1.0) -> int:
    hue = rng.uniform(0.05, 0.11)
    light = np.array(_colour(rng, (0.35, 0.6), (0.55, 0.8), hue))
    dark = light * (1 - 0.35 * contrast)
    return b.material(WOOD, tuple(light), tuple(dark), (rng.uniform(0.1, 0.2), rng.uniform(8, 20), 0, 0))


def _fabric(b: RoomBuilder, rng: np.random.Generator) -> int:
    c0 = np.array(_colour(rng, (0.2, 0.6), (0.35, 0.75)))
    return b.material(FABRIC, tuple(c0), tuple(c0 * rng.uniform(0.6, 0.85)), (rng.uniform(20, 40), 0, 0, 0))


def _textured(b: RoomBuilder, rng: np.random.Generator) -> int:
    r = rng.uniform()
    if r < 0.5:
        return _wood(b, rng)
    if r < 0.8:
        return _fabric(b, rng)
    return b.material(PLAIN, _colour(rng, (0.0, 0.3), (0.5, 0.9)))


def _place(rng: np.random.Generator, taken: list, length: float, width: float, tries: int = 20):
    """A start offset of an interval of ``width`` on [0.1, length - 0.1] that overlaps nothing in ``taken``."""
    for _ in range(tries):
        if width > length - 0.2:
            return None
        s = rng.uniform(0.1, length - 0.1 - width)
        if all(s + width + 0.1 <= a or s >= b + 0.1 for a, b in taken):
            taken.append((s, s + width))
            return s
    return None


def make_room(rng: np.random.Generator) -> Room:
    """A random furnished room (see the module docstring); all randomness comes from ``rng``."""
    b = RoomBuilder(rng)
    X, Y, Z = rng.uniform(4.0, 6.5), rng.uniform(4.0, 6.5), rng.uniform(2.5, 3.0)
    e = 0.02  # walls overlap at the corners so no ray escapes through a crack
    hue = rng.uniform()
    wall = b.material(PLAIN, _colour(rng, (0.03, 0.25), (0.6, 0.85), hue))
    accent = b.material(PLAIN, _colour(rng, (0.1, 0.4), (0.45, 0.8))) if rng.uniform() < 0.4 else wall
    ceiling = b.material(PLAIN, _colour(rng, (0.0, 0.06), (0.82, 0.92), hue))
    floor = (_wood(b, rng, contrast=0.25) if rng.uniform() < 0.4
             else b.material(PLAIN, _colour(rng, (0.05, 0.35), (0.3, 0.6))))
    b.quad((-e, -e, 0), (X + 2 * e, 0, 0), (0, Y + 2 * e, 0), floor)
    b.quad((-e, -e, Z), (X + 2 * e, 0, 0), (0, Y + 2 * e, 0), ceiling)
    # The walls, each as (origin at floor level, unit direction along the wall, inward normal, length).
    walls = [
        (np.array([0.0, 0, 0]), np.array([1.0, 0, 0]), np.array([0.0, 1, 0]), X),
        (np.array([X, 0, 0]), np.array([0.0, 1, 0]), np.array([-1.0, 0, 0]), Y),
        (np.array([X, Y, 0]), np.array([-1.0, 0, 0]), np.array([0.0, -1, 0]), X),
        (np.array([0.0, Y, 0]), np.array([0.0, -1, 0]), np.array([1.0, 0, 0]), Y),
    ]
    accent_wall = int(rng.integers(4))
    for k, (o, t, n, length) in enumerate(walls):
        b.quad(o - e * t + np.array([0, 0, -e]), t * (length + 2 * e), np.array([0, 0, Z + 2 * e]),
               accent if k == accent_wall else wall)

    # Furniture against the walls (at most 0.8 m deep, inside the camera's wall margin) and panels.
    door_wall = int(rng.integers(4)) if rng.uniform() < 0.6 else -1
    for k, (o, t, n, length) in enumerate(walls):
        low, high = [], []  # occupied intervals along the wall: floor-standing / hung
        if k == door_wall:
            s = _place(rng, low, length, 0.9)
            if s is not None:
                mat = _wood(b, rng) if rng.uniform() < 0.5 else b.material(PLAIN, _colour(rng, (0, 0.2), (0.5, 0.9)))
                b.quad(o + t * s + n * 0.02, t * 0.9, np.array([0, 0, 2.05]), mat)
                high.append((s, s + 0.9))
        for _ in range(int(rng.integers(1, 4))):
            kind = rng.choice(["cabinet", "shelf", "sofa"], p=[0.45, 0.3, 0.25])
            w = {"cabinet": rng.uniform(0.6, 1.4), "shelf": rng.uniform(0.6, 1.2), "sofa": rng.uniform(1.4, 2.2)}[kind]
            s = _place(rng, low, length, w)
            if s is None:
                continue
            d = {"cabinet": rng.uniform(0.35, 0.6), "shelf": rng.uniform(0.3, 0.45), "sofa": rng.uniform(0.7, 0.8)}[kind]
            h = {"cabinet": rng.uniform(0.5, 1.1), "shelf": rng.uniform(1.4, 2.1), "sofa": rng.uniform(0.4, 0.5)}[kind]
            mat = _fabric(b, rng) if kind == "sofa" else _textured(b, rng)
            c0, c1 = o + t * s, o + t * (s + w) + n * d + np.array([0, 0, h])
            b.box(np.minimum(c0, c1), np.maximum(c0, c1), mat)
            if kind == "sofa":  # the backrest
                c1 = o + t * (s + w) + n * 0.2 + np.array([0, 0, h + 0.35])
                b.box(np.minimum(c0, c1), np.maximum(c0, c1), mat)
            if kind == "shelf":
                high.append((s, s + w))
        for i in range(int(rng.integers(0, 4))):
            w = rng.uniform(0.4, 1.0)
            h = w * rng.uniform(0.8, 1.4)
            s = _place(rng, high, length, w)
            if s is None:
                continue
            if rng.uniform() < 0.25:
                mat = b.material(CHECKER, (0.9, 0.9, 0.9), (0.1, 0.1, 0.1), (w / int(rng.integers(5, 9)), 0, 0, 0))
            else:
                mat = b.material(POSTER, _colour(rng, (0, 0.1), (0.85, 0.95)), _colour(rng, (0.5, 1), (0.3, 0.9)),
                                 (w, h, 0.05 * w, int(rng.integers(2, 5))))
            base = rng.uniform(1.0, max(1.0, min(1.9 - 0.5 * h, Z - 0.1 - h)))  # below the ceiling
            b.quad(o + t * s + n * (0.01 + 0.004 * i) + np.array([0, 0, base]), t * w, np.array([0, 0, h]), mat)

    lo = np.array([WALL_MARGIN_M, WALL_MARGIN_M])
    hi = np.array([X - WALL_MARGIN_M, Y - WALL_MARGIN_M])
    if rng.uniform() < 0.5:  # a rug
        w, d = rng.uniform(1.2, 2.4), rng.uniform(0.8, 1.8)
        c = rng.uniform(lo, hi)
        mat = (_fabric(b, rng) if rng.uniform() < 0.6
               else b.material(CHECKER, _colour(rng, (0.1, 0.5), (0.5, 0.8)), _colour(rng, (0.1, 0.5), (0.2, 0.45)),
                               (rng.uniform(0.15, 0.3), 0, 0, 0)))
        b.quad((c[0] - w / 2, c[1] - d / 2, 0.005), (w, 0, 0), (0, d, 0), mat)
    if rng.uniform() < 0.5:  # a table below the camera's lowest height
        w, d, h = rng.uniform(0.8, 1.4), rng.uniform(0.6, 0.9), rng.uniform(0.45, 0.75)
        c = rng.uniform(lo, hi)
        mat = _textured(b, rng)
        b.box((c[0] - w / 2, c[1] - d / 2, h - 0.04), (c[0] + w / 2, c[1] + d / 2, h), mat, bottom=True)
        for sx in (-1, 1):
            for sy in (-1, 1):
                lx, ly = c[0] + sx * (w / 2 - 0.06), c[1] + sy * (d / 2 - 0.06)
                b.box((lx - 0.025, ly - 0.025, 0), (lx + 0.025, ly + 0.025, h - 0.04), mat)

    # Mostly ambient and distant light, which shade every plane uniformly; the point lights add
    # gentle gradients (strong ones would make the walls textured at low resolution).
    n_lights = int(rng.integers(1, 4))
    light_pos = np.stack([rng.uniform([0.3 * X, 0.3 * Y, Z - 0.6], [0.7 * X, 0.7 * Y, Z - 0.35])
                          for _ in range(n_lights)])
    warm = np.array([1.0, rng.uniform(0.92, 1.0), rng.uniform(0.8, 0.95)])
    light_rgb = np.stack([warm * rng.uniform(0.4, 0.7) / n_lights for _ in range(n_lights)])
    azimuth, elevation = rng.uniform(0, 2 * np.pi), rng.uniform(np.radians(25), np.radians(60))
    sun_dir = np.array([np.cos(azimuth) * np.cos(elevation), np.sin(azimuth) * np.cos(elevation), np.sin(elevation)])
    return b.build(
        size=np.array([X, Y, Z]),
        light_pos=light_pos.astype(np.float32),
        light_rgb=light_rgb.astype(np.float32),
        ambient=(warm * rng.uniform(0.35, 0.45)).astype(np.float32),
        falloff=float(rng.uniform(3.0, 5.0)),
        sun_dir=sun_dir.astype(np.float32),
        sun_rgb=(np.array([0.95, 0.97, 1.0]) * rng.uniform(0.35, 0.5)).astype(np.float32),
        free_lo=lo,
        free_hi=hi,
    )
