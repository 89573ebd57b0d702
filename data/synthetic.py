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

The parts, each re-exported here: :mod:`data.synthetic_scene` (the rooms),
:mod:`data.synthetic_camera` (intrinsics and handheld trajectories), :mod:`data.synthetic_render`
(the Warp ray-caster) and :mod:`data.synthetic_reader` (reading a set; ground-truth flow). This
module holds the presets, the writer and the command line.
"""
from __future__ import annotations

import json
import logging
import os
import shutil
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from cli import ArgumentParser, UserError, blame_user, entry_point
# The parts, re-exported by name so that everything stays importable from data.synthetic.
from data.synthetic_camera import (  # noqa: F401
    CAMERA_HEIGHT_M,
    FOCAL_PER_WIDTH,
    PURE_PAIR_FRACTION,
    STEP_M,
    YAW_RATE_DEG,
    intrinsics,
    make_segments,
    make_trajectory,
)
from data.synthetic_reader import (  # noqa: F401
    SEGMENT_KINDS,
    gt_flow,
    load_sequence,
    pair_kind,
    read_depth,
    read_rgb,
    read_splits,
)
from data.synthetic_render import Renderer  # noqa: F401
from data.synthetic_scene import (  # noqa: F401
    CHECKER,
    FABRIC,
    PLAIN,
    POSTER,
    WALL_MARGIN_M,
    WOOD,
    Room,
    RoomBuilder,
    make_room,
)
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


@dataclass(frozen=True)
class Preset:
    """A synthetic set's size. The last ``n_val`` sequences form the validation split. Sequence i's
    room and path depend on (seed, i) and ``n_frames`` alone."""

    height: int
    width: int
    n_sequences: int
    n_frames: int
    n_val: int
    supersample: int = 2  # rays per pixel side for the colour (2 -> 2x2 anti-aliasing)

    def is_val(self, i: int) -> bool:
        return i >= self.n_sequences - self.n_val


PRESETS: dict[str, Preset] = {
    # tests: ~1-2 s on 2 CPU cores after Warp's kernel cache is warm
    "tiny": Preset(height=48, width=64, n_sequences=2, n_frames=10, n_val=1),
    # the CPU main job: 320 frames at 96x128
    "quick": Preset(height=96, width=128, n_sequences=8, n_frames=40, n_val=2),
    # GPU training at the paper's 192x256: 7200 frames, render with device="cuda"
    "full": Preset(height=192, width=256, n_sequences=48, n_frames=150, n_val=6),
    # a smaller GPU set at 192x256 (1920 frames) for GPU runs of a few minutes
    "medium": Preset(height=192, width=256, n_sequences=24, n_frames=80, n_val=4),
}
NOISE_SIGMA = 2.0 / 255.0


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


def _meta(preset: str, seed: int, device: str) -> dict:
    """The meta.json of the set ``preset`` / ``seed``."""
    p = PRESETS[preset]
    names = [f"seq_{i:03d}" for i in range(p.n_sequences)]
    return {
        "format_version": FORMAT_VERSION,
        "generator": "movingindoor data.synthetic",
        "preset": preset,
        "seed": int(seed),
        "device": str(device),
        **{k: v for k, v in asdict(p).items() if k != "n_val"},
        "splits": {s: [n for i, n in enumerate(names) if p.is_val(i) == (s == "val")] for s in ("train", "val")},
    }


def holds(out: str | Path, preset: str, seed: int) -> bool:
    """Whether the folder ``out`` holds the complete synthetic set ``preset`` / ``seed`` of this
    format version and the preset's current size and splits (its meta.json; the render device aside)."""
    f = Path(out) / "meta.json"
    if not f.is_file():
        return False
    old, new = json.loads(f.read_text()), _meta(preset, seed, "cpu")
    return all(old.get(k) == new[k] for k in ("format_version", "preset", "seed", "height", "width",
                                               "n_sequences", "n_frames", "supersample", "splits"))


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
    out = Path(out)
    p, meta = PRESETS[preset], _meta(preset, seed, device)
    names = [f"seq_{i:03d}" for i in range(p.n_sequences)]
    if holds(out, preset, seed):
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
    (tmp / "splits.txt").write_text("".join(f"{n} {'val' if p.is_val(i) else 'train'}\n" for i, n in enumerate(names)))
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
    sys.exit(main())
