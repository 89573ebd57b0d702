"""Where the time of each op goes: GPU kernels (torch.profiler) and host (cProfile), eager fwd+bwd.

For each op at one size: the per-call GPU time of every kernel it launches (Warp's and torch's, e.g.
the memset of a zero-initialised gradient), the wall time of an eager call, and the host functions
that take the most time per call. This is the diagnosis that goes with ``bench/``'s timings.

    PYTHONPATH=. python bench/profile_ops.py --size 8x192x256 --out DIR       # GPU
    PYTHONPATH=. python bench/profile_ops.py --size 2x24x32 --device cpu      # host side only
    ncu ... python bench/profile_ops.py --iters 1 --no-profile       # the ops alone, for ncu
    python bench/profile_ops.py --ncu-summary ncu.csv                  # one line per kernel of ncu's CSV

``bench/gpu_bench.sh a`` runs ncu with the metrics of ``NCU_METRICS`` over every Warp kernel.
"""
from __future__ import annotations

import cProfile
import io
import json
import pstats
import time
from pathlib import Path

import torch

import kernels
from cli import ArgumentParser, UserError, blame_user, entry_point
from kernels import reference


def make_cases(B, H, W, device):
    g = torch.Generator().manual_seed(0)

    def r(*shape, scale=1.0, offset=0.0):
        return (torch.rand(*shape, generator=g) * scale + offset).to(device)

    K = torch.tensor([[0.6 * W, 0, (W - 1) / 2], [0, 0.6 * W, (H - 1) / 2], [0, 0, 1.0]]).expand(B, 3, 3).contiguous().to(device)
    T = torch.eye(4).expand(B, 4, 4).contiguous().clone()
    T[:, :3, 3] = torch.tensor([0.05, -0.02, 0.03])
    T = T.to(device)
    Kinv = torch.linalg.inv(K)
    img = lambda: r(B, 3, H, W)  # noqa: E731
    return {
        "bilinear_warp": lambda op: ((img().requires_grad_(), (r(B, 2, H, W, scale=6, offset=-3)).requires_grad_()), op),
        "ssim": lambda op: ((img().requires_grad_(), img().requires_grad_()), op),
        "photometric_error": lambda op: ((img().requires_grad_(), img().requires_grad_()), op),
        "cspn_propagate": lambda op: (
            (r(B, 2, H, W).requires_grad_(), (r(B, 8, H, W, scale=2, offset=-1)).requires_grad_(), r(B, 2, H, W),
             (r(B, 1, H, W) < 0.1).float()),
            lambda *a: op(*a, 16),
        ),
        "backproject": lambda op: ((r(B, 1, H, W, scale=4, offset=0.5).requires_grad_(), Kinv), op),
        "rigid_flow": lambda op: ((r(B, 1, H, W, scale=4, offset=0.5).requires_grad_(), K, T), lambda *a: op(*a)[0]),
        "berhu": lambda op: ((r(B, 2, H, W).requires_grad_(), r(B, 2, H, W)), op),
        "edge_aware_smoothness": lambda op: ((r(B, 1, H, W).requires_grad_(), img()), op),
        "depth_normals": lambda op: ((r(B, 1, H, W, scale=4, offset=0.5).requires_grad_(), Kinv), op),
    }


def fwd_bwd(fn, inputs):
    out = fn(*inputs)
    if isinstance(out, tuple):
        out = out[0]
    grads = [t for t in inputs if isinstance(t, torch.Tensor) and t.requires_grad]
    torch.autograd.grad(out, grads, torch.ones_like(out))


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def profile_op(name, impl, make, device, iters, host_top):
    inputs, fn = make(getattr(kernels.ops(impl), name))
    for _ in range(5):
        fwd_bwd(fn, inputs)
    sync(device)
    t0 = time.perf_counter()
    for _ in range(iters):
        fwd_bwd(fn, inputs)
    sync(device)
    wall_ms = (time.perf_counter() - t0) / iters * 1e3
    row = {"op": name, "impl": impl, "wall_ms_per_call": round(wall_ms, 4)}
    acts = [torch.profiler.ProfilerActivity.CPU]
    if device.type == "cuda":
        acts.append(torch.profiler.ProfilerActivity.CUDA)
    with torch.profiler.profile(activities=acts) as prof:
        for _ in range(iters):
            fwd_bwd(fn, inputs)
        sync(device)
    kernels_ = {}
    for e in prof.key_averages():
        dev_us = getattr(e, "self_device_time_total", 0) or 0
        if device.type == "cuda" and dev_us > 0 and e.device_type == torch.autograd.DeviceType.CUDA:
            kernels_[e.key[:90]] = {"us_per_call": round(dev_us / iters, 2), "launches_per_call": e.count / iters}
    row["gpu_kernels"] = dict(sorted(kernels_.items(), key=lambda kv: -kv[1]["us_per_call"]))
    row["gpu_us_per_call"] = round(sum(k["us_per_call"] for k in kernels_.values()), 2)
    pr = cProfile.Profile()
    pr.enable()
    for _ in range(iters):
        fwd_bwd(fn, inputs)
    sync(device)
    pr.disable()
    s = io.StringIO()
    pstats.Stats(pr, stream=s).sort_stats("tottime").print_stats(host_top)
    row["host_profile"] = s.getvalue()
    return row


NCU_METRICS = (
    "gpu__time_duration.sum,launch__registers_per_thread,launch__shared_mem_per_block_static,"
    "launch__shared_mem_per_block_dynamic,launch__occupancy_limit_registers,launch__occupancy_limit_shared_mem,"
    "sm__warps_active.avg.pct_of_peak_sustained_active,sm__throughput.avg.pct_of_peak_sustained_elapsed,"
    "dram__throughput.avg.pct_of_peak_sustained_elapsed,l1tex__throughput.avg.pct_of_peak_sustained_elapsed,"
    "l1tex__t_sector_hit_rate.pct,lts__t_sector_hit_rate.pct,launch__grid_size,launch__block_size"
)


def _short(metric: str) -> str:
    for long, short in ((".avg.pct_of_peak_sustained_elapsed", "%"), (".avg.pct_of_peak_sustained_active", "%"),
                        ("launch__", ""), ("gpu__time_duration.sum", "ns"), ("_per_block", "/blk")):
        metric = metric.replace(long, short)
    return metric


def ncu_summary(path: str) -> list[str]:
    """One line per kernel (its first profiled launch) of an ``ncu --csv`` metrics log."""
    import csv

    with open(path) as f:
        rows = list(csv.reader(line for line in f if line.startswith('"')))
    if not rows:
        return ["no ncu rows"]
    h = rows[0]
    k, m, v, i = (h.index(c) for c in ("Kernel Name", "Metric Name", "Metric Value", "ID"))
    per: dict = {}
    for r in rows[1:]:
        per.setdefault((r[i], r[k].split("(")[0][:60]), {})[r[m]] = r[v]
    lines, seen = [], set()
    for (_, name), metrics in per.items():
        if name not in seen:
            seen.add(name)
            lines.append(name + " " + " | ".join(f"{_short(a)}={b}" for a, b in metrics.items()))
    return lines


@entry_point
def main(argv=None):
    from bench._common import parse_device, parse_size

    p = ArgumentParser(description=__doc__)
    p.add_argument("--size", default="8x192x256")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--only", default=None, help="comma-separated op names")
    p.add_argument("--impls", default="warp,torch")
    p.add_argument("--iters", type=int, default=50)
    p.add_argument("--host-top", type=int, default=18)
    p.add_argument("--no-profile", action="store_true", help="only run the ops (for ncu)")
    p.add_argument("--out", default=None)
    p.add_argument("--ncu-summary", default=None, metavar="CSV", help="summarise an ncu --csv log and exit")
    a = p.parse_args(argv)
    if a.ncu_summary:
        with blame_user(OSError, ValueError):  # no such file; not an ncu --csv log (a column missing)
            print("\n".join(ncu_summary(a.ncu_summary)))
        return
    B, H, W = parse_size(a.size)
    device = parse_device(a.device)
    cases = make_cases(B, H, W, device)
    names = a.only.split(",") if a.only else list(cases)
    if set(names) - set(cases):
        raise UserError(f"--only: unknown {sorted(set(names) - set(cases))}; choose from {list(cases)}")
    if a.no_profile:
        for n in names:
            inputs, fn = cases[n](getattr(kernels, n))
            for _ in range(a.iters):
                fwd_bwd(fn, inputs)
            sync(device)
        return
    rows = []
    for n in names:
        for impl in a.impls.split(","):
            row = profile_op(n, impl, cases[n], device, a.iters, a.host_top)
            rows.append(row)
            print(f"== {n} [{impl}] wall {row['wall_ms_per_call']:.3f} ms/call, GPU kernels {row['gpu_us_per_call']:.1f} us/call")
            for k, v in row["gpu_kernels"].items():
                print(f"   {v['us_per_call']:9.2f} us  x{v['launches_per_call']:.0f}  {k}")
            if impl == "warp":
                print("\n".join(row["host_profile"].splitlines()[:40]))
    if a.out:
        from bench._common import environment

        Path(a.out).mkdir(parents=True, exist_ok=True)
        record = {"environment": environment(device), "size": a.size, "iters": a.iters, "rows": rows}
        (Path(a.out) / f"profile_{a.size}.json").write_text(json.dumps(record, indent=1))


if __name__ == "__main__":
    main()
