"""scripts/teacher_by_pair.py on a tiny run: one row per training pair, its seed count that of the seed
cache's mask, its EPE the numpy mean of |SF-Net's flow - the true rigid flow| over the valid pixels, and
the pose errors over the pairs it names; the report's bins add up to every pair."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import train
from data import synthetic

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "scripts"))
import teacher_by_pair  # noqa: E402


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = synthetic.generate("tiny", 0, tmp_path_factory.mktemp("tbp") / "tiny", progress=False)
    out = tmp_path_factory.mktemp("tbp_run") / "run"
    sets = [f"data.root={root}", "stage1.steps=2", "stage3.steps=2", "data.batch_size=2"]
    assert train.main(["--config", "configs/tiny.yaml", "--out", str(out), "--no-eval",
                       *[a for s in sets for a in ("--set", s)]]) == 0
    return out


def test_rows_against_numpy(run):
    import kernels
    from configs import load_run_config
    from evaluation.evaluate import gt_flow_pair, load_models
    from training.datasets import WithSeeds, build_dataset, compute_seeds, dataset_root, to_device
    from training.networks import full_res_depths, stage3_poses, teacher_flows
    from training.runtime import Runtime

    res = teacher_by_pair.pairs(run)
    cfg = load_run_config(run)
    rt = Runtime("cpu", single=True)
    root = dataset_root(cfg, rt)
    ds = build_dataset(cfg, root, "train")
    ds.with_source_depth = True
    ds = WithSeeds(ds, compute_seeds(cfg, ds, root, rt))
    S = ds[0]["images_src"].shape[0]
    assert len(res["pairs"]) == len(ds) * S
    depthnet, posenet, sfnet = load_models(cfg, run, rt.device)
    item = ds[len(ds) - 1]
    batch = to_device({k: (v.unsqueeze(0) if torch.is_tensor(v) else [v]) for k, v in item.items()}, rt.device)
    with torch.no_grad():
        flows, _ = teacher_flows(cfg, kernels.ops(cfg.ops), sfnet, batch)
        depth = full_res_depths(depthnet(batch["image_tgt"]), batch["image_tgt"].shape[-2:])[0]
        poses, _ = stage3_poses(cfg, posenet, batch, flows, depth)
    z = item["depth_tgt"][0].double().numpy()
    inv_mean = float((1 / z[z > 0]).mean())  # the mean_disp normalisation of the true translation
    for s in range(S):
        row = res["pairs"][(len(ds) - 1) * S + s]
        gt, valid = gt_flow_pair(item["depth_tgt"][0], item["depths_src"][s, 0], item["K"], item["T_src_tgt"][s])
        f, g, v = flows[s][0].double().numpy(), gt[0].numpy(), valid[0, 0].numpy() > 0.5
        assert row["key"] == item["key"] and row["seeds"] == int((item["seed_mask"][s].numpy() > 0.5).sum())
        assert row["epe"] == pytest.approx(float(np.linalg.norm(f - g, axis=0)[v].mean()), rel=1e-9)
        H, W = f.shape[-2:]
        m = max(H, W) / 4
        qx, qy = f[0] + np.arange(W)[None], f[1] + np.arange(H)[:, None]
        beyond = ~((qx >= -m) & (qx <= W - 1 + m) & (qy >= -m) & (qy <= H - 1 + m))
        assert row["thrown"] == bool(beyond.mean() > 0.01)
        t_true = item["T_src_tgt"][s][:3, 3].double().numpy()
        if np.linalg.norm(t_true) > 0.01:
            want = np.log(np.linalg.norm(poses[s][0, :3, 3].double().numpy()) / (np.linalg.norm(t_true) * inv_mean))
            assert row["log_length"] == pytest.approx(want, rel=1e-6, abs=1e-9)
        else:
            assert row["log_length"] is None
    assert res["pose_kept"]["pairs"] == sum(r["kept"] for r in res["pairs"])
    lengths = [r["log_length"] for r in res["pairs"] if r["kept"] and r["log_length"] is not None]
    assert lengths and res["pose_kept"]["log_length_std"] == pytest.approx(float(np.std(lengths)), rel=1e-12)
    text = teacher_by_pair.report(res)
    counts = [int(line.split("|")[2]) for line in text.splitlines() if line.startswith("| ") and line[2].isdigit()]
    assert sum(counts) == len(res["pairs"])
