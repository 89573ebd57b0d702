"""scripts/parallax_budget.py: a pair's parallax (its true flow minus the flow its rotation alone gives) against a
per-pixel numpy projection, zero under a pure rotation and the whole flow under a pure translation, the EPE of a
flow off by a known vector; the command's table on a tiny synthetic set."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from data import synthetic
from models.transforms import pose_vec_to_mat

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "scripts"))
import parallax_budget  # noqa: E402


def _case(H=11, W=17, seed=0, rot=0.04, trans=0.2):
    g = torch.Generator().manual_seed(seed)
    depth = 1 + 4 * torch.rand(1, H, W, generator=g, dtype=torch.float64)
    depth[0, 3, 5] = 0  # no depth: not counted
    K = torch.tensor([[14.0, 0.0, 8.3], [0, 15.0, 4.9], [0, 0, 1]], dtype=torch.float64)
    T = pose_vec_to_mat(rot * torch.randn(1, 3, generator=g, dtype=torch.float64),
                        trans * torch.randn(1, 3, generator=g, dtype=torch.float64))[0]
    return depth, K, T


def _numpy_budget(depth, K, T):
    d, K, T = depth[0].numpy(), K.numpy(), T.numpy()
    flows, pars = [], []
    for y in range(d.shape[0]):
        for x in range(d.shape[1]):
            if d[y, x] <= 0:
                continue
            ray = np.linalg.inv(K) @ np.array([x, y, 1.0])
            full = K @ (T[:3, :3] @ (d[y, x] * ray) + T[:3, 3])
            at_inf = K @ (T[:3, :3] @ ray)
            q, q_inf = full[:2] / full[2], at_inf[:2] / at_inf[2]
            flows.append(np.hypot(*(q - [x, y])))
            pars.append(np.hypot(*(q - q_inf)))
    return np.mean(flows), np.mean(pars)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_parallax_against_a_per_pixel_projection(seed):
    depth, K, T = _case(seed=seed)
    got = parallax_budget.pair_budget(depth, K, T)
    flow, par = _numpy_budget(depth, K, T)
    assert got["flow_px"] == pytest.approx(flow, rel=1e-9) and got["parallax_px"] == pytest.approx(par, rel=1e-9)
    assert got["parallax_px"] > 0.05 and "epe_px" not in got  # (it can exceed the flow: the two parts can cancel)


def test_pure_rotation_and_pure_translation():
    depth, K, T = _case(seed=3)
    R = T.clone()
    R[:3, 3] = 0
    rot = parallax_budget.pair_budget(depth, K, R)
    assert rot["flow_px"] > 0.3 and rot["parallax_px"] < 1e-12  # no parallax, whatever the depth
    t = torch.eye(4, dtype=T.dtype)
    t[:3, 3] = T[:3, 3]
    tr = parallax_budget.pair_budget(depth, K, t)
    assert tr["parallax_px"] == pytest.approx(tr["flow_px"], rel=1e-12) and tr["flow_px"] > 0.3


def test_the_epe_of_a_flow_off_by_a_known_vector():
    from kernels.reference import rigid_flow_ref

    depth, K, T = _case(seed=4)
    true = rigid_flow_ref(depth[None], K[None], T[None])[0][0]
    off = torch.tensor([0.3, -0.4], dtype=torch.float64)[:, None, None]
    got = parallax_budget.pair_budget(depth, K, T, (true + off).float())
    assert got["epe_px"] == pytest.approx(0.5, abs=1e-5)


def test_the_command_on_a_tiny_set(tmp_path, capsys):
    root = synthetic.generate("tiny", 0, tmp_path / "tiny", progress=False)
    assert parallax_budget.main(["--config", "configs/tiny.yaml", "--set", f"data.root={root}",
                                 "--offsets", "1", "2", "--pairs", "3"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith("| offset | pairs |") and [ln.split("|")[1].strip() for ln in lines[2:]] == ["+1", "+2"]
    for ln in lines[2:]:
        flow, par, epe, ratio = (float(c) for c in ln.split("|")[3:7])
        assert flow > 0 and par > 0 and epe > 0 and ratio == pytest.approx(par / epe, abs=0.01)
    with pytest.raises(SystemExit):
        parallax_budget.main(["--config", "configs/tiny.yaml", "--set", f"data.root={root}", "--offsets", "0"])
