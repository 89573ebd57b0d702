"""Every benchmark in one process: each op's script, the training step, the floor; one table, one JSON.

Runs the ``main`` of bench_warping, bench_ssim, bench_geometry, bench_losses and bench_cspn (each
times its Warp op against its PyTorch reference eager, CUDA-graph replayed and torch.compile'd,
forward, backward and both) one size at a time, the paper's training size first, and
bench_train_step once, during the first size. It measures the copy bandwidth once, adds each op's memory
floor to every row (bench/floor.py), prints one combined table last (bench/summarize.py's: per op,
size and mode the best time of each kind, the speed-ups of the fastest Warp variant and the floor's
share of it) and writes one JSON, ``<out>/<card-slug>_<date>.json``, rewritten after every part so
an interrupted run keeps what it measured.

Time: the compiles dominate (Warp's, once per module, and Inductor's, once per reference, size
and gradient pattern). Parts whose previous size took longer than what is left of ``--budget-s``
are skipped and listed with the command that runs them.

A part that fails is a row with an ``error``, and the run goes on. After every part on CUDA the run
checks that the device still runs random ops, kernels and a synchronisation (``_common.cuda_usable``;
failed CUDA-graph captures clean up after themselves, see ``_common.capture``). Should the CUDA
state be broken anyway (a sticky error: an illegal address, a kernel that faulted), every later part
runs in a process of its own, ``bench_all.py --only <part> --sizes <size>``, whose JSON is merged
here; ``--isolate`` runs every part so from the start (a few seconds of start-up per part).

    PYTHONPATH=. python bench/bench_all.py --out bench/results/             # GPU, everything
    PYTHONPATH=. python bench/bench_all.py --tiny --out /tmp/b              # CPU smoke test, seconds
    PYTHONPATH=. python bench/bench_all.py --only cspn,berhu --sizes 8x192x256
"""
from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import importlib
import json
import logging
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from cli import UserError, entry_point

log = logging.getLogger("bench_all")

SIZES = [(8, 192, 256), (32, 192, 256), (4, 480, 640)]  # (B, H, W); the paper's training size first
TINY_SIZES = [(2, 12, 16)]
PAPER_SIZE = SIZES[0]
REPS = {PAPER_SIZE: 50}  # CUDA repetitions per measurement; other sizes take DEFAULT_REPS
DEFAULT_REPS = 30
TRAIN_STEP = "train_step"


@dataclasses.dataclass(frozen=True)
class Part:
    """One per-op benchmark script and the ops it times."""

    name: str
    module: str
    ops: tuple[str, ...]
    cases_module: str  # the module whose CASES / TINY_CASES the script reads

    def run(self, argv: list[str], ops: set[str]) -> list[dict]:
        mod = importlib.import_module(self.module)
        if self.name == "ssim":
            return _patched(mod, "OPS", tuple(o for o in mod.OPS if o in ops), lambda: mod.main(argv))
        if self.name == "geometry":
            return mod.run_benchmark("geometry", [o for o in mod.geometry_ops() if o.name in ops], argv)
        if self.name == "losses":
            geo = importlib.import_module("bench.bench_geometry")
            return geo.run_benchmark("losses", [o for o in mod.loss_ops() if o.name in ops], argv)
        return mod.main(argv)


# Order: geometry and losses last, and the training step before them: their references' CUDA-graph
# captures were the ones that failed in the first run (they synchronised with the host then); the
# order still puts the other figures first should something there leave the CUDA state broken.
PARTS = [
    Part("warping", "bench.bench_warping", ("bilinear_warp",), "bench.bench_warping"),
    Part("ssim", "bench.bench_ssim", ("ssim", "photometric_error"), "bench.bench_ssim"),
    Part("cspn", "bench.bench_cspn", ("cspn_propagate",), "bench.bench_cspn"),
    Part("geometry", "bench.bench_geometry", ("backproject", "rigid_flow", "depth_normals"), "bench.bench_geometry"),
    Part("losses", "bench.bench_losses", ("berhu", "edge_aware_smoothness"), "bench.bench_geometry"),
]
TRAIN_BEFORE = ("geometry", "losses")
# Rows of scripts that time a single op do not name it.
SINGLE_OP = {p.name: p.ops[0] for p in PARTS if len(p.ops) == 1}


def _patched(module, name, value, fn):
    saved = getattr(module, name)
    setattr(module, name, value)
    try:
        return fn()
    finally:
        setattr(module, name, saved)


def _with_size(part: Part, size, fn):
    """Run ``fn`` with the part's size list set to ``size`` only (the scripts' CASES keep their C)."""
    mod = importlib.import_module(part.cases_module)
    B, H, W = size
    case = (B, mod.CASES[0][1], H, W) if len(mod.CASES[0]) == 4 else (B, H, W)
    return _patched(mod, "CASES", [case], lambda: _patched(mod, "TINY_CASES", [case], fn))


def size_name(size) -> str:
    return "x".join(str(s) for s in size)


def select(only: str | None) -> tuple[list[tuple[Part, set[str]]], bool]:
    """The parts to run with the ops of each, and whether to run the training step."""
    if not only:
        return [(p, set(p.ops)) for p in PARTS], True
    names = {n.strip() for n in only.split(",") if n.strip()}
    known = {p.name for p in PARTS} | {o for p in PARTS for o in p.ops} | {TRAIN_STEP}
    unknown = names - known
    if unknown:
        raise UserError(f"--only: unknown {sorted(unknown)}; choose from {sorted(known)}")
    chosen = []
    for p in PARTS:
        ops = set(p.ops) if p.name in names else {o for o in p.ops if o in names}
        if ops:
            chosen.append((p, ops))
    return chosen, TRAIN_STEP in names


def _add_arguments(p):
    p.add_argument("--only", default=None,
                   help="comma-separated parts (warping, ssim, geometry, losses, cspn, train_step) or ops "
                        "(bilinear_warp, berhu, ...); default everything")  # fmt: skip
    p.add_argument("--sizes", default=None, help="comma-separated BxHxW, e.g. 8x192x256 (default: all three)")
    p.add_argument("--budget-s", type=float, default=360.0,
                   help="skip parts whose previous size took longer than what is left of this many seconds "
                        "(0: no limit)")  # fmt: skip
    p.add_argument("--isolate", action="store_true",
                   help="run every part in a process of its own (by default only the parts after one that "
                        "left the CUDA state broken)")  # fmt: skip


def run_in_child(only: str, size: str, args, reps_given: bool, timeout_s: float | None) -> list[dict]:
    """The rows of ``bench_all.py --only <only> --sizes <size>`` run in a new process."""
    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (env.get("PYTHONPATH"), str(root)) if p)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "part.json"
        cmd = [sys.executable, str(Path(__file__).resolve()), "--only", only, "--sizes", size, "--out", str(out),
               "--budget-s", "0", "--device", str(args.device), "--warmup", str(args.warmup)]  # fmt: skip
        cmd += (["--reps", str(args.reps)] if reps_given else []) + (["--tiny"] if args.tiny else [])
        log.info("running in a new process: %s", " ".join(cmd[1:]))
        proc = subprocess.run(cmd, cwd=root, env=env, timeout=timeout_s)
        if not out.exists():
            raise RuntimeError(f"the process running {only} at {size} exited with code {proc.returncode} "
                               "before writing its results")  # fmt: skip
        record = json.loads(out.read_text())
    rows = record["results"]
    if proc.returncode != 0 or not record.get("complete"):
        rows.append({"impl": "-", "mode": "-", "size": size,
                     "error": f"the process running {only} at {size} exited with code {proc.returncode}"})  # fmt: skip
    return rows


def results_path(out: str, env: dict, tiny: bool) -> Path:
    path = Path(out)
    if path.suffix == ".json":
        return path
    slug = re.sub(r"[^a-z0-9]+", "-", env["card"].lower()).strip("-")
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    return path / f"{slug}_{stamp}{'_tiny' if tiny else ''}.json"


def write_record(path: Path, record: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(record, indent=1))
    os.replace(tmp, path)


@entry_point
def main(argv=None) -> dict:
    # Tables to stdout; the per-op scripts' own basicConfig calls then do nothing.
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stdout)
    from bench import floor, summarize
    from bench._common import cuda_usable, environment, parse_args, parse_size, print_table, reset_rng_capture_flag

    t_start = time.perf_counter()
    args = parse_args(__doc__.splitlines()[0], argv, _add_arguments)
    given = " ".join(sys.argv[1:] if argv is None else argv)
    reps_given = "--reps" in given
    if args.tiny:
        # A smoke test on shared CI cores: with more threads than free cores, OpenMP's spin-waits
        # make the CPU convolutions 10-20x slower.
        torch.set_num_threads(1)
    parts, run_train = select(args.only)
    sizes = TINY_SIZES if args.tiny else SIZES
    if args.sizes:
        sizes = [parse_size(s) for s in args.sizes.split(",")]
    device = args.device
    if args.out is None and not args.tiny:
        args.out = str(Path(__file__).resolve().parent / "results")

    # Each part compiles its references anew (a reset between parts); never let dynamo fall back
    # to eager because a reference was compiled for many sizes.
    for knob in ("recompile_limit", "cache_size_limit"):
        if hasattr(torch._dynamo.config, knob):
            setattr(torch._dynamo.config, knob, max(64, getattr(torch._dynamo.config, knob)))

    env = environment(device)
    bandwidth = floor.measure_copy_bandwidth(device, nbytes=16 * 2**20 if args.tiny else None)
    log.info("copy bandwidth: %.1f GB/s (read + write)", bandwidth["gb_per_s"])
    record = {
        "benchmark": "all",
        "environment": env,
        "args": {k: str(v) if isinstance(v, torch.device) else v for k, v in vars(args).items()},
        "shapes": {"sizes_BxHxW": [size_name(s) for s in sizes], "channels": {"image": 3, "flow": 2}, "cspn_steps": 16},
        "copy_bandwidth": bandwidth,
        "floors": {op: {k: p.formula() for k, p in passes.items()} for op, passes in floor.FLOORS.items()},
        "results": [],
        "skipped": [],
        "part_seconds": [],
        "complete": False,
    }
    path = results_path(args.out, env, args.tiny) if args.out else None

    def elapsed():
        return time.perf_counter() - t_start

    def save():
        if path is not None:
            write_record(path, record)

    last_duration: dict[str, float] = {}
    isolate = args.isolate

    def check_cuda(name: str, size: str) -> None:
        """After a part: is the CUDA state still usable here? If not, isolate the later parts."""
        nonlocal isolate
        if device.type != "cuda" or isolate:
            return
        with contextlib.suppress(Exception):  # in case a part left a side stream current
            torch.cuda.set_stream(torch.cuda.default_stream(device))
        problem = cuda_usable(device)
        if problem:
            log.error("after %s at %s the device fails (%s); resetting the CUDA RNG's capture flag",
                      name, size, problem)  # fmt: skip
            try:
                reset_rng_capture_flag(device)
            except Exception as e:
                log.error("the reset failed: %s: %s", type(e).__name__, e)
            problem = cuda_usable(device)
        if problem:
            log.error("the CUDA state stays broken (%s): every later part runs in a process of its own", problem)
            record["isolated_after"] = {"part": name, "size": size, "problem": problem}
            isolate = True

    def run_part(name: str, size: str, fn, only: str, child_size: str) -> None:
        """Run ``fn`` (here, or as ``--only <only> --sizes <child_size>`` in a new process)."""
        estimate = last_duration.get(name, 0.0)
        if args.budget_s and elapsed() + estimate > args.budget_s:
            log.warning("skipping %s at %s: %.0f s used, the last size took %.0f s, budget %.0f s",
                        name, size, elapsed(), estimate, args.budget_s)  # fmt: skip
            record["skipped"].append({"part": name, "size": size})
            return
        log.info("== %s at %s (%.0f s elapsed)", name, size, elapsed())
        t0 = time.perf_counter()
        try:
            if isolate:
                timeout = None if not args.budget_s else max(120.0, args.budget_s - elapsed() + 120.0)
                rows = run_in_child(only, child_size, args, reps_given, timeout)
            else:
                rows = fn()
        except Exception as e:  # one broken part must not lose the others
            log.exception("%s at %s failed", name, size)
            rows = [{"impl": "-", "mode": "-", "size": size, "error": f"{type(e).__name__}: {e}"}]
        for r in rows:
            r.setdefault("op", SINGLE_OP.get(name, name))
            r["part"] = name
        floor.annotate(rows, bandwidth["gb_per_s"])
        record["results"] += rows
        last_duration[name] = time.perf_counter() - t0
        record["part_seconds"].append({"part": name, "size": size, "seconds": last_duration[name]})
        torch._dynamo.reset()
        check_cuda(name, size)
        if device.type == "cuda" and not isolate:
            torch.cuda.empty_cache()
        save()

    for k, size in enumerate(sizes):
        reps = args.reps if "--reps" in given or device.type != "cuda" else REPS.get(size, DEFAULT_REPS)
        sub_argv = ["--device", str(device), "--reps", str(reps), "--warmup", str(args.warmup)]
        sub_argv += ["--tiny"] if args.tiny else []
        for part, ops in parts + [(None, None)]:
            if k == 0 and run_train and (part is None or part.name in TRAIN_BEFORE):
                from bench import bench_train_step

                train_argv = ["--device", str(device)] + (["--tiny"] if args.tiny else [])
                run_part(TRAIN_STEP, "config", lambda: bench_train_step.main(train_argv), TRAIN_STEP, size_name(size))
                run_train = False
            if part is not None:
                only = part.name if ops == set(part.ops) else ",".join(sorted(ops))
                run_part(part.name, size_name(size), lambda: _with_size(part, size, lambda: part.run(sub_argv, ops)),
                         only, size_name(size))  # fmt: skip

    record["complete"] = True
    record["seconds"] = elapsed()
    save()
    # What failed or was skipped first, the tables last (a console keeps the last lines).
    for line in summarize.failures(record["results"]):
        log.warning("failed: %s", line[:200])
    for line in summarize.not_run(record["results"]):
        log.info("not run: %s", line)
    if record["skipped"]:
        todo = sorted({s["part"] for s in record["skipped"]})
        todo_sizes = sorted({s["size"] for s in record["skipped"] if s["part"] != TRAIN_STEP})
        command = f"PYTHONPATH=. python bench/bench_all.py --out {args.out} --only {','.join(todo)}"
        command += f" --sizes {','.join(todo_sizes)}" if todo_sizes else ""
        log.warning("skipped for time: %s; run them with (then summarize both files):\n  %s",
                    record["skipped"], command)
    log.info("\n== bench_all: combined results on %s (median ms; x_*: speed-up of the fastest Warp variant over "
             "each PyTorch kind; floor%%: floor at %.0f GB/s / fastest Warp time) ==",
             env["card"], bandwidth["gb_per_s"])  # fmt: skip
    log.info(summarize.text_table(summarize.summary_rows(record["results"])))
    train = summarize.train_rows(record["results"])
    if train:
        log.info("\n== training step (stage 3), ops warp vs torch ==")
        print_table(train, summarize.TRAIN_COLUMNS)
    if args.tiny:
        log.info("(--tiny: CPU timings of tiny sizes, a smoke test, not a speed measurement)")
    log.info("%.0f s in all%s", record["seconds"], f"; wrote {path}" if path else "")
    return record


if __name__ == "__main__":
    main()
