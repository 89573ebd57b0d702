"""Benchmark of kernels.cspn.cspn_propagate against the plain-torch reference.

Times the forward, the backward (of a forward done beforehand) and both, at the paper's
8x192x256, at 32x192x256 and at 4x480x640, C = 2, 16 steps, float32, for

* ``warp``           the Warp op as shipped, eager (on CUDA the ``tiled`` kernels: 4 fused steps
  per launch in shared memory, 4 + 4 launches; forward 4 pixels per thread, backward 2);
* ``warp-step``      the ``step`` kernels (two forward steps per launch, the previous default);
* ``torch``          ``kernels.reference.cspn_propagate_ref``, eager;
* on CUDA also ``warp-step1`` (one forward step per launch), ``warp+graph`` /
  ``warp-step+graph`` / ``torch+graph`` (the same call captured once per input set in a CUDA
  graph and replayed) and ``torch.compile`` (the reference compiled by inductor);
* with ``--tiles`` (CUDA) also the other tile geometries, graph-replayed: ``warp-t22+graph``,
  ``warp-t44+graph``, ``warp-t24+graph`` (forward / backward pixels per thread; the default is 4 / 2).

Each case first checks every Warp variant against the reference (max relative error of the output
and of both gradients, in its rows), so a first run on a new device doubles as a smoke test. On
the CPU (``--tiny``) the benchmark turns on Warp's cooperative CPU blocks, so ``warp`` runs the
tiled kernels there too.

    PYTHONPATH=. python bench/bench_cspn.py --tiny           # CPU, tiny size, seconds
    PYTHONPATH=. python bench/bench_cspn.py --out            # GPU, JSON into bench/results/
    PYTHONPATH=. python bench/bench_cspn.py --sizes 8x192x256 --impls warp+graph,warp-step+graph
    PYTHONPATH=. python bench/bench_cspn.py --sizes 8x192x256 --impls warp+graph --tiles
"""
from __future__ import annotations

import logging

import torch

from bench._common import (
    cuda_graph,
    memory_mib,
    n_sets_for,
    parse_args,
    parse_size,
    print_table,
    tensor_bytes,
    time_ms,
    write_json,
)
from cli import UserError, entry_point

log = logging.getLogger("bench_cspn")

CASES = [(8, 2, 192, 256), (32, 2, 192, 256), (4, 2, 480, 640)]
TINY_CASES = [(2, 2, 12, 16)]
STEPS = 16
MODES = ("fwd", "bwd", "fwd+bwd")


def make_inputs(
    B, C, H, W, dtype=torch.float32, device="cpu", seed_ratio=0.1, requires_grad=True, seed=0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """flow0 (B, C, H, W) ~ N(0, 1), affinity (B, 8, H, W) ~ N(0, 1) (random sign), seeds ~ N(0, 1),
    seed_mask (B, 1, H, W) binary with about ``seed_ratio`` ones. flow0 and affinity require grad."""
    g = torch.Generator().manual_seed(seed)
    flow0 = torch.randn(B, C, H, W, generator=g, dtype=dtype)
    affinity = torch.randn(B, 8, H, W, generator=g, dtype=dtype)
    seeds = torch.randn(B, C, H, W, generator=g, dtype=dtype)
    seed_mask = (torch.rand(B, 1, H, W, generator=g) < seed_ratio).to(dtype)
    flow0, affinity, seeds, seed_mask = (t.to(device) for t in (flow0, affinity, seeds, seed_mask))
    return flow0.requires_grad_(requires_grad), affinity.requires_grad_(requires_grad), seeds, seed_mask


def _max_rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.detach(), b.detach()
    return float((a - b).abs().max()) / max(float(b.abs().max()), 1.0)


def check_case(impl, ref, inputs, steps) -> dict:
    """Max relative error of the op's output and gradients against the reference on one input set."""
    out_ref = ref(*inputs, steps)
    grad_out = torch.randn_like(out_ref)
    g_ref = torch.autograd.grad(out_ref, inputs[:2], grad_out)
    out = impl(*inputs, steps)
    g = torch.autograd.grad(out, inputs[:2], grad_out)
    return {
        "err_out": _max_rel_err(out, out_ref),
        "err_grad_flow0": _max_rel_err(g[0], g_ref[0]),
        "err_grad_affinity": _max_rel_err(g[1], g_ref[1]),
    }


def runners(impl, sets, grads, steps, mode):
    """``fn(i)`` running ``mode`` of ``impl`` on input set ``i``."""
    if mode == "fwd":
        return lambda i: impl(*sets[i], steps)
    if mode == "fwd+bwd":
        return lambda i: torch.autograd.grad(impl(*sets[i], steps), sets[i][:2], grads[i])
    if mode == "bwd":
        outs = [impl(*s, steps) for s in sets]  # on the current stream: the graph capture's, if any
        return lambda i: torch.autograd.grad(outs[i], sets[i][:2], grads[i], retain_graph=True)
    raise ValueError(f"mode must be one of {MODES}, got {mode!r}")


def _with(**settings):
    """The Warp op with ``kernels.cspn`` module settings (``VARIANT``, ``STEPS_PER_LAUNCH``,
    ``FWD_TILE_ROWS``, ...) set for the forward call; its backward runs what the forward saw."""
    from kernels import cspn

    def run(*args):
        saved = {k: getattr(cspn, k) for k in settings}
        for k, v in settings.items():
            setattr(cspn, k, v)
        try:
            return cspn.cspn_propagate(*args)
        finally:
            for k, v in saved.items():
                setattr(cspn, k, v)

    return run


def implementations(device: torch.device, tiles: bool = False) -> dict:
    """name -> (function, captured in a CUDA graph); ``tiles``: also the other tile geometries."""
    from kernels.cspn import cspn_propagate
    from kernels.reference import cspn_propagate_ref

    if device.type == "cpu":
        from kernels._warp import wp

        wp.config.enable_cpu_blocks = True  # this process only: lets the tiled kernels run on the CPU
        log.info("CPU: wp.config.enable_cpu_blocks = True, so 'warp' runs the tiled kernels")
    step = _with(VARIANT="step", STEPS_PER_LAUNCH=2)
    impls = {"warp": (cspn_propagate, False), "warp-step": (step, False), "torch": (cspn_propagate_ref, False)}
    if device.type == "cuda":
        impls["warp-step1"] = (_with(VARIANT="step", STEPS_PER_LAUNCH=1), False)
        impls["warp+graph"] = (cspn_propagate, True)
        impls["warp-step+graph"] = (step, True)
        impls["torch+graph"] = (cspn_propagate_ref, True)
        impls["torch.compile"] = (torch.compile(cspn_propagate_ref, dynamic=False), False)
        if tiles:
            for f, b in ((2, 2), (4, 4), (2, 4)):
                impls[f"warp-t{f}{b}+graph"] = (_with(FWD_TILE_ROWS=f, BWD_TILE_ROWS=b), True)
    return impls


def bench_case(shape, steps, args, impls) -> list[dict]:
    device = args.device
    B, C, H, W = shape
    probe = make_inputs(B, C, H, W, device=device)
    n_sets = n_sets_for(tensor_bytes(*probe) + tensor_bytes(probe[0]), device)
    sets = [probe] + [make_inputs(B, C, H, W, device=device, seed=i) for i in range(1, n_sets)]
    grads = [torch.randn_like(s[0]) for s in sets]
    base = {"B": B, "C": C, "H": H, "W": W, "steps": steps, "dtype": "float32", "n_sets": n_sets}
    errs = {}  # per Warp function, checked eagerly (a graphed impl shares its eager twin's check)
    for name, (impl, _) in impls.items():
        if name.startswith("warp") and impl not in errs:
            errs[impl] = check_case(impl, impls["torch"][0], sets[0], steps)
            shown = {k: f"{v:.1e}" for k, v in errs[impl].items()}
            log.info("%s: %s vs reference max rel. error %s", shape, name, shown)
    rows = []
    for name, (impl, graphed) in impls.items():
        for mode in MODES:
            row = dict(base, impl=name, mode=mode, **errs.get(impl, {}))
            fn = None
            try:
                if graphed:
                    # Capture on the graph's side stream; "bwd" runs its untimed forward there too, so
                    # autograd puts the backward on the capturing stream.
                    stream = torch.cuda.Stream(device)
                    stream.wait_stream(torch.cuda.current_stream(device))
                    with torch.cuda.stream(stream):
                        fn = runners(impl, sets, grads, steps, mode)
                    torch.cuda.current_stream(device).wait_stream(stream)
                    fn = cuda_graph(fn, n_sets, device, stream=stream)
                else:
                    fn = runners(impl, sets, grads, steps, mode)
                row.update(time_ms(fn, n_sets, device, args.reps, args.warmup))
                if not graphed and mode != "bwd":  # fwd: held for the backward; fwd+bwd: peak
                    row.update(memory_mib(lambda: fn(0), device))
            except Exception as e:  # one failing variant (say a capture) must not lose the others
                log.exception("%s %s %s failed", shape, name, mode)
                row["error"] = f"{type(e).__name__}: {e}"
            rows.append(row)
            del fn
    ref_ms = {r["mode"]: r.get("median_ms") for r in rows if r["impl"] == "torch"}
    for r in rows:
        if r.get("median_ms") and ref_ms.get(r["mode"]):
            r["speedup_vs_torch"] = ref_ms[r["mode"]] / r["median_ms"]
    return rows


def _add_arguments(p):
    p.add_argument("--impls", default=None, help="comma-separated subset of the implementations (default all)")
    p.add_argument("--sizes", default=None, help="comma-separated BxHxW subset, e.g. 8x192x256 (default all)")
    p.add_argument("--tiles", action="store_true", help="CUDA: also time the other tile geometries (warp-tFB+graph)")


@entry_point
def main(argv=None):
    args = parse_args(__doc__.splitlines()[0], argv, _add_arguments)
    cases = TINY_CASES if args.tiny else CASES
    if args.sizes:
        wanted = {parse_size(s) for s in args.sizes.split(",")}
        have = {(c[0], c[2], c[3]) for c in cases}
        if wanted - have:
            known = ", ".join("x".join(map(str, s)) for s in sorted(have))
            raise UserError(f"--sizes {args.sizes}: this benchmark runs {known} (bench_all.py --sizes runs any size)")
        cases = [c for c in cases if (c[0], c[2], c[3]) in wanted]
    impls = implementations(args.device, tiles=args.tiles)
    if args.impls:
        # The check against the reference needs both of these; --tiles adds its geometries.
        keep = set(args.impls.split(",")) | {"warp", "torch"}
        keep |= {k for k in impls if args.tiles and k.startswith("warp-t")}
        impls = {k: v for k, v in impls.items() if k in keep}
    rows = []
    for shape in cases:
        rows += bench_case(shape, STEPS, args, impls)
        if args.device.type == "cuda":
            torch.cuda.empty_cache()
    cols = ["B", "H", "W", "impl", "mode", "median_ms", "min_ms", "speedup_vs_torch", "held_mib", "peak_mib"]
    cols += ["err_out", "err_grad_affinity", "error"]
    print_table(rows, cols)
    if args.tiny:
        log.info("(--tiny: CPU timings of a tiny size, a smoke test, not a speed measurement)")
    write_json(args.out, "cspn", rows, args)
    return rows


if __name__ == "__main__":
    main()
