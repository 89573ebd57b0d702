"""Host time of eager op calls: forward + backward of every op at a size where the work is nothing.

At 1 x 6 x 8 the kernels take microseconds, so the wall time of an eager call is its host side
(input checks, custom-op / autograd machinery, launch packing): what bounds eager training steps
at the paper's size on a GPU (BENCHMARKS.md: 0.5-1.4 ms per op call against 0.03-0.8 ms of GPU
time). Each op's Warp version and its plain-torch reference, in the same process; the median of
``--rounds`` rounds of ``--reps`` calls. Run it in two checkouts to compare commits.

    PYTHONPATH=. python bench/bench_host.py [--device cpu] [--size 1x6x8] [--out DIR]
"""
from __future__ import annotations

import logging
import statistics
import sys
import time

import torch

from bench.profile_ops import fwd_bwd, make_cases
from cli import ArgumentParser, entry_point


def host_times(device: torch.device, size: tuple[int, int, int], reps: int, rounds: int) -> list[dict]:
    import kernels

    B, H, W = size
    rows = []
    for name, make in make_cases(B, H, W, device).items():
        row = {"op": name, "B": B, "H": H, "W": W}
        for impl in ("warp", "torch"):
            inputs, fn = make(getattr(kernels.ops(impl), name))
            for _ in range(max(10, reps // 2)):
                fwd_bwd(fn, inputs)
            runs = []
            for _ in range(rounds):
                if device.type == "cuda":
                    torch.cuda.synchronize(device)
                t = time.perf_counter()
                for _ in range(reps):
                    fwd_bwd(fn, inputs)
                if device.type == "cuda":
                    torch.cuda.synchronize(device)
                runs.append((time.perf_counter() - t) / reps * 1e6)
            row[f"{impl}_us"] = statistics.median(runs)
        row["torch_over_warp"] = row["torch_us"] / row["warp_us"]
        rows.append(row)
    return rows


@entry_point
def main(argv=None) -> list[dict]:
    # The table goes to stdout (bench._common logs it).
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stdout)
    from bench._common import parse_device, parse_size, print_table, write_json

    p = ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--size", default="1x6x8", help="BxHxW")
    p.add_argument("--reps", type=int, default=100)
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--out", default=None, help="folder or .json file for the results")
    args = p.parse_args(argv)
    args.device, args.tiny = parse_device(args.device), False
    rows = host_times(args.device, parse_size(args.size), args.reps, args.rounds)
    logging.getLogger("bench_host").info(
        "eager fwd+bwd per call on %s at %s, median of %d x %d calls (us)", args.device, args.size, args.rounds, args.reps
    )
    print_table(rows, ["op", "warp_us", "torch_us", "torch_over_warp"])
    write_json(args.out, "host", rows, args)
    return rows


if __name__ == "__main__":
    main(sys.argv[1:])
    sys.exit(0)
