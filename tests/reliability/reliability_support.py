"""Helpers shared by the reliability tests: comparisons that respect NaN, subprocess runs of the
scripts, the user-error criterion, the tiny synthetic set generated once per test run, and a
one-line file edit."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[2]
TOL = {torch.float32: 1e-4, torch.float64: 1e-9}

# A short run: stage 3 only (photometric supervision, R-PoseNet, no filter), 32x32 pixels, no
# pictures. About 1 s a step on a loaded 2-core machine; the losses still go through every Warp op
# of stage 3 (rigid_flow, bilinear_warp, photometric_error, edge_aware_smoothness, depth_normals).
SHORT_RUN = [
    "supervision=photometric",
    "pose.input=rgb",
    "filter.enabled=false",
    "data.height=32",
    "data.width=32",
    "stage3.vis_every=100000",
    "stage1.vis_every=100000",
]


def assert_same(actual: torch.Tensor, expected: torch.Tensor, dtype: torch.dtype, name: str = "",
                expected64: torch.Tensor | None = None) -> None:
    """``actual`` equals the reference ``expected`` (computed in ``dtype``).

    NaN, +Inf and -Inf must sit at exactly the same elements. The finite elements must agree within
    ``tol = TOL[dtype] * max(max |finite expected|, 1)``, or, given ``expected64`` (the reference
    evaluated in float64 on the same inputs), ``actual`` must be within ``tol`` plus four times the
    reference's own error of it: in an ill-conditioned case (z_s = 5.009 - 5 squared in a rigid-flow
    gradient, zero-variance SSIM windows) float32 rounding is amplified, and a different but
    equally valid order of operations may land a few times farther off than the reference did.
    Float64 cases are always compared strictly (their rounding stays far below ``tol``).
    """
    assert actual.shape == expected.shape, f"{name}: shape {tuple(actual.shape)} vs {tuple(expected.shape)}"
    a, e = actual.detach().to(torch.float64), expected.detach().to(torch.float64)
    for what, fn in (("NaN", torch.isnan), ("+Inf", lambda t: t == float("inf")), ("-Inf", lambda t: t == -float("inf"))):
        ma, me = fn(a), fn(e)
        if not torch.equal(ma, me):
            where = (ma != me).nonzero()[:5].tolist()
            raise AssertionError(f"{name}: {what} at {int(ma.sum())} elements vs {int(me.sum())} in the reference; "
                                 f"first differing indices {where}")
    fin = torch.isfinite(e)
    if not fin.any():
        return
    tol = TOL[dtype] * max(float(e[fin].abs().max()), 1.0)
    err = float((a[fin] - e[fin]).abs().max())
    if err <= tol:
        return
    if expected64 is not None:
        e64 = expected64.detach().to(torch.float64)
        both = fin & torch.isfinite(e64)
        if bool(both.eq(fin).all()):
            ref_err = float((e[both] - e64[both]).abs().max())
            err64 = float((a[both] - e64[both]).abs().max())
            assert err64 <= tol + 4 * ref_err, (
                f"{name}: max abs error {err:.3e} against the reference, {err64:.3e} against its float64 "
                f"twin, which the reference itself misses by {ref_err:.3e}; tolerance {tol:.3e} + 4x that")
            return
    raise AssertionError(f"{name}: max abs error {err:.3e} > {TOL[dtype]:.0e} * {tol / TOL[dtype]:.3e}")


def script_env() -> dict:
    """Environment of a project subprocess: the repo on PYTHONPATH, the caller's Warp cache."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT)
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def run_script(args: list[str], timeout: float = 120, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """``python <args>`` in the repo root; a hang fails the test through ``timeout``."""
    return subprocess.run([sys.executable, *map(str, args)], cwd=cwd or ROOT, env=script_env(),
                          capture_output=True, text=True, timeout=timeout)


def assert_user_error(returncode: int, stderr: str, *needles: str) -> str:
    """The criterion for a user's mistake at a command-line entry point (``cli.entry_point``):
    exit status 2, no traceback, and exactly one stderr line starting with ``error:``, the last one,
    naming the problem (it contains every needle, case-insensitive); torch's advice to load a
    checkpoint with ``weights_only=False`` never shows. Returns that line."""
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("error: ")]
    assert returncode == 2, f"exit status {returncode} for a user's mistake; stderr tail:\n{stderr[-2000:]}"
    assert "Traceback (most recent call last)" not in stderr, f"a traceback for a user's mistake:\n{stderr[-3000:]}"
    assert len(errors) == 1 and lines[-1] == errors[0], f"not one error: line, last; stderr tail:\n{stderr[-2000:]}"
    for n in needles:
        assert n.lower() in errors[0].lower(), f"{errors[0]!r} does not name {n!r}"
    assert "weights_only" not in stderr, errors[0]
    return errors[0]


def user_error_in_process(main, argv: list[str], capsys) -> str:
    """``main(argv)`` in this process must stop with status 2 and the one-line error of
    :func:`assert_user_error`, which is returned (stderr as ``capsys`` captured it)."""
    capsys.readouterr()
    try:
        main([str(a) for a in argv])
    except SystemExit as e:
        code = e.code
    else:
        code = 0
    return assert_user_error(code, capsys.readouterr().err)


def tiny_dataset(base: Path) -> Path:
    """The ``tiny`` synthetic set (seed 0) under ``base``; generated on first use, then reused."""
    from data import synthetic

    out = Path(base) / "tiny_seed0"
    if not (out / "meta.json").exists():
        synthetic.generate("tiny", 0, out, device="cpu", progress=False)
    return out



def edit_line(path: Path, line: int, text: str) -> None:
    """Replace line ``line`` (0-based) of the text file ``path`` with ``text``."""
    lines = path.read_text().splitlines()
    lines[line] = text
    path.write_text("\n".join(lines) + "\n")

# ----------------------------------------------------------------------------------------------
# training runs

# The whole pipeline (seeds, stage 1 SF-Net, the rotation filter, stage 3), 3 + 3 steps at 32x32,
# every step logged and checkpointed, no pictures, deterministic ops.
FULL_SHORT = [
    "data.height=32",
    "data.width=32",
    "stage1.steps=3",
    "stage3.steps=3",
    "stage1.log_every=1",
    "stage3.log_every=1",
    "stage1.ckpt_every=1",
    "stage3.ckpt_every=1",
    "stage1.vis_every=100000",
    "stage3.vis_every=100000",
    "deterministic=true",
]


def train_cmd(out: Path, root: Path, cache: Path, sets=(), resume: bool = False) -> list[str]:
    args = ["train.py", "--config", "configs/tiny.yaml", "--out", str(out), "--no-eval",
            "--set", f"data.root={root}", "--set", f"data.cache_dir={cache}"]
    for s in sets:
        args += ["--set", s]
    return args + (["--resume"] if resume else [])


def run_finished(run: Path) -> bool:
    """Both stage checkpoints exist and say done."""
    try:
        return all(torch.load(run / f"{s}.pt", map_location="cpu", weights_only=True)["done"]
                   for s in ("stage1", "stage3"))
    except (OSError, RuntimeError, KeyError):
        return False


def finished_run(base: Path, name: str = "reference", sets=tuple(FULL_SHORT)) -> Path:
    """A finished FULL_SHORT run of the tiny set under ``base`` (trained once, then reused; callers
    that modify it must copy it first)."""
    import shutil

    out = Path(base) / name
    if run_finished(out):
        return out
    if out.exists():
        shutil.rmtree(out)
    proc = run_script(train_cmd(out, tiny_dataset(base), Path(base) / "cache", sets), timeout=900)
    assert proc.returncode == 0, f"the reference run failed:\n{proc.stderr[-4000:]}"
    return out


class TinyItems(torch.utils.data.Dataset):
    """n fixed random 3x2x2 target images: a dataset for the training loop's own tests."""

    def __init__(self, n=8):
        g = torch.Generator().manual_seed(0)
        self.x = torch.rand(n, 3, 2, 2, generator=g)

    def __len__(self):
        return len(self.x)

    def __getitem__(self, i):
        return {"key": f"item{i}", "image_tgt": self.x[i]}
