"""Shared benchmark helpers: timing, CUDA-graph capture, the environment record, tables and JSON.

A benchmark builds a few input sets of one size (enough to overflow the GPU's L2 cache, see
:func:`n_sets_for`), wraps each thing to time as ``fn(i)`` running on input set ``i``, and calls
:func:`time_ms`, which rotates through the sets so that no repetition finds the previous one's data
in cache. On CUDA each repetition is timed with its own pair of CUDA events (GPU time from the start
of its first kernel to the end of its last, launch gaps included); on the CPU with
``time.perf_counter``. The reported figure is the median over the repetitions.

Usage pattern (see ``bench/bench_cspn.py``)::

    args = parse_args("what this times")       # --tiny, --out, --reps, --warmup, --device
    t = time_ms(fn, n_sets, device, args.reps, args.warmup)
    mem = memory_mib(lambda: fn(0), device)    # CUDA: peak and held MiB of one call
    graphed = cuda_graph(fn, n_sets, device)   # CUDA only: fn(i) captured once per set, replayed
    rows.append({...})
    print_table(rows, columns)
    write_json(args.out, "cspn", rows, args)
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import logging
import math
import platform
import statistics
import time
from pathlib import Path
from typing import Callable

import torch

log = logging.getLogger(__name__)

RESULTS_DIR = Path(__file__).resolve().parent / "results"


def parse_args(description: str, argv=None, add_arguments: Callable | None = None) -> argparse.Namespace:
    """The common command line: ``--tiny`` (CPU, tiny sizes, seconds), ``--out [PATH]``, ``--reps``...

    ``add_arguments(parser)`` adds a benchmark's own options.
    """
    p = argparse.ArgumentParser(description=description)
    if add_arguments is not None:
        add_arguments(p)
    p.add_argument("--tiny", action="store_true", help="tiny sizes on the CPU, runs in seconds (no speed claims)")
    p.add_argument(
        "--out",
        nargs="?",
        const=str(RESULTS_DIR),
        default=None,
        help="write JSON results: a .json file, or a folder (default bench/results/) for an automatic name",
    )
    p.add_argument("--reps", type=int, default=None, help="timed repetitions per measurement")
    p.add_argument("--warmup", type=int, default=None, help="untimed repetitions before timing")
    p.add_argument("--device", default=None, help="torch device (default: cuda if available, else cpu)")
    args = p.parse_args(argv)
    if args.device is None:
        args.device = "cpu" if args.tiny or not torch.cuda.is_available() else "cuda"
    args.device = torch.device(args.device)
    if args.device.type == "cuda" and args.device.index is None:
        args.device = torch.device("cuda", torch.cuda.current_device())
    if args.reps is None:
        args.reps = 3 if args.tiny else (50 if args.device.type == "cuda" else 5)
    if args.warmup is None:
        args.warmup = 1 if args.tiny else (10 if args.device.type == "cuda" else 1)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    return args


def n_sets_for(set_bytes: int, device: torch.device, min_sets: int = 2, max_sets: int = 8) -> int:
    """How many input sets make the rotation overflow the L2 cache twice over (CUDA); 2 on the CPU."""
    if device.type != "cuda":
        return min_sets
    props = torch.cuda.get_device_properties(device)
    l2 = getattr(props, "L2_cache_size", 50 * 2**20)
    return int(min(max_sets, max(min_sets, math.ceil(2 * l2 / max(set_bytes, 1)))))


def tensor_bytes(*tensors: torch.Tensor) -> int:
    return sum(t.numel() * t.element_size() for t in tensors)


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_ms(fn: Callable[[int], object], n_sets: int, device: torch.device, reps: int, warmup: int) -> dict:
    """Median / min / max wall time in ms of ``fn(i)``, ``i`` rotating over ``range(n_sets)``."""
    for r in range(warmup):
        fn(r % n_sets)
    synchronize(device)
    times = []
    if device.type == "cuda":
        events = [(torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)) for _ in range(reps)]
        for r, (start, end) in enumerate(events):
            start.record()
            fn(r % n_sets)
            end.record()
        torch.cuda.synchronize(device)
        times = [start.elapsed_time(end) for start, end in events]
    else:
        for r in range(reps):
            t0 = time.perf_counter()
            fn(r % n_sets)
            times.append((time.perf_counter() - t0) * 1e3)
    return {"median_ms": statistics.median(times), "min_ms": min(times), "max_ms": max(times), "reps": reps}


def memory_mib(fn: Callable[[], object], device: torch.device) -> dict:
    """CUDA memory of one call of ``fn``: the peak above the start, and what its result keeps alive.

    For a forward, ``held_mib`` is the output plus what autograd saved for the backward. Empty on
    the CPU (not measured there).
    """
    if device.type != "cuda":
        return {}
    synchronize(device)
    before = torch.cuda.memory_allocated(device)
    torch.cuda.reset_peak_memory_stats(device)
    result = fn()
    synchronize(device)
    held = torch.cuda.memory_allocated(device) - before
    peak = torch.cuda.max_memory_allocated(device) - before
    del result
    return {"peak_mib": peak / 2**20, "held_mib": held / 2**20}


def cuda_graph(
    fn: Callable[[int], object],
    n_sets: int,
    device: torch.device,
    warmup: int = 3,
    stream: torch.cuda.Stream | None = None,
):
    """``fn`` captured into one CUDA graph per input set (one shared memory pool); returns replay(i).

    ``fn`` must only launch work on torch's current stream (Warp ops here launch on it) and must
    keep its inputs alive; each graph reuses the addresses it saw at capture. Work that ``fn`` does
    on tensors it creates itself (outputs, autograd buffers) lives in the graphs' pool. ``stream``
    is the side stream to warm up and capture on (a new one by default); pass the stream on which
    ``fn``'s untimed setup ran when autograd must find its backward there.
    """
    if device.type != "cuda":
        raise ValueError(f"CUDA graphs need a CUDA device, got {device}")
    stream = stream or torch.cuda.Stream(device)
    stream.wait_stream(torch.cuda.current_stream(device))
    with torch.cuda.stream(stream):  # warm-up off the default stream, as torch.cuda.graph requires
        for r in range(warmup):
            fn(r % n_sets)
    torch.cuda.current_stream(device).wait_stream(stream)
    torch.cuda.synchronize(device)
    pool = torch.cuda.graph_pool_handle()
    graphs = []
    for i in range(n_sets):
        g = torch.cuda.CUDAGraph()
        with torch.cuda.graph(g, pool=pool, stream=stream):
            fn(i)
        graphs.append(g)
    torch.cuda.synchronize(device)
    return lambda i: graphs[i].replay()


def environment(device: torch.device) -> dict:
    """Card, driver, CUDA, torch, Warp and Python versions for the JSON record."""
    import warp

    env = {
        "device": str(device),
        "torch": torch.__version__,
        "warp": warp.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu": platform.processor() or platform.machine(),
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }
    if device.type == "cuda":
        props = torch.cuda.get_device_properties(device)
        env.update(
            card=props.name,
            card_memory_gib=round(props.total_memory / 2**30, 1),
            cuda_runtime=torch.version.cuda,
            driver=_cuda_driver_version(),
        )
    else:
        env["card"] = "cpu"
    return env


def _cuda_driver_version() -> str | None:
    try:
        from kernels._warp import wp  # the one place Warp is initialised

        v = wp.get_cuda_driver_version()
        return ".".join(str(x) for x in v) if v else None
    except Exception as e:  # the record is informative only; never fail a benchmark on it
        log.warning("could not read the CUDA driver version: %s", e)
        return None


def print_table(rows: list[dict], columns: list[str]) -> None:
    """A plain-text table of ``rows`` (dicts) with the given columns; floats with 3 decimals."""

    def fmt(v):
        if isinstance(v, float):
            return f"{v:.3f}" if abs(v) >= 1e-3 or v == 0 else f"{v:.2e}"
        return "" if v is None else str(v)

    cells = [[fmt(r.get(c)) for c in columns] for r in rows]
    widths = [max([len(c)] + [len(row[i]) for row in cells]) for i, c in enumerate(columns)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(columns, widths))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(v.ljust(w) for v, w in zip(row, widths)) for row in cells]
    log.info("\n".join(lines))


def write_json(out: str | None, name: str, rows: list[dict], args: argparse.Namespace, **extra) -> Path | None:
    """Write ``{"benchmark", "environment", "args", "results", ...}``; ``out`` is a file or a folder."""
    if out is None:
        return None
    env = environment(args.device)
    path = Path(out)
    if path.suffix != ".json":
        card = env["card"].replace(" ", "_").replace("/", "_")
        stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        path = path / f"{name}_{card}{'_tiny' if args.tiny else ''}_{stamp}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    record = {
        "benchmark": name,
        "environment": env,
        "args": {k: str(v) if isinstance(v, torch.device) else v for k, v in vars(args).items()},
        "results": rows,
        **extra,
    }
    path.write_text(json.dumps(record, indent=2))
    log.info("wrote %s", path)
    return path
