"""Shared test helpers: the test device, non-contiguous copies, tolerance checks."""
from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"

# The device the op tests run on: MOVINGINDOOR_TEST_DEVICE=cuda runs tests/kernels on the GPU (once
# per card, on the lent machine). Tests draw their inputs on the CPU (seeded generators, so both runs
# see the same values) and move them here; nothing sets torch's default device, which would also
# move the CPU generators' draws and the references' helper tensors.
DEVICE = torch.device(os.environ.get("MOVINGINDOOR_TEST_DEVICE", "cpu"))
ON_CUDA = DEVICE.type == "cuda"
if ON_CUDA and not torch.cuda.is_available():
    raise RuntimeError(f"MOVINGINDOOR_TEST_DEVICE={DEVICE} but torch.cuda.is_available() is False")


def cpu_only(reason: str):
    """Skip a test on a CUDA ``DEVICE``: ``reason`` says why it only holds on the CPU backend."""
    return pytest.mark.skipif(ON_CUDA, reason=f"CPU-only check: {reason}")


# Acceptance tolerances of the ops against their references.
TOL = {torch.float32: 1e-4, torch.float64: 1e-9}


def noncontig(t: torch.Tensor) -> torch.Tensor:
    """The same values as ``t`` in a non-contiguous layout (transposed storage of the last dims)."""
    out = t.transpose(-1, -2).contiguous().transpose(-1, -2)
    assert not out.is_contiguous() or t.shape[-1] == 1 or t.shape[-2] == 1
    return out


def assert_close(actual: torch.Tensor, expected: torch.Tensor, dtype: torch.dtype | None = None, name: str = ""):
    """Relative agreement: max |a - e| <= tol * max(|e|.max(), 1), tol from TOL by dtype."""
    dtype = dtype or expected.dtype
    tol = TOL[dtype]
    assert actual.shape == expected.shape, f"{name}: shape {actual.shape} vs {expected.shape}"
    assert torch.isfinite(actual).all() == torch.isfinite(expected).all(), f"{name}: non-finite mismatch"
    scale = max(float(expected.abs().max()) if expected.numel() else 0.0, 1.0)
    err = float((actual - expected).abs().max()) if expected.numel() else 0.0
    assert err <= tol * scale, f"{name}: max abs error {err:.3e} > {tol:.0e} * {scale:.3e}"


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(int(os.environ.get("TEST_SEED", "0")))


def shared_data(sub: str) -> Path:
    """Path of a sample in ../shared/data, or skip the test with a clear reason."""
    p = SHARED_DATA / sub
    if not p.exists():
        pytest.skip(f"real-data sample {p} is absent (it ships beside the repository as ../shared/data)")
    return p
