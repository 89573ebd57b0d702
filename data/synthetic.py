"""The embedded synthetic indoor video set: procedural rooms ray-cast with NVIDIA Warp.

Each sequence is one procedural room (4-6.5 m wide, 2.5-3 m high): plainly painted walls, floor
and ceiling, furniture-like boxes (cabinets, shelves, sofas, tables) and wall / floor panels
(posters, doors, rugs) with procedural textures (wood, fabric noise, poster blocks, checker). It is
lit by ambient light, one distant light and 1-3 point lights under the ceiling, all fixed in the
world, with a Lambertian model (no shadows), so a surface point has the same colour in every frame
(brightness constancy); mild Gaussian sensor noise and 8-bit quantisation follow. A handheld camera moves along a smooth random path, turning
all the time, and stops now and then to pan in place (pure-rotation segments, camera centre fixed).
Adjacent frames move by about 3-6 cm and 1-4 degrees, like NYU's +-10-frame pairs, so training on
this set uses source offsets +-1.

Commands::

    python -m data.synthetic --preset quick --seed 0 --out /tmp/synth_quick [--device cuda]
    python -m data.synthetic preview --data /tmp/synth_quick --out preview.png

On-disk format (also in ``data/README.md``), ``OUT/``:

    meta.json              {"format_version", "generator", "preset", "seed", "device", "height",
                            "width", "n_sequences", "n_frames", "supersample", "splits"}
    splits.txt             lines "<sequence> train|val"
    seq_000/
        rgb/000000.png     8-bit RGB
        depth/000000.png   uint16 millimetres of camera-frame z (not ray length), 0 = invalid
        poses.txt          one line per frame: the 16 numbers of the 4x4 camera-to-world matrix
                           T_wc, row-major (x_world = T_wc @ x_cam)
        intrinsics.txt     the 3x3 K (pixels; pixel centres at integer coordinates)
        segments.txt       lines "first_frame last_frame kind" (inclusive), kind in
                           {general, pure_rotation}; they cover all frames in order

Cameras follow OpenCV (x right, y down, z forward); the world has z up and its origin at a floor
corner of the room. A pair of frames (i, j) is a pure rotation exactly when both lie in the same
``pure_rotation`` segment (:func:`pair_kind`).

Determinism: the same preset, seed and device give byte-identical files (NumPy generators seeded
from (seed, sequence index); Warp kernels are deterministic). CPU and CUDA renders may differ in the
last bit of a few pixels. ``meta.json`` is written last, into a temporary folder renamed to
``OUT`` at the end, so its presence means the set is complete.
"""
from __future__ import annotations

import colorsys
import json
import logging
import math
import os
import shutil
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from cli import ArgumentParser, UserError, blame_user, entry_point
from kernels._warp import wp

log = logging.getLogger(__name__)

__all__ = [
    "FORMAT_VERSION",
    "Preset",
    "PRESETS",
    "generate",
    "gt_flow",
    "load_sequence",
    "read_rgb",
    "read_depth",
    "read_splits",
    "pair_kind",
    "preview",
    "main",
]

FORMAT_VERSION = 1
SEGMENT_KINDS = ("general", "pure_rotation")


@dataclass(frozen=True)
class Preset:
    """A synthetic set's size. The last ``n_val`` sequences form the validation split."""

    height: int
    width: int
    n_sequences: int
    n_frames: int
    n_val: int
    supersample: int = 2  # rays per pixel side for the colour (2 -> 2x2 anti-aliasing)


PRESETS: dict[str, Preset] = {
    # tests: ~1-2 s on 2 CPU cores after Warp's kernel cache is warm
    "tiny": Preset(height=48, width=64, n_sequences=2, n_frames=10, n_val=1),
    # the CPU main job: 320 frames at 96x128
    "quick": Preset(height=96, width=128, n_sequences=8, n_frames=40, n_val=2),
    # GPU training at the paper's 192x256: 7200 frames, render with device="cuda"
    "full": Preset(height=192, width=256, n_sequences=48, n_frames=150, n_val=6),
    # a smaller GPU set at 192x256 (1920 frames) for runs that must fit a short GPU lease
    "medium": Preset(height=192, width=256, n_sequences=24, n_frames=80, n_val=4),
}

# Camera: NYU Kinect's field of view (fx 518.86 at 640 px, about 63 x 49 degrees).
FOCAL_PER_WIDTH = 518.8579 / 640.0
# Motion per adjacent frame, in metres and degrees.
STEP_M = (0.03, 0.06)
YAW_RATE_DEG = (3.0, 4.5)
PURE_PAIR_FRACTION = (0.28, 0.38)
# Where the camera may be: this far from the walls (furniture is at most 0.8 m deep), at these heights.
WALL_MARGIN_M = 1.2
CAMERA_HEIGHT_M = (1.3, 1.6)
NOISE_SIGMA = 2.0 / 255.0

# Material kinds (the renderer's albedo function dispatches on them).
PLAIN, CHECKER, WOOD, FABRIC, POSTER = (wp.constant(i) for i in range(5))


# ----------------------------------------------------------------------------------------------
# Warp renderer


@wp.func
def _albedo(kind: int, c0: wp.vec3, c1: wp.vec3, prm: wp.vec4, seed: int, u: float, v: float):
    """The colour of material ``kind`` at texture coordinates (u, v), metres along the face's axes."""
    if kind == CHECKER:  # squares of side prm[0]
        parity = wp.abs(int(wp.floor(u / prm[0])) + int(wp.floor(v / prm[0]))) % 2
        if parity == 0:
            return c0
        return c1
    if kind == WOOD:  # planks of width prm[0] along u, grain rings of frequency prm[1]
        plank = int(wp.floor(v / prm[0]))
        st = wp.rand_init(seed, plank + 1000)
        tone = wp.randf(st)
        shift = wp.randf(st) * 50.0
        nst = wp.rand_init(seed)
        bend = wp.noise(nst, wp.vec2(u * 0.6 + shift, v * 3.0))
        ring = 0.5 + 0.5 * wp.sin((v * prm[1] + 2.5 * bend) * 6.2831853)
        col = wp.lerp(c0, c1, ring * ring) * (0.85 + 0.3 * tone)
        across = v / prm[0] - wp.floor(v / prm[0])
        if across < 0.04:
            col = col * 0.6
        return col
    if kind == FABRIC:  # two octaves of Perlin noise, fine frequency prm[0] per metre
        nst = wp.rand_init(seed)
        fine = wp.noise(nst, wp.vec2(u * prm[0], v * prm[0]))
        coarse = wp.noise(nst, wp.vec2(u * prm[0] * 0.15 + 17.0, v * prm[0] * 0.15 + 5.0))
        return wp.lerp(c0, c1, 0.5 + 0.5 * coarse) * (1.0 + 0.3 * fine)
    if kind == POSTER:  # frame c0 of width prm[2], a grid of prm[3] random blocks, a disc c1
        w = prm[0]
        h = prm[1]
        b = prm[2]
        if u < b or v < b or u > w - b or v > h - b:
            return c0
        n = prm[3]
        cell = (w - 2.0 * b) / n
        ix = int(wp.floor((u - b) / cell))
        iy = int(wp.floor((v - b) / cell))
        du = u - 0.5 * w
        dv = v - 0.45 * h
        if du * du + dv * dv < 0.06 * w * w:
            return c1
        st = wp.rand_init(seed, ix * 97 + iy)
        return wp.vec3(0.1 + 0.85 * wp.randf(st), 0.1 + 0.85 * wp.randf(st), 0.1 + 0.85 * wp.randf(st))
    return c0  # PLAIN paint


@wp.func
def _shade(
    mesh: wp.uint64,
    origin: wp.vec3,
    direction: wp.vec3,
    face_mat: wp.array(dtype=int),
    face_frame: wp.array2d(dtype=wp.vec3),
    mat_kind: wp.array(dtype=int),
    mat_c0: wp.array(dtype=wp.vec3),
    mat_c1: wp.array(dtype=wp.vec3),
    mat_prm: wp.array(dtype=wp.vec4),
    mat_seed: wp.array(dtype=int),
    light_pos: wp.array(dtype=wp.vec3),
    light_rgb: wp.array(dtype=wp.vec3),
    ambient: wp.vec3,
    falloff: float,
    sun_dir: wp.vec3,
    sun_rgb: wp.vec3,
):
    """Lambertian colour seen along a ray; black where it hits nothing.

    albedo * (ambient + S max(n.s, 0) + sum_k I_k max(n.l_k, 0) / (1 + (d_k / falloff)^2)), with
    the face normal n turned towards the ray's origin, s the unit direction to a distant light of
    colour S, and l_k the unit vector to point light k at distance d_k.
    """
    hit = wp.mesh_query_ray(mesh, origin, direction, 1.0e3)
    if not hit.result:
        return wp.vec3(0.0, 0.0, 0.0)
    p = origin + hit.t * direction
    f = hit.face
    o = face_frame[f, 0]
    n = face_frame[f, 3]
    if wp.dot(n, direction) > 0.0:
        n = -n
    m = face_mat[f]
    a = _albedo(mat_kind[m], mat_c0[m], mat_c1[m], mat_prm[m], mat_seed[m],
                wp.dot(p - o, face_frame[f, 1]), wp.dot(p - o, face_frame[f, 2]))
    light = ambient + sun_rgb * wp.max(wp.dot(n, sun_dir), 0.0)
    for k in range(light_pos.shape[0]):
        to_light = light_pos[k] - p
        d = wp.length(to_light)
        cos_in = wp.max(wp.dot(n, to_light) / d, 0.0)
        light = light + light_rgb[k] * (cos_in / (1.0 + (d / falloff) * (d / falloff)))
    return wp.cw_mul(a, light)


@wp.kernel(enable_backward=False)
def _render(
    mesh: wp.uint64,
    face_mat: wp.array(dtype=int),
    face_frame: wp.array2d(dtype=wp.vec3),
    mat_kind: wp.array(dtype=int),
    mat_c0: wp.array(dtype=wp.vec3),
    mat_c1: wp.array(dtype=wp.vec3),
    mat_prm: wp.array(dtype=wp.vec4),
    mat_seed: wp.array(dtype=int),
    light_pos: wp.array(dtype=wp.vec3),
    light_rgb: wp.array(dtype=wp.vec3),
    ambient: wp.vec3,
    falloff: float,
    sun_dir: wp.vec3,
    sun_rgb: wp.vec3,
    K_inv: wp.mat33,
    R_wc: wp.mat33,
    centre: wp.vec3,
    ss: int,
    # outputs
    rgb: wp.array3d(dtype=float),
    depth: wp.array2d(dtype=float),
):
    y, x = wp.tid()
    # K_inv [x, y, 1] has z = 1, so the ray parameter t of R_wc K_inv [x, y, 1] is the camera z.
    ray = R_wc * (K_inv * wp.vec3(float(x), float(y), 1.0))
    hit = wp.mesh_query_ray(mesh, centre, ray, 1.0e3)
    z = float(0.0)
    if hit.result:
        z = hit.t
    depth[y, x] = z
    col = wp.vec3(0.0, 0.0, 0.0)
    for sy in range(ss):
        for sx in range(ss):
            px = float(x) + (float(sx) + 0.5) / float(ss) - 0.5
            py = float(y) + (float(sy) + 0.5) / float(ss) - 0.5
            d = R_wc * (K_inv * wp.vec3(px, py, 1.0))
            col = col + _shade(mesh, centre, d, face_mat, face_frame, mat_kind, mat_c0, mat_c1, mat_prm,
                               mat_seed, light_pos, light_rgb, ambient, falloff, sun_dir, sun_rgb)
    col = col / float(ss * ss)
    for c in range(3):
        rgb[y, x, c] = col[c]


# ----------------------------------------------------------------------------------------------
# Procedural rooms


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


class Renderer:
    """Ray-casts one room with Warp: ``render(T_wc) -> (rgb (H, W, 3) float32 linear, depth (H, W))``.

    rgb is the supersampled, shaded colour before noise (may exceed 1); depth is camera z in metres
    of the ray through the pixel centre, 0 where a ray hits nothing.
    """

    def __init__(self, room: Room, K: np.ndarray, height: int, width: int, supersample: int = 2,
                 device: str = "cpu"):
        self.device, self.shape, self.ss = device, (height, width), supersample
        arr = lambda a, dt: wp.array(a, dtype=dt, device=device)  # noqa: E731
        self.mesh = wp.Mesh(points=arr(room.points, wp.vec3), indices=arr(room.indices, wp.int32))
        self.args = [
            self.mesh.id,
            arr(room.face_mat, wp.int32),
            arr(room.face_frame, wp.vec3),
            arr(room.mat_kind, wp.int32),
            arr(room.mat_c0, wp.vec3),
            arr(room.mat_c1, wp.vec3),
            arr(room.mat_prm, wp.vec4),
            arr(room.mat_seed, wp.int32),
            arr(room.light_pos, wp.vec3),
            arr(room.light_rgb, wp.vec3),
            wp.vec3(*room.ambient.tolist()),
            float(room.falloff),
            wp.vec3(*room.sun_dir.tolist()),
            wp.vec3(*room.sun_rgb.tolist()),
            wp.mat33(*np.linalg.inv(K).reshape(-1).tolist()),
        ]
        self.rgb = wp.zeros((height, width, 3), dtype=float, device=device)
        self.depth = wp.zeros((height, width), dtype=float, device=device)

    def render(self, T_wc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        args = self.args + [wp.mat33(*T_wc[:3, :3].reshape(-1).tolist()), wp.vec3(*T_wc[:3, 3].tolist()), self.ss]
        wp.launch(_render, dim=self.shape, inputs=args, outputs=[self.rgb, self.depth], device=self.device)
        return self.rgb.numpy().copy(), self.depth.numpy().copy()


# ----------------------------------------------------------------------------------------------
# Handheld trajectories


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


# ----------------------------------------------------------------------------------------------
# Generation


def _sensor(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Gaussian noise of sigma NOISE_SIGMA on [0, 1] intensities, then 8-bit quantisation."""
    noisy = rgb + rng.normal(0.0, NOISE_SIGMA, rgb.shape)
    return (np.clip(noisy, 0, 1) * 255 + 0.5).astype(np.uint8)


def _write_sequence(folder: Path, renderer: Renderer, K, poses, segments, rng, bar) -> None:
    (folder / "rgb").mkdir(parents=True)
    (folder / "depth").mkdir()
    for k, T_wc in enumerate(poses):
        rgb, depth = renderer.render(T_wc)
        _imwrite(folder / "rgb" / f"{k:06d}.png", cv2.cvtColor(_sensor(rgb, rng), cv2.COLOR_RGB2BGR))
        _imwrite(folder / "depth" / f"{k:06d}.png", np.clip(np.round(depth * 1000), 0, 65535).astype(np.uint16))
        bar.update(1)
    np.savetxt(folder / "poses.txt", poses.reshape(len(poses), 16), fmt="%.9f")
    np.savetxt(folder / "intrinsics.txt", K, fmt="%.6f")
    (folder / "segments.txt").write_text("".join(f"{a} {b} {kind}\n" for a, b, kind in segments))


def _imwrite(path: Path, image: np.ndarray) -> None:
    if not cv2.imwrite(str(path), image):
        raise OSError(f"could not write {path}")


def generate(preset: str, seed: int, out: str | Path, device: str = "cpu", progress: bool = True) -> Path:
    """Generate the synthetic set ``preset`` from ``seed`` into the folder ``out``.

    Args:
        preset: a key of :data:`PRESETS` ("tiny", "quick", "full", "medium").
        seed: any non-negative int; the same (preset, seed, device) gives byte-identical files.
        out: the folder to create. If it already holds a complete set of the same preset, seed and
            format version (its ``meta.json``), nothing is done; any other non-empty folder is an
            error.
        device: Warp device to render on ("cpu", "cuda", "cuda:0", ...).
        progress: show a progress bar over frames on stderr.

    Returns:
        ``Path(out)``.
    """
    from data.progress import progress as bar_type

    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    p = PRESETS[preset]
    out = Path(out)
    meta = {
        "format_version": FORMAT_VERSION,
        "generator": "movingindoor data.synthetic",
        "preset": preset,
        "seed": int(seed),
        "device": str(device),
        **{k: v for k, v in asdict(p).items() if k != "n_val"},
    }
    names = [f"seq_{i:03d}" for i in range(p.n_sequences)]
    splits = {n: ("val" if i >= p.n_sequences - p.n_val else "train") for i, n in enumerate(names)}
    meta["splits"] = {s: [n for n in names if splits[n] == s] for s in ("train", "val")}
    if (out / "meta.json").is_file():
        old = json.loads((out / "meta.json").read_text())
        same = all(old.get(k) == meta[k] for k in ("format_version", "preset", "seed", "height", "width"))
        if same:
            log.info("%s already holds the synthetic '%s' set, seed %d; not regenerated", out, preset, seed)
            return out
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"out = {out} exists and does not hold this set ({preset}, seed {seed}); "
                              "choose an empty or new folder")
    # One partial folder per process: two runs that need the same set at once both render it (the
    # same bytes), and the first rename wins (see the end).
    for stale in out.parent.glob(f".{out.name}.partial-*"):
        pid = stale.name.rsplit("-", 1)[-1]
        if pid.isdigit() and not _alive(int(pid)):
            shutil.rmtree(stale, ignore_errors=True)
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)

    K = intrinsics(p.height, p.width)
    bar = bar_type(desc=f"synthetic {preset}", total=p.n_sequences * p.n_frames, disable=not progress)
    for i, name in enumerate(names):
        room_rng, path_rng, noise_rng = (np.random.default_rng(s) for s in np.random.SeedSequence([seed, i]).spawn(3))
        room = make_room(room_rng)
        poses, segments = make_trajectory(path_rng, room, p.n_frames)
        renderer = Renderer(room, K, p.height, p.width, p.supersample, device)
        _write_sequence(tmp / name, renderer, K, poses, segments, noise_rng, bar)
    bar.close()
    (tmp / "splits.txt").write_text("".join(f"{n} {splits[n]}\n" for n in names))
    (tmp / "meta.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    try:
        if out.exists():
            out.rmdir()  # empty, checked above (fails if another process has just renamed its set here)
        tmp.rename(out)
    except OSError:
        if not (out / "meta.json").is_file():
            raise
        shutil.rmtree(tmp, ignore_errors=True)  # another process finished the same set first
        log.info("%s was written by another process meanwhile; using it", out)
        return out
    log.info("wrote %d sequences x %d frames at %dx%d to %s", p.n_sequences, p.n_frames, p.height, p.width, out)
    return out


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # it exists, owned by another user
    return True


# ----------------------------------------------------------------------------------------------
# Reading


def read_rgb(path: str | Path) -> np.ndarray:
    """An RGB uint8 (H, W, 3) image."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise OSError(f"cannot read image {path}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_depth(path: str | Path) -> np.ndarray:
    """A depth PNG (uint16 millimetres) as float32 metres (H, W), 0 = invalid."""
    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if d is None or d.dtype != np.uint16 or d.ndim != 2:
        raise OSError(f"cannot read {path} as a uint16 single-channel depth PNG")
    return d.astype(np.float32) / 1000.0


def read_splits(root: str | Path) -> dict[str, list[str]]:
    """``ROOT/splits.txt`` as {"train": [names], "val": [names]}."""
    out: dict[str, list[str]] = {"train": [], "val": []}
    for line in (Path(root) / "splits.txt").read_text().splitlines():
        if line.strip():
            name, split = line.split()
            out.setdefault(split, []).append(name)
    return out


def load_sequence(folder: str | Path) -> dict:
    """One sequence folder of the format above.

    Returns:
        dict with ``name`` (str), ``rgb`` and ``depth`` (lists of N paths), ``poses`` (N, 4, 4)
        float64 camera-to-world, ``K`` (3, 3) float64, ``segments`` (list of (first, last, kind)),
        ``height``, ``width``, and two loaders: ``load_rgb(i)`` -> uint8 (H, W, 3) and
        ``load_depth(i)`` -> float32 metres (H, W).
    """
    folder = Path(folder)
    if not (folder / "poses.txt").is_file():
        raise FileNotFoundError(f"{folder} is not a synthetic sequence folder (no poses.txt)")
    poses = np.loadtxt(folder / "poses.txt", ndmin=2).reshape(-1, 4, 4)
    K = np.loadtxt(folder / "intrinsics.txt").reshape(3, 3)
    segments = []
    for line in (folder / "segments.txt").read_text().splitlines():
        if line.strip():
            a, b, kind = line.split()
            if kind not in SEGMENT_KINDS:
                raise ValueError(f"{folder}/segments.txt: unknown kind {kind!r}, expected one of {SEGMENT_KINDS}")
            segments.append((int(a), int(b), kind))
    n = len(poses)
    rgb = [folder / "rgb" / f"{i:06d}.png" for i in range(n)]
    depth = [folder / "depth" / f"{i:06d}.png" for i in range(n)]
    missing = [str(p) for p in rgb + depth if not p.is_file()]
    if missing:
        raise FileNotFoundError(f"{folder}: {len(missing)} frame files missing, e.g. {missing[0]}")
    h, w = cv2.imread(str(depth[0]), cv2.IMREAD_UNCHANGED).shape[:2]
    return {
        "name": folder.name,
        "rgb": rgb,
        "depth": depth,
        "poses": poses,
        "K": K,
        "segments": segments,
        "height": h,
        "width": w,
        "load_rgb": lambda i: read_rgb(rgb[i]),
        "load_depth": lambda i: read_depth(depth[i]),
    }


def pair_kind(segments, i: int, j: int) -> str:
    """"pure_rotation" when frames i and j lie in one pure-rotation segment, else "general"."""
    for a, b, kind in segments:
        if kind == "pure_rotation" and a <= min(i, j) and max(i, j) <= b:
            return "pure_rotation"
    return "general"


# ----------------------------------------------------------------------------------------------
# Ground-truth flow


def _as_depth(name: str, d) -> np.ndarray:
    d = np.asarray(d, dtype=np.float64)
    if d.ndim == 3 and d.shape[0] == 1:
        d = d[0]
    if d.ndim != 2:
        raise ValueError(f"{name} must be (H, W) or (1, H, W) metres, got shape {d.shape}")
    return d


def _as_matrix(name: str, m, n: int) -> np.ndarray:
    m = np.asarray(m, dtype=np.float64)
    if m.shape != (n, n) or not np.isfinite(m).all():
        raise ValueError(f"{name} must be a finite ({n}, {n}) matrix, got shape {m.shape}")
    return m


def gt_flow(depth_i, depth_j, K, T_wc_i, T_wc_j, rel_tol: float = 0.03) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth flow from frame i to frame j of a static scene, with an occlusion test.

    X = depth_i(p) K^-1 [p, 1];  X_j = R X + t with [R | t] = inv(T_wc_j) @ T_wc_i;
    p_j = (K X_j)_xy / z_j;  flow_i_j(p) = p_j - p (channel 0 = x).

    valid(p) needs depth_i(p) > 0, z_j > 1e-3, p_j inside [0, W-1] x [0, H-1], and visibility in
    frame j: the bilinear interpolation of depth_j at p_j (all four neighbours > 0) equals z_j within
    ``rel_tol * z_j``. Points near a depth edge of frame j are flagged too (conservative).

    Args:
        depth_i, depth_j: (H, W) or (1, H, W) metres, 0 = invalid.
        K: (3, 3) intrinsics. T_wc_i, T_wc_j: (4, 4) camera-to-world poses.
        rel_tol: relative depth tolerance of the visibility test.

    Returns:
        flow_i_j (2, H, W) float32 (0 where depth_i is invalid or the point is behind camera j) and
        valid (1, H, W) bool.
    """
    di, dj = _as_depth("depth_i", depth_i), _as_depth("depth_j", depth_j)
    if di.shape != dj.shape:
        raise ValueError(f"depth_i and depth_j must have one shape, got {di.shape} and {dj.shape}")
    K = _as_matrix("K", K, 3)
    T = np.linalg.inv(_as_matrix("T_wc_j", T_wc_j, 4)) @ _as_matrix("T_wc_i", T_wc_i, 4)
    H, W = di.shape
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    X = (np.linalg.inv(K) @ np.stack([x, y, np.ones_like(x)]).reshape(3, -1)) * di.reshape(1, -1)
    Xj = T[:3, :3] @ X + T[:3, 3:]
    z = Xj[2].reshape(H, W)
    front = (di > 0) & (z > 1e-3)
    pj = (K @ Xj)[:2].reshape(2, H, W) / np.where(front, z, 1.0)
    flow = np.where(front, pj - np.stack([x, y]), 0.0)
    u, v = pj
    inside = front & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    # Bilinear depth_j at p_j; the top-left neighbour is clamped so that u = W - 1 is sampled too.
    x0 = np.clip(np.floor(np.where(inside, u, 0)), 0, max(W - 2, 0)).astype(int)
    y0 = np.clip(np.floor(np.where(inside, v, 0)), 0, max(H - 2, 0)).astype(int)
    x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
    wx, wy = np.where(inside, u, 0) - x0, np.where(inside, v, 0) - y0
    n00, n01, n10, n11 = dj[y0, x0], dj[y0, x1], dj[y1, x0], dj[y1, x1]
    d_at = (n00 * (1 - wx) + n01 * wx) * (1 - wy) + (n10 * (1 - wx) + n11 * wx) * wy
    neighbours = (n00 > 0) & (n01 > 0) & (n10 > 0) & (n11 > 0)
    visible = neighbours & (np.abs(d_at - z) <= rel_tol * z)
    valid = inside & visible
    return flow.astype(np.float32), valid[None]


# ----------------------------------------------------------------------------------------------
# Preview and command line


def preview(data: str | Path, out: str | Path, sequence: str | None = None, n_frames: int = 4) -> Path:
    """Write a PNG grid, one row per frame i: rgb_i | depth_i | flow_i_(i+1) (black = not valid).

    The frames are spread over the sequence (default: the first one); rows of pure-rotation pairs
    are labelled "rot" in the flow tile.
    """
    from data.visualize import depth_to_rgb, flow_to_rgb, save_grid

    data = Path(data)
    if sequence is None:
        seqs = sorted(d.name for d in data.iterdir() if (d / "poses.txt").is_file())
        if not seqs:
            raise FileNotFoundError(f"--data {data} holds no sequence folder (with poses.txt); give the --out "
                                    "folder of python -m data.synthetic")
        sequence = seqs[0]
    s = load_sequence(data / sequence)
    n = len(s["poses"])
    frames = np.unique(np.linspace(0, n - 2, max(1, min(n_frames, n - 1))).round().astype(int))
    rows = []
    for i in frames:
        di, dj = s["load_depth"](i), s["load_depth"](i + 1)
        flow, valid = gt_flow(di, dj, s["K"], s["poses"][i], s["poses"][i + 1])
        fimg = flow_to_rgb(flow, valid)
        if pair_kind(s["segments"], i, i + 1) == "pure_rotation":
            cv2.putText(fimg, "rot", (2, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        rows.append([s["load_rgb"](i), depth_to_rgb(di), fimg])
    return save_grid(rows, out)


@entry_point
def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if argv[:1] == ["preview"]:
        ap = ArgumentParser(prog="python -m data.synthetic preview",
                                     description="rgb | depth | ground-truth flow to the next frame, as a PNG")
        ap.add_argument("--data", required=True, help="a generated set (the --out of generation)")
        ap.add_argument("--out", required=True, help="the PNG to write")
        ap.add_argument("--sequence", default=None, help="sequence folder name (default: the first)")
        ap.add_argument("--frames", type=int, default=4, help="rows (frames) to show")
        a = ap.parse_args(argv[1:])
        if not Path(a.data).is_dir():
            raise UserError(f"--data {a.data} is not a folder; give the --out folder of python -m data.synthetic")
        with blame_user(OSError, ValueError):  # a sequence that is not there, a damaged frame
            print(preview(a.data, a.out, a.sequence, a.frames))
        return 0
    ap = ArgumentParser(prog="python -m data.synthetic",
                                 description="generate the synthetic indoor video set (see data/README.md); "
                                             "'python -m data.synthetic preview -h' for the picture")
    ap.add_argument("--preset", required=True, choices=sorted(PRESETS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True, help="folder to create")
    ap.add_argument("--device", default="cpu", help="Warp device: cpu, cuda, cuda:0, ...")
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    if a.seed < 0:
        ap.error(f"--seed must be >= 0, got {a.seed}")
    try:
        wp.get_device(a.device)
    except (RuntimeError, ValueError) as e:  # Warp: an unknown identifier, or CUDA without a GPU
        raise UserError(f"--device {a.device}: {e}; use cpu or, on a machine with a GPU, cuda or cuda:N") from None
    with blame_user(FileExistsError):  # --out holds something else
        print(generate(a.preset, a.seed, a.out, device=a.device, progress=not a.no_progress))
    return 0


if __name__ == "__main__":
    # Run the copy imported as data.synthetic, so that Warp compiles and caches one module, not two.
    from data.synthetic import main as _main

    sys.exit(_main())
