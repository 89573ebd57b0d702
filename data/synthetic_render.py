"""The synthetic set's renderer: a Lambertian ray-caster of one :class:`~data.synthetic_scene.Room` in Warp.

Colour = albedo * (ambient + distant light + point lights), no shadows, so a surface point has the
same colour in every frame (brightness constancy); 2x2 supersampling by default. Depth is the camera
z of the ray through the pixel centre. Sensor noise and quantisation are the writer's
(:mod:`data.synthetic`).
"""
from __future__ import annotations

import numpy as np

from data.synthetic_scene import CHECKER, FABRIC, POSTER, WOOD, Room
from kernels._warp import wp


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
