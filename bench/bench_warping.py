"""Benchmark of kernels.warping.bilinear_warp against grid_sample and the plain-torch reference.

Times, at 8x192x256, 32x192x256 and 4x480x640, C = 3, float32, zeros padding, flow of 4 px (std):

* ``fwd``, ``bwd`` (of a forward done beforehand), ``fwd+bwd``, each with gradients to the image and
  the flow, and ``fwd+bwd(flow)``: the image is data (the usual case in view synthesis), only the
  flow gets a gradient (the op then skips its atomic image scatter);
* for ``warp`` (the Warp op), ``grid_sample`` (what a strong torch user writes: a cached pixel grid,
  normalised coordinates, ``F.grid_sample(align_corners=True)`` and the same validity mask) and
  ``torch_ref`` (``kernels.reference.bilinear_warp_ref``, explicit gathers), eager;
* on CUDA also ``warp+graph`` / ``grid_sample+graph`` (captured once per input set in a CUDA graph,
  replayed) and ``grid_sample.compile`` / ``torch_ref.compile`` (torch.compile, inductor).

Each case first checks the Warp op against both torch versions (max relative error of the output and
of both gradients), so a first run on a new device doubles as a smoke test.

    PYTHONPATH=. python bench/bench_warping.py --tiny           # CPU, tiny size, seconds
    PYTHONPATH=. python bench/bench_warping.py --out            # GPU, JSON into bench/results/
"""
from __future__ import annotations

import functools
import logging
import sys

import torch
import torch.nn.functional as F

from cli import entry_point

log = logging.getLogger("bench_warping")

CASES = [(8, 3, 192, 256), (32, 3, 192, 256), (4, 3, 480, 640)]
TINY_CASES = [(2, 3, 12, 16)]
MODES = ("fwd", "bwd", "fwd+bwd", "fwd+bwd(flow)")


def make_inputs(B, C, H, W, dtype=torch.float32, device="cpu", flow_scale=4.0, requires_grad=True, seed=0):
    """Random image in [0, 1] and flow of ``flow_scale`` pixels (std), as leaves requiring grad."""
    g = torch.Generator().manual_seed(seed)
    image = torch.rand(B, C, H, W, generator=g, dtype=dtype).to(device)
    flow = (flow_scale * torch.randn(B, 2, H, W, generator=g, dtype=dtype)).to(device)
    return image.requires_grad_(requires_grad), flow.requires_grad_(requires_grad)


def _pixel_grid(H: int, W: int, dtype: torch.dtype, device: torch.device):
    """(1, 2, H, W) pixel centres and the (1, 2, 1, 1) scale to align_corners=True coordinates."""
    y, x = torch.meshgrid(
        torch.arange(H, dtype=dtype, device=device), torch.arange(W, dtype=dtype, device=device), indexing="ij"
    )
    scale = torch.tensor([2 / max(W - 1, 1), 2 / max(H - 1, 1)], dtype=dtype, device=device).view(1, 2, 1, 1)
    return torch.stack([x, y])[None], scale


_cached_pixel_grid = functools.lru_cache(maxsize=8)(_pixel_grid)


def _grid_sample_warp(image, flow, padding, grid_fn):
    B, C, H, W = image.shape
    base, scale = grid_fn(H, W, image.dtype, image.device)
    p = base + flow
    x, y = p[:, 0:1], p[:, 1:2]
    valid = ((x >= 0) & (x <= W - 1) & (y >= 0) & (y <= H - 1)).to(image.dtype)
    grid = (p * scale - 1).permute(0, 2, 3, 1)
    warped = F.grid_sample(image, grid, mode="bilinear", padding_mode=padding, align_corners=True)
    return warped, valid


def grid_sample_warp(image, flow, padding="zeros"):
    """``bilinear_warp`` through ``F.grid_sample`` with a cached pixel grid (H, W > 1)."""
    return _grid_sample_warp(image, flow, padding, _cached_pixel_grid)


def grid_sample_warp_uncached(image, flow, padding="zeros"):
    """The same, building the grid in the call (what torch.compile is given: it folds the grid)."""
    return _grid_sample_warp(image, flow, padding, _pixel_grid)


def _max_rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.detach(), b.detach()
    return float((a - b).abs().max()) / max(float(b.abs().max()), 1.0)


def check_case(impl, ref, inputs) -> dict:
    """Max relative error of the op's outputs and gradients against ``ref`` on one input set."""
    warped_ref, valid_ref = ref(*inputs)
    grad_out = torch.randn_like(warped_ref)
    g_ref = torch.autograd.grad(warped_ref, inputs, grad_out)
    warped, valid = impl(*inputs)
    g = torch.autograd.grad(warped, inputs, grad_out)
    return {
        "err_warped": _max_rel_err(warped, warped_ref),
        "err_valid": _max_rel_err(valid, valid_ref),
        "err_grad_image": _max_rel_err(g[0], g_ref[0]),
        "err_grad_flow": _max_rel_err(g[1], g_ref[1]),
    }


def runners(impl, sets, grads, mode):
    """``fn(i)`` running ``mode`` of ``impl`` on input set ``i``."""
    if mode == "fwd":
        return lambda i: impl(*sets[i])
    if mode == "fwd+bwd":
        return lambda i: torch.autograd.grad(impl(*sets[i])[0], sets[i], grads[i])
    if mode == "fwd+bwd(flow)":
        return lambda i: torch.autograd.grad(impl(sets[i][0].detach(), sets[i][1])[0], sets[i][1], grads[i])
    if mode == "bwd":
        outs = [impl(*s)[0] for s in sets]  # on the current stream: the graph capture's, if any
        return lambda i: torch.autograd.grad(outs[i], sets[i], grads[i], retain_graph=True)
    raise ValueError(f"mode must be one of {MODES}, got {mode!r}")


def implementations(device: torch.device) -> dict:
    """name -> (function (image, flow) -> (warped, valid), captured in a CUDA graph?)."""
    from kernels.reference import bilinear_warp_ref
    from kernels.warping import bilinear_warp

    impls = {
        "warp": (bilinear_warp, False),
        "grid_sample": (grid_sample_warp, False),
        "torch_ref": (bilinear_warp_ref, False),
    }
    if device.type == "cuda":
        impls["warp+graph"] = (bilinear_warp, True)
        impls["grid_sample+graph"] = (grid_sample_warp, True)
        impls["grid_sample.compile"] = (torch.compile(grid_sample_warp_uncached, dynamic=False), False)
        impls["torch_ref.compile"] = (torch.compile(bilinear_warp_ref, dynamic=False), False)
    return impls


def bench_case(shape, args, impls) -> list[dict]:
    # bench._common is imported here, not at the top: the tests import make_inputs from this file.
    from bench._common import cuda_graph, n_sets_for, tensor_bytes, time_ms

    device = args.device
    B, C, H, W = shape
    probe = make_inputs(B, C, H, W, device=device)
    n_sets = n_sets_for(2 * tensor_bytes(*probe), device)  # inputs + outputs / gradients
    sets = [probe] + [make_inputs(B, C, H, W, device=device, seed=i) for i in range(1, n_sets)]
    grads = [torch.randn_like(s[0]) for s in sets]
    base = {"B": B, "C": C, "H": H, "W": W, "dtype": "float32", "padding": "zeros", "n_sets": n_sets}
    errs = {
        f"{k}_vs_{name}": v
        for name in ("grid_sample", "torch_ref")
        for k, v in check_case(impls["warp"][0], impls[name][0], sets[0]).items()
    }
    log.info("%s: warp max rel. error %s", shape, {k: f"{v:.1e}" for k, v in errs.items()})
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
                log.exception("%s %s %s failed", shape, name, mode)
                row["error"] = f"{type(e).__name__}: {e}"
            rows.append(row)
            del fn
    best_torch = {}
    for r in rows:
        if not r["impl"].startswith("warp") and r.get("median_ms"):
            best_torch[r["mode"]] = min(best_torch.get(r["mode"], float("inf")), r["median_ms"])
    gs_ms = {r["mode"]: r.get("median_ms") for r in rows if r["impl"] == "grid_sample"}
    for r in rows:
        if r.get("median_ms"):
            if gs_ms.get(r["mode"]):
                r["speedup_vs_grid_sample"] = gs_ms[r["mode"]] / r["median_ms"]
            r["speedup_vs_best_torch"] = best_torch[r["mode"]] / r["median_ms"]
        r.update(errs)
    return rows


@entry_point
def main(argv=None):
    # The table goes to stdout (bench._common logs it; its basicConfig would pick stderr).
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stdout)
    from bench._common import parse_args, print_table, write_json

    args = parse_args(__doc__.splitlines()[0], argv)
    cases = TINY_CASES if args.tiny else CASES
    impls = implementations(args.device)
    rows = []
    for shape in cases:
        rows += bench_case(shape, args, impls)
        if args.device.type == "cuda":
            torch.cuda.empty_cache()
    cols = [
        "B", "H", "W", "impl", "mode", "median_ms",
        "min_ms", "speedup_vs_grid_sample", "speedup_vs_best_torch", "error",
    ]
    print_table(rows, cols)
    if args.tiny:
        log.info("(--tiny: CPU timings of a tiny size, a smoke test, not a speed measurement)")
    write_json(args.out, "warping", rows, args)
    return rows


if __name__ == "__main__":
    main()
