"""The synthetic indoor set: format, determinism, the statistics it promises, and ground-truth flow.

The ``tiny`` preset is generated once per module (about a second once Warp's kernel cache is
warm); the statistics are measured here with their own definitions, independent of the generator.
"""
from __future__ import annotations

import io
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from data import synthetic as S
from data.progress import progress
from data.visualize import depth_to_rgb, flow_to_rgb, image_grid
from kernels.reference import bilinear_warp_ref, rigid_flow_ref

PRESET = S.PRESETS["tiny"]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    return S.generate("tiny", 0, tmp_path_factory.mktemp("synth") / "tiny", progress=False)


def sequences(root: Path) -> list[Path]:
    return sorted(p for p in root.iterdir() if p.is_dir())


def read_all(seq: Path):
    s = S.load_sequence(seq)
    n = len(s["poses"])
    return s, [s["load_rgb"](i) for i in range(n)], [s["load_depth"](i) for i in range(n)]


def rotation_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def textureless_fraction(rgb: np.ndarray) -> float:
    """Pixels whose 3x3 box-filtered grey image has a forward-difference gradient under 0.01 (on [0, 1])."""
    g = rgb.astype(np.float64).mean(-1) / 255
    H, W = g.shape
    box = sum(g[dy : H - 2 + dy, dx : W - 2 + dx] for dy in range(3) for dx in range(3)) / 9
    gx = box[:-1, 1:] - box[:-1, :-1]
    gy = box[1:, :-1] - box[:-1, :-1]
    return float((np.hypot(gx, gy) < 0.01).mean())


# ----------------------------------------------------------------------------------------------
# files


def files_of(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_gives_identical_files_and_another_seed_differs(tiny, tmp_path):
    again = files_of(S.generate("tiny", 0, tmp_path / "again", progress=False))
    first = files_of(tiny)
    assert sorted(again) == sorted(first)
    assert all(again[k] == first[k] for k in first), [k for k in first if again[k] != first[k]][:5]
    other = files_of(S.generate("tiny", 1, tmp_path / "other", progress=False))
    assert sorted(other) == sorted(first)
    for name in ("seq_000/rgb/000000.png", "seq_000/poses.txt", "seq_001/depth/000000.png"):
        assert other[name] != first[name], name


def test_on_disk_format(tiny):
    meta = json.loads((tiny / "meta.json").read_text())
    assert (meta["preset"], meta["seed"], meta["format_version"]) == ("tiny", 0, S.FORMAT_VERSION)
    names = [f"seq_{i:03d}" for i in range(PRESET.n_sequences)]
    assert [p.name for p in sequences(tiny)] == names
    splits = dict(line.split() for line in (tiny / "splits.txt").read_text().splitlines())
    assert sorted(splits) == names and set(splits.values()) == {"train", "val"}
    assert sum(v == "val" for v in splits.values()) == PRESET.n_val
    assert S.read_splits(tiny) == meta["splits"] == {s: [n for n in names if splits[n] == s] for s in ("train", "val")}
    for seq in sequences(tiny):
        n = PRESET.n_frames
        assert sorted(p.name for p in (seq / "rgb").iterdir()) == [f"{i:06d}.png" for i in range(n)]
        assert sorted(p.name for p in (seq / "depth").iterdir()) == [f"{i:06d}.png" for i in range(n)]
        rgb = cv2.imread(str(seq / "rgb" / "000003.png"), cv2.IMREAD_UNCHANGED)
        depth = cv2.imread(str(seq / "depth" / "000003.png"), cv2.IMREAD_UNCHANGED)
        assert rgb.dtype == np.uint8 and rgb.shape == (PRESET.height, PRESET.width, 3)
        assert depth.dtype == np.uint16 and depth.shape == (PRESET.height, PRESET.width)
        rows = np.loadtxt(seq / "poses.txt")
        assert rows.shape == (n, 16)
        T = rows.reshape(n, 4, 4)
        R = T[:, :3, :3]
        np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-6)
        np.testing.assert_allclose(np.linalg.det(R), 1, atol=1e-6)
        np.testing.assert_array_equal(T[:, 3], np.broadcast_to([0, 0, 0, 1], (n, 4)))
        K = np.loadtxt(seq / "intrinsics.txt")
        assert K.shape == (3, 3) and K[0, 0] > 0 and K[1, 1] > 0 and K[0, 1] == 0
        np.testing.assert_array_equal(K[2], [0, 0, 1])
        assert 0 < K[0, 2] < PRESET.width and 0 < K[1, 2] < PRESET.height
        segs = [line.split() for line in (seq / "segments.txt").read_text().splitlines()]
        assert int(segs[0][0]) == 0 and int(segs[-1][1]) == n - 1
        for (a, b, kind), nxt in zip(segs, segs[1:] + [None]):
            assert kind in ("general", "pure_rotation") and int(a) <= int(b)
            if nxt is not None:
                assert int(nxt[0]) == int(b) + 1
        # the reader agrees with the raw files
        s = S.load_sequence(seq)
        np.testing.assert_array_equal(s["poses"], T)
        np.testing.assert_array_equal(s["K"], K)
        assert s["segments"] == [(int(a), int(b), k) for a, b, k in segs]
        np.testing.assert_array_equal(s["load_depth"](3), depth.astype(np.float32) / 1000)
        np.testing.assert_array_equal(s["load_rgb"](3), rgb[..., ::-1])


def test_existing_set_is_reused_and_a_different_one_refused(tiny):
    stamp = (tiny / "meta.json").stat().st_mtime_ns
    assert S.generate("tiny", 0, tiny, progress=False) == tiny
    assert (tiny / "meta.json").stat().st_mtime_ns == stamp
    with pytest.raises(FileExistsError, match="seed 1"):
        S.generate("tiny", 1, tiny, progress=False)



def test_a_resized_preset_keeps_the_rooms_and_replaces_a_stale_cache(tiny, tmp_path, monkeypatch):
    """A preset with more rooms and the same n_frames holds the smaller one's rooms byte for byte; its
    cache under the old size is regenerated, and the seeds of the two versions have different cache keys."""
    import train
    from configs import load_config
    from training.runtime import Runtime

    monkeypatch.setitem(S.PRESETS, "tiny", S.Preset(height=PRESET.height, width=PRESET.width, n_sequences=3,
                                                    n_frames=PRESET.n_frames, n_val=1))
    assert not S.holds(tiny, "tiny", 0)  # the module's set has the old size
    big = S.generate("tiny", 0, tmp_path / "big", progress=False)
    old, new = files_of(tiny), files_of(big)
    rooms = [k for k in old if k.startswith(("seq_000/", "seq_001/"))]
    assert rooms and all(new[k] == old[k] for k in rooms)
    assert S.read_splits(big) == {"train": ["seq_000", "seq_001"], "val": ["seq_002"]}
    with pytest.raises(FileExistsError):
        S.generate("tiny", 0, tiny, progress=False)  # a folder that is not the cache is never replaced
    # the cache: a stale copy of the old size is replaced by the new one, and its seeds are not reused
    import shutil

    cache = tmp_path / "cache"
    stale = cache / "synthetic" / "tiny_seed0"
    shutil.copytree(tiny, stale)
    cfg = load_config(["configs/tiny.yaml"], [f"data.cache_dir={cache}"])
    rt = Runtime("cpu", single=True)
    npz = lambda: {p.name for p in (cache / "seeds").rglob("*.npz")}

    def seeds(root):  # the number of pairs whose seeds were computed
        ds = train.build_dataset(cfg, root, "train")
        assert len(train.compute_seeds(cfg, ds, root, rt)) == len(ds)
        return len(ds) * len(cfg.data.offsets)

    assert len(npz()) == 0 and seeds(stale) == len(npz()) > 0
    before = npz()
    root = train.dataset_root(cfg, rt)
    assert root == stale and S.holds(root, "tiny", 0) and files_of(root) == new
    computed = seeds(root)
    assert len(npz()) == len(before) + computed  # none of the old set's seeds was reused


def test_two_processes_generating_one_set_at_once(tiny, tmp_path):
    """Two runs that need the same set at once (the cache of two concurrent train.py calls) both get
    it, byte for byte the module's set; a partial folder left by a dead process is cleared."""
    import subprocess
    import sys

    out = tmp_path / "tiny"
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    stale = tmp_path / f".tiny.partial-{int(dead.stdout)}"
    (stale / "seq_000" / "rgb").mkdir(parents=True)
    code = ("import sys; from data import synthetic as S; "
            "print(S.generate('tiny', 0, sys.argv[1], progress=False))")
    root = Path(__file__).resolve().parents[2]
    procs = [subprocess.Popen([sys.executable, "-c", code, str(out)], cwd=root, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = [p.communicate(timeout=600) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [r[1][-2000:] for r in results]
    assert files_of(out) == files_of(tiny)
    assert not list(tmp_path.glob(".tiny.partial-*"))


def test_bad_arguments_are_named(tmp_path):
    with pytest.raises(ValueError, match="preset must be one of"):
        S.generate("huge", 0, tmp_path / "x")
    with pytest.raises(ValueError, match="seed"):
        S.generate("tiny", -1, tmp_path / "x")
    d = np.ones((4, 5))
    with pytest.raises(ValueError, match="depth_i and depth_j"):
        S.gt_flow(d, np.ones((4, 6)), np.eye(3), np.eye(4), np.eye(4))
    with pytest.raises(ValueError, match="K must be"):
        S.gt_flow(d, d, np.eye(4), np.eye(4), np.eye(4))
    with pytest.raises(ValueError, match="T_wc_j must be"):
        S.gt_flow(d, d, np.eye(3), np.eye(4), np.eye(3))


# ----------------------------------------------------------------------------------------------
# statistics


def test_textureless_fraction_of_a_typical_frame(tiny):
    fractions = [textureless_fraction(im) for seq in sequences(tiny) for im in read_all(seq)[1]]
    assert np.median(fractions) >= 0.4, fractions
    assert np.median(fractions) < 0.95, "frames should still hold some texture"


def test_pure_rotation_pairs_and_their_fixed_centres(tiny):
    pure = total = 0
    for seq in sequences(tiny):
        s = S.load_sequence(seq)
        T = s["poses"]
        for i in range(len(T) - 1):
            total += 1
            rel = np.linalg.inv(T[i + 1]) @ T[i]
            if S.pair_kind(s["segments"], i, i + 1) == "pure_rotation":
                pure += 1
                assert np.abs(T[i + 1, :3, 3] - T[i, :3, 3]).max() < 1e-6, (seq.name, i)
            else:  # general pairs move like NYU's +-10-frame pairs: a few cm
                assert 0.01 < np.linalg.norm(rel[:3, 3]) < 0.10, (seq.name, i)
            assert rotation_deg(rel[:3, :3]) < 8, (seq.name, i)
        for a, b, kind in s["segments"]:
            if kind == "pure_rotation":  # a pan, not a still camera
                assert rotation_deg(T[a, :3, :3].T @ T[b, :3, :3]) > 1.0
    assert pure / total >= 0.2, (pure, total)


def test_depth_range_is_indoor(tiny):
    for seq in sequences(tiny):
        for d in read_all(seq)[2]:
            valid = d > 0
            assert valid.mean() > 0.999
            assert 0.3 < d[valid].min() and d.max() < 10.0
            assert 1.0 < np.median(d[valid]) < 6.0


# ----------------------------------------------------------------------------------------------
# the renderer on scenes with a closed-form answer


def plane_room(kind: int, c0, c1=(0.0, 0.0, 0.0), prm=(0.0, 0.0, 0.0, 0.0)) -> S.Room:
    """One material on the plane z = 3 (world), the quad's corner at (-10, -10), one light."""
    b = S.RoomBuilder(np.random.default_rng(0))
    b.quad((-10.0, -10.0, 3.0), (20.0, 0, 0), (0, 20.0, 0), b.material(kind, c0, c1, prm))
    return b.build(
        size=np.array([20.0, 20.0, 3.0]),
        light_pos=np.array([[0.5, -0.2, 1.0]], np.float32),
        light_rgb=np.array([[1.0, 0.9, 0.8]], np.float32),
        ambient=np.array([0.2, 0.25, 0.3], np.float32),
        falloff=2.0,
        sun_dir=np.array([0.3, 0.2, -0.9], np.float32) / np.float32(np.sqrt(0.94)),
        sun_rgb=np.array([0.3, 0.35, 0.4], np.float32),
        free_lo=np.zeros(2),
        free_hi=np.ones(2),
    )


def hits_on_plane(K, R, c, H, W, offsets=((0.0, 0.0),)):
    """World points of the rays through pixel (x + ox, y + oy) on the plane z = 3, and their camera z."""
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    out = []
    for ox, oy in offsets:
        d = R @ (np.linalg.inv(K) @ np.stack([x + ox, y + oy, np.ones_like(x)]).reshape(3, -1))
        t = (3.0 - c[2]) / d[2]  # camera z, since K^-1 [p, 1] has z = 1
        out.append((c[:, None] + t * d, t.reshape(H, W)))
    return out


def lambert(points, albedo, room):
    """albedo * (ambient + S max(-s_z, 0) + I max(cos, 0) / (1 + (d / falloff)^2)), normal -z (facing the camera)."""
    L = room.light_pos[0][:, None].astype(np.float64) - points
    d = np.linalg.norm(L, axis=0)
    cos = np.maximum(-L[2] / d, 0)
    light = (room.ambient[:, None] + room.sun_rgb[:, None] * max(-float(room.sun_dir[2]), 0.0)
             + room.light_rgb[0][:, None] * cos / (1 + (d / room.falloff) ** 2))
    return albedo * light


def test_renderer_depth_is_camera_z_and_shading_is_lambertian():
    H, W = 24, 32
    K = S.intrinsics(H, W)
    room = plane_room(S.PLAIN, (0.5, 0.4, 0.3))
    R = np.array([[np.cos(0.3), 0, np.sin(0.3)], [0, 1, 0], [-np.sin(0.3), 0, np.cos(0.3)]])  # 17 deg about y
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, (0.2, -0.1, 0.5)
    (pts, z), = hits_on_plane(K, R, T[:3, 3], H, W)
    rgb, depth = S.Renderer(room, K, H, W, supersample=1).render(T)
    np.testing.assert_allclose(depth, z, rtol=1e-5)
    expect = lambert(pts, np.array([0.5, 0.4, 0.3])[:, None], room).T.reshape(H, W, 3)
    np.testing.assert_allclose(rgb, expect, rtol=1e-4, atol=1e-5)
    # 2x2 supersampling: the colour is the mean of the four sub-pixel rays, depth stays at the centre
    subs = hits_on_plane(K, R, T[:3, 3], H, W, [(-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25)])
    expect = np.mean([lambert(p, np.array([0.5, 0.4, 0.3])[:, None], room) for p, _ in subs], 0).T.reshape(H, W, 3)
    rgb, depth = S.Renderer(room, K, H, W, supersample=2).render(T)
    np.testing.assert_allclose(depth, z, rtol=1e-5)
    np.testing.assert_allclose(rgb, expect, rtol=1e-4, atol=1e-5)


def test_renderer_checker_texture_follows_the_surface():
    H, W = 24, 32
    K = S.intrinsics(H, W)
    c0, c1, side = np.array([0.9, 0.8, 0.7]), np.array([0.1, 0.2, 0.3]), 0.25
    room = plane_room(S.CHECKER, tuple(c0), tuple(c1), (side, 0, 0, 0))
    T = np.eye(4)
    T[:3, 3] = (0.05, 0.1, 0.0)
    (pts, _), = hits_on_plane(K, np.eye(3), T[:3, 3], H, W)
    u, v = (pts[0] + 10) / side, (pts[1] + 10) / side  # texture coordinates from the quad's corner
    parity = (np.floor(u) + np.floor(v)) % 2
    albedo = np.where(parity == 0, c0[:, None], c1[:, None])
    expect = lambert(pts, albedo, room).T.reshape(H, W, 3)
    rgb, _ = S.Renderer(room, K, H, W, supersample=1).render(T)
    away = ((np.abs(u - np.round(u)) > 1e-3) & (np.abs(v - np.round(v)) > 1e-3)).reshape(H, W)
    assert away.mean() > 0.9 and len(np.unique(parity)) == 2
    np.testing.assert_allclose(rgb[away], expect[away], rtol=1e-4, atol=1e-5)


# ----------------------------------------------------------------------------------------------
# ground-truth flow


def test_gt_flow_warp_explains_the_frames(tiny):
    """Warping frame j into frame i with the GT flow must beat no warp by far on visible pixels."""
    err_warp = err_none = 0.0
    for seq in sequences(tiny):
        s, images, depths = read_all(seq)
        for i in range(len(images) - 1):
            j = i + 1
            flow, valid = S.gt_flow(depths[i], depths[j], s["K"], s["poses"][i], s["poses"][j])
            assert valid.mean() > 0.5
            Ii, Ij = (torch.from_numpy(images[k]).permute(2, 0, 1)[None].double() / 255 for k in (i, j))
            warped, inside = bilinear_warp_ref(Ij, torch.from_numpy(flow)[None].double())
            m = torch.from_numpy(valid)[None] & (inside > 0)
            err_warp += float((warped - Ii).abs().mean(1, keepdim=True)[m].sum())
            err_none += float((Ij - Ii).abs().mean(1, keepdim=True)[m].sum())
    assert err_warp < 0.5 * err_none, (err_warp, err_none)


def test_gt_flow_matches_rigid_flow_ref(tiny):
    seq = sequences(tiny)[0]
    s, _, depths = read_all(seq)
    for i, j in ((0, 1), (4, 2), (3, 7)):
        flow, valid = S.gt_flow(depths[i], depths[j], s["K"], s["poses"][i], s["poses"][j])
        T_src_tgt = np.linalg.inv(s["poses"][j]) @ s["poses"][i]
        ref, ref_valid = rigid_flow_ref(
            torch.from_numpy(depths[i]).double()[None, None],
            torch.from_numpy(s["K"])[None],
            torch.from_numpy(T_src_tgt)[None],
        )
        ref, ref_valid = ref[0].numpy(), ref_valid[0].numpy() > 0
        assert flow.dtype == np.float32 and flow.shape == (2, PRESET.height, PRESET.width)
        assert valid.dtype == bool and valid.shape == (1, PRESET.height, PRESET.width)
        assert valid.sum() > 0.3 * valid.size
        assert not (valid & ~ref_valid).any()
        np.testing.assert_allclose(flow[:, valid[0]], ref[:, valid[0]], atol=1e-3)


def two_plane_depth(K: np.ndarray, centre: np.ndarray, H: int, W: int, half: float = 0.3) -> np.ndarray:
    """Depth seen from an unrotated camera at ``centre``: a square |x|, |y| <= half at z = 1, a wall at z = 4."""
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.linalg.inv(K) @ np.stack([x, y, np.ones_like(x)]).reshape(3, -1)
    z = []
    for plane in (1.0, 4.0):
        t = plane - centre[2]
        hit = centre[:2, None] + t * rays[:2]
        z.append(np.where((np.abs(hit) <= half).all(0) | (plane == 4.0), t, np.inf))
    return np.minimum(*z).reshape(H, W)


def test_gt_flow_flags_occlusion_on_a_constructed_scene():
    H, W = 60, 80
    K = np.array([[60.0, 0, 39.5], [0, 60, 29.5], [0, 0, 1]])
    ci, cj = np.zeros(3), np.array([0.25, 0.0, 0.0])
    Ti, Tj = np.eye(4), np.eye(4)
    Ti[:3, 3], Tj[:3, 3] = ci, cj
    di, dj = two_plane_depth(K, ci, H, W), two_plane_depth(K, cj, H, W)
    flow, valid = S.gt_flow(di, dj, K, Ti, Tj)
    valid = valid[0]

    # Expected: a wall point X seen in frame i is hidden in frame j when the segment from c_j to X
    # crosses the square; square points are never hidden.
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    X = (np.linalg.inv(K) @ np.stack([x, y, np.ones_like(x)]).reshape(3, -1)) * di.reshape(1, -1)
    cross = cj[:, None] + (X - cj[:, None]) * ((1.0 - cj[2]) / (X[2] - cj[2]))
    hidden = ((di.reshape(-1) > 1.5) & (np.abs(cross[:2]) <= 0.3).all(0)).reshape(H, W)
    u, v = x + flow[0], y + flow[1]
    inside = (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    # Near a depth edge of frame j (or of frame i) bilinear depth is mixed; leave those pixels out.
    edge_j = cv2.dilate((cv2.Laplacian(dj, cv2.CV_64F) != 0).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    edge_i = cv2.dilate((cv2.Laplacian(di, cv2.CV_64F) != 0).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    ui, vi = np.clip(np.round(u), 0, W - 1).astype(int), np.clip(np.round(v), 0, H - 1).astype(int)
    clear = inside & ~edge_j[vi, ui] & ~edge_i
    assert (hidden & clear).sum() > 30  # the case really has occluded pixels
    assert not valid[hidden & clear].any()
    assert valid[~hidden & clear].all()
    assert not valid[~inside].any()


# ----------------------------------------------------------------------------------------------
# pictures and progress


def test_preview_picture(tiny, tmp_path):
    path = S.preview(tiny, tmp_path / "p.png", n_frames=2)
    img = cv2.imread(str(path))
    pad = 2
    assert img.shape == (2 * (PRESET.height + pad) + pad, 3 * (PRESET.width + pad) + pad, 3)


def test_flow_and_depth_colours():
    flow = np.zeros((2, 1, 4))
    flow[:, 0, 1] = (2.0, 0.0)  # +x at full magnitude: hue 0 -> red
    flow[:, 0, 2] = (0.0, 2.0)  # +y: hue 90 deg -> yellow-green (127, 255, 0)
    rgb = flow_to_rgb(flow, valid=np.array([[1, 1, 1, 0]]), max_magnitude=2.0)
    np.testing.assert_array_equal(rgb[0, 0], [255, 255, 255])
    np.testing.assert_array_equal(rgb[0, 1], [255, 0, 0])
    assert rgb[0, 2, 1] == 255 and rgb[0, 2, 2] == 0 and 120 <= rgb[0, 2, 0] <= 135
    np.testing.assert_array_equal(rgb[0, 3], [0, 0, 0])
    d = depth_to_rgb(np.array([[1.0, 4.0, 0.0]]), vmin=1.0, vmax=4.0)
    assert d[0, 0, 0] > d[0, 0, 2] and d[0, 1, 2] > d[0, 1, 0]  # near red, far blue
    np.testing.assert_array_equal(d[0, 2], [0, 0, 0])
    grid = image_grid([[np.zeros((3, 4)), np.ones((3, 4, 3))], [np.zeros((3, 3, 4))]], pad=1)
    assert grid.shape == (2 * 4 + 1, 2 * 5 + 1, 3) and grid[1, 6, 0] == 255 and grid[1, 1, 0] == 0


def test_progress_yields_everything_and_reports():
    out = io.StringIO()
    assert list(progress(range(7), desc="work", stream=out)) == list(range(7))
    assert "work" in out.getvalue() and "7/7" in out.getvalue().splitlines()[-1]
    silent = io.StringIO()
    assert list(progress([1, 2], disable=True, stream=silent)) == [1, 2] and silent.getvalue() == ""
