"""Benchmark of kernels.photometric (ssim, photometric_error) against the plain-torch references.

Times the forward, the backward (of a forward done beforehand) and both, gradients to both images,
at 8x192x256, 32x192x256 and 4x480x640, C = 3, float32, for each op and

* ``warp``           the Warp op, eager (its default ``pixel`` kernels: one thread per output, the
  backward in two kernels through a statistics buffer);
* ``warp-rows``      the Warp op with ``kernels.photometric.VARIANT = "rows"`` (one thread per 8 rows
  of a column, the backward in one kernel), eager;
* ``torch``          ``kernels.reference.ssim_ref`` / ``photometric_error_ref`` (monodepth2's
  avg_pool2d formulation), eager;
* on CUDA also ``warp+graph`` / ``warp-rows+graph`` / ``torch+graph`` (captured once per input set in a CUDA graph and
  replayed) and ``torch.compile`` (the reference compiled by inductor).

Each case first checks the Warp ops against the references (max relative error of the output and of
both gradients), so a first run on a new device doubles as a smoke test. Both ops' input sets of a
size are made before either is captured.

    PYTHONPATH=. python bench/bench_ssim.py --tiny           # CPU, tiny size, seconds
    PYTHONPATH=. python bench/bench_ssim.py --out            # GPU, JSON into bench/results/
"""
from __future__ import annotations

import logging
import sys

import torch

from cli import entry_point

log = logging.getLogger("bench_ssim")

CASES = [(8, 3, 192, 256), (32, 3, 192, 256), (4, 3, 480, 640)]
TINY_CASES = [(2, 3, 12, 16)]
MODES = ("fwd", "bwd", "fwd+bwd")
OPS = ("ssim", "photometric_error")


def make_inputs(B, C, H, W, dtype=torch.float32, device="cpu", noise=0.1, requires_grad=True, seed=0):
    """A target image in [0, 1] and a 'warped' image: the target plus ``noise`` (std), clipped to [0, 1]."""
    g = torch.Generator().manual_seed(seed)
    target = torch.rand(B, C, H, W, generator=g, dtype=dtype)
    warped = (target + noise * torch.randn(B, C, H, W, generator=g, dtype=dtype)).clamp(0, 1)
    return target.to(device).requires_grad_(requires_grad), warped.to(device).requires_grad_(requires_grad)


def _max_rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.detach(), b.detach()
    return float((a - b).abs().max()) / max(float(b.abs().max()), 1.0)


def check_case(impl, ref, inputs) -> dict:
    """Max relative error of the op's output and gradients against the reference on one input set."""
    out_ref = ref(*inputs)
    grad_out = torch.randn_like(out_ref)
    g_ref = torch.autograd.grad(out_ref, inputs, grad_out)
    out = impl(*inputs)
    g = torch.autograd.grad(out, inputs, grad_out)
    return {"err_out": _max_rel_err(out, out_ref), **{f"err_grad_{k}": _max_rel_err(g[k], g_ref[k]) for k in (0, 1)}}


def runners(impl, sets, grads, mode):
    """``fn(i)`` running ``mode`` of ``impl`` on input set ``i``."""
    if mode == "fwd":
        return lambda i: impl(*sets[i])
    if mode == "fwd+bwd":
        return lambda i: torch.autograd.grad(impl(*sets[i]), sets[i], grads[i])
    if mode == "bwd":
        outs = [impl(*s) for s in sets]  # on the current stream: the graph capture's, if any
        return lambda i: torch.autograd.grad(outs[i], sets[i], grads[i], retain_graph=True)
    raise ValueError(f"mode must be one of {MODES}, got {mode!r}")


def _variant(op: str, variant: str):
    """The Warp op with ``kernels.photometric.VARIANT`` set for the call (its backward runs the
    variant the forward ran)."""
    import kernels.photometric as photometric

    def run(a, b):
        saved = photometric.VARIANT
        photometric.VARIANT = variant
        try:
            return getattr(photometric, op)(a, b)
        finally:
            photometric.VARIANT = saved

    return run


def implementations(op: str, device: torch.device) -> dict:
    """name -> (function (a, b) -> output, captured in a CUDA graph?) for ``op``."""
    import kernels.reference as reference
    import kernels.photometric as ssim

    impl, ref = getattr(ssim, op), getattr(reference, f"{op}_ref")
    rows = _variant(op, "rows")
    impls = {"warp": (impl, False), "warp-rows": (rows, False), "torch": (ref, False)}
    if device.type == "cuda":
        impls["warp+graph"] = (impl, True)
        impls["warp-rows+graph"] = (rows, True)
        impls["torch+graph"] = (ref, True)
        impls["torch.compile"] = (torch.compile(ref, dynamic=False), False)
    return impls


def prepare(shape, device: torch.device, impls) -> tuple[list, list, int]:
    """Input sets at ``shape``, an upstream gradient per set (shaped like ``impls``' output), their number."""
    # bench._common is imported here, not at the top: the tests import make_inputs from this file.
    from bench._common import n_sets_for, tensor_bytes

    B, C, H, W = shape
    probe = make_inputs(B, C, H, W, device=device)
    n_sets = n_sets_for(2 * tensor_bytes(*probe), device)  # inputs + gradients
    sets = [probe] + [make_inputs(B, C, H, W, device=device, seed=i) for i in range(1, n_sets)]
    out_shape = impls["torch"][0](*probe).shape
    return sets, [torch.randn(out_shape, device=device) for _ in sets], n_sets


def bench_case(op, shape, args, impls, prepared=None) -> list[dict]:
    from bench._common import cuda_graph, time_ms

    device = args.device
    B, C, H, W = shape
    sets, grads, n_sets = prepared or prepare(shape, device, impls)
    base = {"op": op, "B": B, "C": C, "H": H, "W": W, "dtype": "float32", "n_sets": n_sets}
    errs = check_case(impls["warp"][0], impls["torch"][0], sets[0])
    log.info("%s %s: warp vs reference max rel. error %s", op, shape, {k: f"{v:.1e}" for k, v in errs.items()})
    errs_rows = check_case(impls["warp-rows"][0], impls["torch"][0], sets[0])
    log.info("%s %s: warp-rows vs reference %s", op, shape, {k: f"{v:.1e}" for k, v in errs_rows.items()})
    rows = []
    for name, (impl, graphed) in impls.items():
        for mode in MODES:
            row = dict(base, impl=name, mode=mode)
            fn = None
            try:
                if graphed:
                    # Capture on the graph's side stream; "bwd" runs its untimed forward there too, so
                    # autograd puts the backward on the capturing stream.
                    stream = torch.cuda.Stream(device)
                    stream.wait_stream(torch.cuda.current_stream(device))
                    with torch.cuda.stream(stream):
                        fn = runners(impl, sets, grads, mode)
                    torch.cuda.current_stream(device).wait_stream(stream)
                    fn = cuda_graph(fn, n_sets, device, stream=stream)
                else:
                    fn = runners(impl, sets, grads, mode)
                row.update(time_ms(fn, n_sets, device, args.reps, args.warmup))
            except Exception as e:  # one failing variant (say a capture) must not lose the others
                log.exception("%s %s %s %s failed", op, shape, name, mode)
                row["error"] = f"{type(e).__name__}: {e}"
            rows.append(row)
            del fn
    ref_ms = {r["mode"]: r.get("median_ms") for r in rows if r["impl"] == "torch"}
    best_torch = {}
    for r in rows:
        if not r["impl"].startswith("warp") and r.get("median_ms"):
            best_torch[r["mode"]] = min(best_torch.get(r["mode"], float("inf")), r["median_ms"])
    for r in rows:
        if r.get("median_ms"):
            if ref_ms.get(r["mode"]):
                r["speedup_vs_torch"] = ref_ms[r["mode"]] / r["median_ms"]
            r["speedup_vs_best_torch"] = best_torch[r["mode"]] / r["median_ms"]
        r.update(errs_rows if r["impl"].startswith("warp-rows") else errs)
    return rows


@entry_point
def main(argv=None):
    # The table goes to stdout (bench._common logs it; its basicConfig would pick stderr).
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stdout)
    from bench._common import parse_args, print_table, write_json

    args = parse_args(__doc__.splitlines()[0], argv)
    cases = TINY_CASES if args.tiny else CASES
    impls = {op: implementations(op, args.device) for op in OPS}
    rows = []
    for shape in cases:
        # Both ops' inputs before any capture: a capture that fails cannot reach them.
        prepared = {op: prepare(shape, args.device, impls[op]) for op in OPS}
        for op in OPS:
            try:
                rows += bench_case(op, shape, args, impls[op], prepared.pop(op))
            except Exception as e:  # one op's failure must not lose the other's rows
                log.exception("%s %s failed", op, shape)
                B, C, H, W = shape
                rows.append({"op": op, "B": B, "C": C, "H": H, "W": W, "impl": "-", "mode": "-",
                             "error": f"{type(e).__name__}: {e}"})  # fmt: skip
            if args.device.type == "cuda":
                torch.cuda.empty_cache()
    cols = [
        "op", "B", "H", "W", "impl", "mode",
        "median_ms", "min_ms", "speedup_vs_torch", "speedup_vs_best_torch", "error",
    ]
    print_table(rows, cols)
    if args.tiny:
        log.info("(--tiny: CPU timings of a tiny size, a smoke test, not a speed measurement)")
    write_json(args.out, "ssim", rows, args)
    return rows


if __name__ == "__main__":
    main()
