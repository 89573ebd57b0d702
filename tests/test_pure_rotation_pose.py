"""loss.pure_rotation_pose: the samples the filter drops stay in stage 3 for PoseNet alone, which learns
the rotation their teacher flow fits (models.flow_pose.flow_rotation, tested against the numpy fit in
tests/models/test_flow_pose.py) (its translation left free). Here: a tiny run where the filter drops half of the
samples (its test replaced by a fixed decision) logs the term at every step, PoseNet's weights move
with it, and the first step's loss is the plain one plus the term; the config refusals."""
from __future__ import annotations

import json

import pytest
import torch

import train
from configs import ConfigError, load_config
from data import synthetic


@pytest.fixture(scope="module")
def tiny_set(tmp_path_factory):
    return synthetic.generate("tiny", 0, tmp_path_factory.mktemp("prp") / "tiny", progress=False)


def _run(tmp_path, tiny_set, monkeypatch, weight):
    import training.rotation_filter as rf

    def half(cfg, train_set):  # every other sample "is" a pure rotation
        return {k: (i % 2 == 0, [0.0]) for i, k in enumerate(train_set.base.keys)}

    monkeypatch.setattr(rf, "_parallax_tests", half)
    out = tmp_path / f"w{weight}"
    sets = [f"data.root={tiny_set}", "stage1.steps=2", "stage3.steps=3", "stage3.log_every=1", "augment.flip=true",
            f"loss.pure_rotation_pose={weight}", "data.batch_size=2"]
    assert train.main(["--config", "configs/tiny.yaml", "--out", str(out), "--no-eval",
                       *[a for s in sets for a in ("--set", s)]]) == 0
    records = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    return out, [r for r in records if r["stage"] == "stage3"]


def test_dropped_samples_teach_posenet(tmp_path, tiny_set, monkeypatch):
    on, rec_on = _run(tmp_path, tiny_set, monkeypatch, 1.0)
    off, rec_off = _run(tmp_path, tiny_set, monkeypatch, 0.0)
    kept = json.loads((on / "filter.json").read_text())["kept"]
    assert 0 < len(kept) < len(json.loads((on / "filter.json").read_text())["parallax_px"])
    assert [r["step"] for r in rec_on] == [1, 2, 3]
    assert all(r["train/pure_rotation_pose"] > 0 and torch.isfinite(torch.tensor(r["train/pure_rotation_pose"]))
               for r in rec_on)
    assert all("train/pure_rotation_pose" not in r for r in rec_off)
    # the same kept samples and the same first batch: the first step's losses before the new term agree
    assert rec_on[0]["train/loss"] == pytest.approx(rec_off[0]["train/loss"] + rec_on[0]["train/pure_rotation_pose"],
                                                    rel=1e-5)
    a = torch.load(on / "stage3.pt", map_location="cpu", weights_only=True)["models"]
    b = torch.load(off / "stage3.pt", map_location="cpu", weights_only=True)["models"]
    assert any(not torch.equal(a["pose"][k], b["pose"][k]) for k in a["pose"])


def test_config_refusals():
    for bad in (["filter.enabled=false"], ["supervision=photometric"], ["pose.source=flow"]):
        with pytest.raises(ConfigError, match="loss.pure_rotation_pose"):
            load_config("configs/tiny.yaml", ["loss.pure_rotation_pose=1.0", *bad])
    with pytest.raises(ConfigError, match="loss.pure_rotation_pose"):
        load_config("configs/tiny.yaml", ["loss.pure_rotation_pose=-1"])


def test_pose_distance_rotation_only():
    """pose_distance against the 6-vectors it was built from: 100 x the mean |difference| of all six, or
    of the three rotation components alone; the target carries no gradient."""
    from models.losses import pose_distance
    from models.transforms import pose_vec_to_mat

    g = torch.Generator().manual_seed(4)
    wa, ta, wb, tb = (0.05 * torch.randn(5, 3, generator=g, dtype=torch.float64) for _ in range(4))
    wa.requires_grad_(True)
    A, B = pose_vec_to_mat(wa, ta), pose_vec_to_mat(wb, tb).requires_grad_(True)
    full = pose_distance(A, B)
    assert float(full.detach()) == pytest.approx(100 * float(torch.cat([wa - wb, ta - tb], 1).abs().mean().detach()), rel=1e-9)
    rot = pose_distance(A, B, rotation_only=True)
    assert float(rot.detach()) == pytest.approx(100 * float((wa - wb).abs().mean().detach()), rel=1e-9)
    rot.backward()
    assert wa.grad.abs().sum() > 0 and B.grad is None
