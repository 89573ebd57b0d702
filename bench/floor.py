"""The memory floor of each op: the bytes it must move at least once, over the copy bandwidth.

An op's floor is the time a kernel would take that reads each of its inputs once and writes each of
its outputs once, at the bandwidth of a large device-to-device copy measured in the same run
(bytes read plus bytes written, :func:`measure_copy_bandwidth`). No implementation can beat it by
more than what caches give back; ``floor_share = floor_ms / median_ms`` says how close a
measurement comes (1 = at the floor).

:data:`FLOORS` is the one table of what each pass moves, per pixel, as channel counts: ``C`` is the
benchmark's channel count (3 for images, 2 for flow), a number is fixed by the op (or, for the
losses, by how the benchmark calls them: 2-channel flows, a 1-channel mask, an RGB guide). A pass
moves ``sum(channels) * B * H * W * 4`` bytes in float32. Per-batch matrices (K, K_inv, T_src_tgt)
and scalars (a loss, berHu's threshold) are left out: under 0.01 % of any size benchmarked.

* ``fwd``: the forward's inputs and outputs;
* ``bwd``: the upstream gradient, the forward inputs the gradient depends on, the input gradients;
* ``fwd+bwd``: both passes (the backward needs the upstream gradient, so the two cannot fuse into
  one read of the inputs); ``fwd+bwd(flow)``: the warp with a gradient for the flow only.

The CSPN floor ignores its 16 steps: a kernel that kept the whole propagation on chip would reach
it; real ones re-read the field every step or two, so its share is expected to be far below 1.

    PYTHONPATH=. python bench/floor.py             # the table as markdown (for BENCHMARKS.md)
    PYTHONPATH=. python bench/floor.py --measure   # also measure the copy bandwidth here
"""
from __future__ import annotations

import dataclasses

import torch

from cli import ArgumentParser, entry_point

C = "C"  # the benchmark's channel count


@dataclasses.dataclass(frozen=True)
class Pass:
    """What one pass reads and writes, per pixel: tensor name -> channels (an int or ``C``)."""

    reads: dict
    writes: dict

    def channels(self, c: int | None) -> int:
        total = 0
        for name, n in {**self.reads, **self.writes}.items():
            if n == C and c is None:
                raise ValueError(f"the floor of this pass needs the channel count C (tensor {name!r})")
            total += c if n == C else n
        return total

    def formula(self) -> str:
        """E.g. ``read image (C) + flow (2); write warped (C) + valid (1) = 2C + 3``."""
        sides = []
        for verb, tensors in (("read", self.reads), ("write", self.writes)):
            if tensors:
                sides.append(f"{verb} " + " + ".join(f"{k} ({v})" for k, v in tensors.items()))
        n_c = sum(1 for v in {**self.reads, **self.writes}.values() if v == C)
        const = sum(v for v in {**self.reads, **self.writes}.values() if v != C)
        total = " + ".join(p for p in (f"{n_c}C" if n_c > 1 else "C" if n_c else "", str(const) if const else "") if p)
        return "; ".join(sides) + f" = {total}"


# op -> pass -> what it moves. Gradients are listed for the inputs the benchmarks differentiate.
FLOORS: dict[str, dict[str, Pass]] = {
    "bilinear_warp": {
        "fwd": Pass({"image": C, "flow": 2}, {"warped": C, "valid": 1}),
        "bwd": Pass({"grad_warped": C, "image": C, "flow": 2}, {"grad_image": C, "grad_flow": 2}),
        "bwd(flow)": Pass({"grad_warped": C, "image": C, "flow": 2}, {"grad_flow": 2}),
    },
    "ssim": {
        "fwd": Pass({"x": C, "y": C}, {"dssim": C}),
        "bwd": Pass({"grad": C, "x": C, "y": C}, {"grad_x": C, "grad_y": C}),
    },
    "photometric_error": {
        "fwd": Pass({"target": C, "warped": C}, {"error": 1}),
        "bwd": Pass({"grad": 1, "target": C, "warped": C}, {"grad_target": C, "grad_warped": C}),
    },
    "berhu": {  # flows pred, target (2), mask (1), gradient to pred
        "fwd": Pass({"pred": 2, "target": 2, "mask": 1}, {}),
        "bwd": Pass({"pred": 2, "target": 2, "mask": 1}, {"grad_pred": 2}),
    },
    "edge_aware_smoothness": {  # a flow field (2) guided by an RGB image (3), gradient to the field
        "fwd": Pass({"field": 2, "image": 3}, {}),
        "bwd": Pass({"field": 2, "image": 3}, {"grad_field": 2}),
    },
    "backproject": {
        "fwd": Pass({"depth": 1}, {"points": 3}),
        "bwd": Pass({"grad_points": 3, "depth": 1}, {"grad_depth": 1}),
    },
    "rigid_flow": {  # the benchmark times the flow output only (valid is not differentiable)
        "fwd": Pass({"depth": 1}, {"flow": 2}),
        "bwd": Pass({"grad_flow": 2, "depth": 1}, {"grad_depth": 1}),
    },
    "depth_normals": {
        "fwd": Pass({"depth": 1}, {"normals": 3}),
        "bwd": Pass({"grad_normals": 3, "depth": 1}, {"grad_depth": 1}),
    },
    "cspn_propagate": {
        "fwd": Pass({"flow0": C, "affinity": 8, "seeds": C, "seed_mask": 1}, {"flow": C}),
        "bwd": Pass(
            {"grad_flow": C, "flow0": C, "affinity": 8, "seeds": C, "seed_mask": 1},
            {"grad_flow0": C, "grad_affinity": 8},
        ),
    },
}

# A benchmark mode -> the passes it runs.
MODE_PASSES = {
    "fwd": ("fwd",),
    "bwd": ("bwd",),
    "fwd+bwd": ("fwd", "bwd"),
    "fwd+bwd(flow)": ("fwd", "bwd(flow)"),
}


def floor_bytes(op: str, mode: str, B: int, H: int, W: int, C: int | None = None, itemsize: int = 4) -> int:
    """Bytes that ``mode`` of ``op`` must move at least once at (B, C, H, W)."""
    if op not in FLOORS:
        raise KeyError(f"no floor for op {op!r}; known: {sorted(FLOORS)}")
    if mode not in MODE_PASSES or any(p not in FLOORS[op] for p in MODE_PASSES[mode]):
        raise KeyError(f"no floor for mode {mode!r} of {op}; known: {[m for m in MODE_PASSES if has_floor(op, m)]}")
    return sum(FLOORS[op][p].channels(C) for p in MODE_PASSES[mode]) * B * H * W * itemsize


def has_floor(op: str, mode: str) -> bool:
    return op in FLOORS and mode in MODE_PASSES and all(p in FLOORS[op] for p in MODE_PASSES[mode])


def measure_copy_bandwidth(device: torch.device, nbytes: int | None = None, reps: int = 20, warmup: int = 3) -> dict:
    """Bandwidth of ``dst.copy_(src)`` in GB/s, counting bytes read plus bytes written.

    ``nbytes`` (per buffer) defaults to 1 GiB on CUDA (far past the L2 cache, so the figure is the
    DRAM's) and 64 MiB on the CPU. The median over ``reps`` copies, timed as every benchmark is.
    """
    from bench._common import time_ms

    device = torch.device(device)
    if nbytes is None:
        nbytes = 2**30 if device.type == "cuda" else 64 * 2**20
    n = nbytes // 4
    src = torch.rand(n, device=device)
    dst = torch.empty_like(src)
    t = time_ms(lambda i: dst.copy_(src), 1, device, reps, warmup)
    moved = 2 * n * 4
    result = {"bytes_per_copy": moved, "median_ms": t["median_ms"], "min_ms": t["min_ms"], "reps": reps}
    result["gb_per_s"] = moved / (t["median_ms"] * 1e-3) / 1e9
    del src, dst
    if device.type == "cuda":
        torch.cuda.empty_cache()
    return result


def annotate(rows: list[dict], gb_per_s: float) -> None:
    """Add ``floor_bytes``, ``floor_ms`` and ``floor_share`` (floor / median) to each row with a floor."""
    for r in rows:
        if not has_floor(r.get("op", ""), r.get("mode", "")):
            continue
        nbytes = floor_bytes(r["op"], r["mode"], r["B"], r["H"], r["W"], r.get("C"))
        r["floor_bytes"] = nbytes
        r["floor_ms"] = nbytes / (gb_per_s * 1e9) * 1e3
        if r.get("median_ms"):
            r["floor_share"] = r["floor_ms"] / r["median_ms"]


def markdown_table() -> str:
    """The floor formulas, one line per op and pass, as a markdown table."""
    lines = ["| op | pass | moves per pixel (channels; x B·H·W·4 bytes) |", "| --- | --- | --- |"]
    for op, passes in FLOORS.items():
        for name, p in passes.items():
            lines.append(f"| `{op}` | {name} | {p.formula()} |")
    return "\n".join(lines)


@entry_point
def main(argv=None):
    from bench._common import parse_device

    p = ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--measure", action="store_true", help="measure the copy bandwidth on --device")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = p.parse_args(argv)
    device = parse_device(args.device)
    print(markdown_table())
    if args.measure:
        bw = measure_copy_bandwidth(device)
        gib = bw["bytes_per_copy"] / 2**30
        print(f"\ncopy bandwidth on {args.device}: {bw['gb_per_s']:.1f} GB/s (read + write, {gib:.2f} GiB per copy)")


if __name__ == "__main__":
    main()
