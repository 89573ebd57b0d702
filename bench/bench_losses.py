"""Benchmark of kernels.losses (berhu, edge_aware_smoothness) against the references.

Times the forward, the backward (of a forward done beforehand) and both, float32, at 8x192x256,
32x192x256 and 4x480x640, as the depth network's losses use them:

* ``berhu``: the rigid-flow loss, pred and target (B, 2, H, W) flows, a (B, 1, H, W) validity mask,
  gradient to pred;
* ``edge_aware_smoothness``: a (B, 2, H, W) flow guided by an RGB image, gradient to the flow;

each as ``warp`` / ``torch`` (eager) and, on CUDA, ``warp+graph`` / ``torch+graph`` (CUDA-graph
replay) and ``torch.compile`` of the reference (the berhu reference masks without host syncs, so
it is captured whole). The loop is bench_geometry.py's.

    PYTHONPATH=. python bench/bench_losses.py --tiny         # CPU, tiny size, seconds
    PYTHONPATH=. python bench/bench_losses.py --out          # GPU, JSON into bench/results/
"""
from __future__ import annotations

import torch

from bench.bench_geometry import OpBench, run_benchmark
from cli import entry_point


def loss_ops() -> list[OpBench]:
    import kernels.reference as ref
    from kernels.losses import berhu, edge_aware_smoothness
    from tests.kernels.test_losses import make_regression, make_smoothness

    f32 = torch.float32

    def flows_and_mask(B, H, W, device):
        pred, target = make_regression(B, 2, H, W, f32, device)
        return pred, target, (torch.rand(B, 1, H, W) > 0.2).to(device, f32)  # drawn on the CPU, as the factories

    return [
        OpBench("berhu", berhu, ref.berhu_ref, flows_and_mask, (0,)),
        OpBench(
            "edge_aware_smoothness",
            edge_aware_smoothness,
            ref.edge_aware_smoothness_ref,
            lambda B, H, W, device: make_smoothness(B, 2, H, W, f32, device),
            (0,),
        ),
    ]


@entry_point
def main(argv=None):
    return run_benchmark("losses", loss_ops(), argv)


if __name__ == "__main__":
    main()
