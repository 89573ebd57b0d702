"""movingindoor.kernels: differentiable NVIDIA Warp ops for unsupervised depth and flow learning.

A standalone library: it depends on torch, warp-lang and numpy only, and never imports the rest of
the project. Every op takes and returns torch tensors, runs its Warp kernels on the tensors' own
memory (zero-copy, on torch's current CUDA stream), works on CPU and CUDA in float32 and float64,
is differentiable through ``torch.autograd``, usable inside ``torch.compile`` (each op is a
``torch.library.custom_op``; eager calls skip the dispatcher, see ``kernels._warp.WarpOp``), capturable
in CUDA graphs, and has a plain-torch twin ``<op>_ref`` in :mod:`kernels.reference`.

Conventions, obeyed by every op:

* Tensors are (B, C, H, W).
* A pixel is (x = column, y = row), its centre at integer coordinates.
* Flow channel 0 is x, channel 1 is y; ``flow_tgt_src(p) = p_src - p_tgt``.
* ``T_src_tgt`` (B, 4, 4) maps target-camera points to source-camera points.
* ``K`` is (B, 3, 3) in pixels.

Ops (module, determinism):

=========================  =====================  ==========================================
op                         module                 backward
=========================  =====================  ==========================================
``bilinear_warp``          ``kernels.warping``    flow: per pixel; image: atomics (not bit-
                                                  reproducible on the GPU in float32)
``ssim``                   ``kernels.photometric`` gather form, bit-reproducible
``photometric_error``      ``kernels.photometric`` gather form, bit-reproducible
``berhu``                  ``kernels.losses``     per element + torch reductions, reproducible
``edge_aware_smoothness``  ``kernels.losses``     gather form, bit-reproducible
``backproject``            ``kernels.geometry``   per pixel + a matmul reduction, reproducible
``rigid_flow``             ``kernels.geometry``   per pixel + a matmul reduction, reproducible
``depth_normals``          ``kernels.geometry``   gather form, bit-reproducible
``cspn_propagate``         ``kernels.cspn``       gather form, bit-reproducible
=========================  =====================  ==========================================

An op is imported from the module named above; some keep their kernels in modules below them and
re-export every name of theirs: ``kernels.cspn`` (``cspn_step``, ``cspn_tiled``), ``kernels.photometric``
(``ssim_pixel``, ``ssim_rows``), ``kernels.geometry`` (``normals``, ``camera``), ``kernels.losses``
(``smoothness``); ``kernels._funcs`` holds device functions that more than one module uses.

Names resolve lazily, so ``import kernels`` is cheap and Warp initialises on first use.
"""
from __future__ import annotations

import importlib

_HOME = {
    "bilinear_warp": "warping",
    "ssim": "photometric",
    "photometric_error": "photometric",
    "berhu": "losses",
    "edge_aware_smoothness": "losses",
    "backproject": "geometry",
    "rigid_flow": "geometry",
    "depth_normals": "geometry",
    "cspn_propagate": "cspn",
}

__all__ = sorted(_HOME)


def ops(backend: str = "warp"):
    """The op set by name, as a namespace with one attribute per op (same names, same signatures).

    ``"warp"``: the Warp kernels of this package; ``"torch"``: their plain-torch references.
    """
    import types

    if backend == "warp":
        return types.SimpleNamespace(**{n: __getattr__(n) for n in __all__})
    if backend == "torch":
        ref = importlib.import_module(f"{__name__}.reference")
        return types.SimpleNamespace(**{n: getattr(ref, f"{n}_ref") for n in __all__})
    raise ValueError(f"backend must be 'warp' or 'torch', got {backend!r}")


def __getattr__(name: str):
    if name in _HOME:
        return getattr(importlib.import_module(f"{__name__}.{_HOME[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + __all__)
