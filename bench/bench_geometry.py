"""Benchmark of kernels.geometry (backproject, rigid_flow, depth_normals) against the references.

Times the forward, the backward (of a forward done beforehand) and both, float32, at 8x192x256,
32x192x256 and 4x480x640, for each op and

* ``warp``           the Warp op, eager;
* ``torch``          its plain-torch reference in ``kernels.reference``, eager;
* on CUDA also ``warp+graph`` / ``torch+graph`` (captured once per input set in a CUDA graph and
  replayed) and ``torch.compile`` (the reference compiled by inductor). Every reference is
  capturable (``rigid_flow_ref`` checks K with ``torch.linalg.inv`` in eager calls only, and
  inverts it with ``torch.linalg.inv_ex`` while a graph is captured).

Gradients go where training sends them: depth and K_inv for backproject, depth and T_src_tgt for
rigid_flow, depth for depth_normals. Inputs come from the tests' factories (cameras with fx, fy in
[100, 500], depths in [0.1, 10], poses of a few degrees and cm). Each case first checks the Warp op
against the reference (max relative error of the output and gradients), so a first run on a new
device doubles as a smoke test. Every op's input sets of a size are made before any of them is
captured. This file also holds the benchmark loop that bench_losses.py uses.

    PYTHONPATH=. python bench/bench_geometry.py --tiny       # CPU, tiny size, seconds
    PYTHONPATH=. python bench/bench_geometry.py --out        # GPU, JSON into bench/results/
"""
from __future__ import annotations

import dataclasses
import logging
import sys
from typing import Callable

import torch

from cli import UserError, entry_point

log = logging.getLogger("bench_geometry")

CASES = [(8, 192, 256), (32, 192, 256), (4, 480, 640)]
TINY_CASES = [(2, 12, 16)]
MODES = ("fwd", "bwd", "fwd+bwd")
COLUMNS = [
    "op", "B", "H", "W", "impl", "mode", "median_ms", "min_ms", "speedup_vs_torch", "speedup_vs_best_torch",
    "error", "not_run",
]  # fmt: skip
# Why a reference's forward cannot be captured in a CUDA graph (the modes that run it in the capture
# are then not run for ``torch+graph``; ``bwd`` captures only the backward, and runs).


@dataclasses.dataclass
class OpBench:
    """One op to time: ``warp`` and ``ref`` map ``make(B, H, W, device)``'s inputs to one tensor."""

    name: str
    warp: Callable[..., torch.Tensor]
    ref: Callable[..., torch.Tensor]
    make: Callable[[int, int, int, torch.device], tuple]
    wrt: tuple[int, ...]  # indices of the inputs that get gradients


def geometry_ops() -> list[OpBench]:
    import kernels.reference as ref
    from kernels.geometry import backproject, depth_normals, rigid_flow
    from tests.kernels.test_geometry import make_camera, make_depth, make_pose

    f32 = torch.float32

    def depth_kinv(B, H, W, device):
        return make_depth(B, H, W, f32, device), torch.linalg.inv(make_camera(B, H, W, f32, device))

    def depth_K_T(B, H, W, device):
        return make_depth(B, H, W, f32, device), make_camera(B, H, W, f32, device), make_pose(B, f32, device)

    return [
        OpBench("backproject", backproject, ref.backproject_ref, depth_kinv, (0, 1)),
        OpBench(
            "rigid_flow",
            lambda *a: rigid_flow(*a)[0],
            lambda *a: ref.rigid_flow_ref(*a)[0],
            depth_K_T,
            (0, 2),
        ),
        OpBench("depth_normals", depth_normals, ref.depth_normals_ref, depth_kinv, (0,)),
    ]


def _max_rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.detach(), b.detach()
    return float((a - b).abs().max()) / max(float(b.abs().max()), 1.0)


def _make_sets(op: OpBench, shape, device, n_sets):
    sets = []
    for seed in range(n_sets):
        torch.manual_seed(seed)
        inputs = [t.detach().clone() for t in op.make(*shape, device)]
        for k in op.wrt:
            inputs[k].requires_grad_()
        sets.append(inputs)
    return sets


def _runner(fn, sets, wrt, grads, mode):
    """``run(i)``: ``mode`` of ``fn`` on input set ``i``."""
    targets = [[s[k] for k in wrt] for s in sets]
    if mode == "fwd":
        return lambda i: fn(*sets[i])
    if mode == "fwd+bwd":
        return lambda i: torch.autograd.grad(fn(*sets[i]), targets[i], grads[i])
    if mode == "bwd":
        outs = [fn(*s) for s in sets]  # on the current stream: the graph capture's, if any
        return lambda i: torch.autograd.grad(outs[i], targets[i], grads[i], retain_graph=True)
    raise ValueError(f"mode must be one of {MODES}, got {mode!r}")


def prepare(op: OpBench, shape, device: torch.device) -> tuple[list, list, int]:
    """``op``'s input sets at ``shape`` = (B, H, W), an upstream gradient per set, and their number."""
    from bench._common import n_sets_for, tensor_bytes

    probe = _make_sets(op, shape, device, 1)[0]
    out = op.ref(*probe)
    n_sets = n_sets_for(2 * tensor_bytes(*probe, out), device)  # inputs, outputs and their gradients
    sets = _make_sets(op, shape, device, n_sets)
    return sets, [torch.randn_like(out) for _ in sets], n_sets


def bench_op(op: OpBench, shape, args, prepared=None) -> list[dict]:
    """Rows (one per implementation and mode) for ``op`` at ``shape`` = (B, H, W), on the input sets
    ``prepared`` by :func:`prepare` (made here if not given)."""
    from bench._common import cuda_graph, time_ms

    device = args.device
    sets, grads, n_sets = prepared or prepare(op, shape, device)

    wrt0 = [sets[0][k] for k in op.wrt]
    out_w, out_r = op.warp(*sets[0]), op.ref(*sets[0])
    g_w = torch.autograd.grad(out_w, wrt0, grads[0])
    g_r = torch.autograd.grad(out_r, wrt0, grads[0])
    errs = {"err_out": _max_rel_err(out_w, out_r)}
    errs.update({f"err_grad_{k}": _max_rel_err(a, b) for k, a, b in zip(op.wrt, g_w, g_r)})
    log.info("%s %s: warp vs reference max rel. error %s", op.name, shape, {k: f"{v:.1e}" for k, v in errs.items()})
    del out_w, out_r, g_w, g_r

    impls = {"warp": (op.warp, False), "torch": (op.ref, False)}
    if device.type == "cuda":
        impls["warp+graph"] = (op.warp, True)
        impls["torch+graph"] = (op.ref, True)
        impls["torch.compile"] = (torch.compile(op.ref, dynamic=False), False)
    if getattr(args, "impls", None):
        impls = {k: v for k, v in impls.items() if k in set(args.impls.split(","))}
    B, H, W = shape
    rows = []
    for name, (fn, graphed) in impls.items():
        for mode in MODES:
            row = {"op": op.name, "B": B, "H": H, "W": W, "dtype": "float32", "n_sets": n_sets, "impl": name, "mode": mode}
            run = None
            try:
                if graphed:
                    # The untimed forward of "bwd" runs on the capture stream, so autograd puts the
                    # backward there too.
                    stream = torch.cuda.Stream(device)
                    stream.wait_stream(torch.cuda.current_stream(device))
                    with torch.cuda.stream(stream):
                        run = _runner(fn, sets, op.wrt, grads, mode)
                    torch.cuda.current_stream(device).wait_stream(stream)
                    run = cuda_graph(run, n_sets, device, stream=stream)
                else:
                    run = _runner(fn, sets, op.wrt, grads, mode)
                row.update(time_ms(run, n_sets, device, args.reps, args.warmup))
            except Exception as e:  # one failing variant (a capture, a compile) must not lose the others
                log.warning("%s %s %s %s failed: %s: %s", op.name, shape, name, mode, type(e).__name__, e)
                row["error"] = f"{type(e).__name__}: {str(e)[:200]}"
            rows.append(row)
            del run
    _add_speedups(rows)
    for r in rows:
        r.update(errs)
    return rows


def _failed_row(op: OpBench, shape, e: Exception) -> dict:
    B, H, W = shape
    return {"op": op.name, "B": B, "H": H, "W": W, "impl": "-", "mode": "-", "error": f"{type(e).__name__}: {e}"}


def _add_speedups(rows: list[dict]) -> None:
    eager = {r["mode"]: r.get("median_ms") for r in rows if r["impl"] == "torch"}
    best = {}
    for r in rows:
        if not r["impl"].startswith("warp") and r.get("median_ms"):
            best[r["mode"]] = min(best.get(r["mode"], float("inf")), r["median_ms"])
    for r in rows:
        if r.get("median_ms"):
            if eager.get(r["mode"]):
                r["speedup_vs_torch"] = eager[r["mode"]] / r["median_ms"]
            if best.get(r["mode"]):
                r["speedup_vs_best_torch"] = best[r["mode"]] / r["median_ms"]


def run_benchmark(name: str, ops: list[OpBench], argv=None) -> list[dict]:
    """Time every op at every size; table to stdout, JSON with ``--out``."""
    # The table goes to stdout (bench._common logs it; its basicConfig would pick stderr).
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stdout)
    from bench._common import parse_args, print_table, write_json

    def add_arguments(p):
        p.add_argument("--impls", default=None, help="comma-separated subset of the implementations (default all)")
        p.add_argument("--ops", default=None, help="comma-separated subset of the ops (default all)")

    args = parse_args(f"Benchmark of kernels.{name} against the plain-torch references", argv, add_arguments)
    if args.ops:
        wanted, known = set(args.ops.split(",")), [op.name for op in ops]
        if wanted - set(known):
            raise UserError(f"--ops: unknown {sorted(wanted - set(known))}; choose from {known}")
        ops = [op for op in ops if op.name in wanted]
    rows = []
    for shape in TINY_CASES if args.tiny else CASES:
        # Every op's inputs before any capture: a capture that fails cannot reach them.
        prepared = {}
        for op in ops:
            try:
                prepared[op.name] = prepare(op, shape, args.device)
            except Exception as e:  # one op's failure must not lose the others
                log.exception("%s %s: making the inputs failed", op.name, shape)
                rows.append(_failed_row(op, shape, e))
        for op in ops:
            if op.name not in prepared:
                continue
            try:
                rows += bench_op(op, shape, args, prepared.pop(op.name))
            except Exception as e:
                log.exception("%s %s failed", op.name, shape)
                rows.append(_failed_row(op, shape, e))
            if args.device.type == "cuda":
                torch.cuda.empty_cache()
    print_table(rows, COLUMNS)
    if args.tiny:
        log.info("(--tiny: CPU timings of a tiny size, a smoke test, not a speed measurement)")
    write_json(args.out, name, rows, args)
    return rows


@entry_point
def main(argv=None):
    return run_benchmark("geometry", geometry_ops(), argv)


if __name__ == "__main__":
    main()
