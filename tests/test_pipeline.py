"""End to end on the `tiny` synthetic set: all three stages and the evaluation; kill and resume."""
import json

import pytest
import torch

import train
from data import synthetic


@pytest.fixture(scope="module")
def tiny_set(tmp_path_factory):
    return synthetic.generate("tiny", 0, tmp_path_factory.mktemp("tiny") / "set", progress=False)


def args(tiny_set, tmp_path, out, *extra):
    return ["--config", "configs/tiny.yaml", "--out", str(out), "--set", f"data.root={tiny_set}",
            "--set", f"data.cache_dir={tmp_path / 'cache'}", *extra]


def test_all_stages_and_eval(tiny_set, tmp_path):
    out = tmp_path / "run"
    assert train.main(args(tiny_set, tmp_path, out)) == 0
    for name in ("config.yaml", "meta.json", "stage1.pt", "stage3.pt", "filter.json", "metrics.json", "metrics.md"):
        assert (out / name).exists(), name
    for stage in ("stage1", "stage3"):
        ck = torch.load(out / f"{stage}.pt", weights_only=True)
        assert ck["done"] and ck["step"] == 6
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert {r["stage"] for r in records} == {"stage1", "stage3"}
    assert all(torch.isfinite(torch.tensor(r["train/loss"])) for r in records)
    stage3 = [r for r in records if r["stage"] == "stage3"]
    assert all(0 <= r["train/disp_low"] + r["train/disp_high"] <= 1 and r["train/depth_cv"] >= 0 for r in stage3)
    m = json.loads((out / "metrics.json").read_text())
    assert 0 < m["depth"]["abs_rel"] < 1 and 0 <= m["depth"]["d1"] <= 1
    assert set(m["flow"]) == {"sfnet", "dis"} and m["flow"]["dis"]["all"] > 0
    assert "rot_deg" in m["pose"] and isinstance(m["collapsed"], bool)
    assert "median scaling on" in m["protocol"] and "crop none" in m["protocol"]
    meta = json.loads((out / "meta.json").read_text())
    assert {"git_commit", "torch", "warp"} <= set(meta)
    with pytest.raises(SystemExit, match="already holds a run"):
        train.main(args(tiny_set, tmp_path, out))

    # inference on a folder of frames: 16-bit millimetre PNGs at the input size, colour PNGs, a note
    import cv2

    import eval as evaluate

    frames = sorted((tiny_set / "seq_000" / "rgb").glob("*.png"))[:3]
    pred_out = tmp_path / "pred"
    assert evaluate.main(["predict", "--checkpoint", str(out / "stage3.pt"), "--input", str(frames[0].parent),
                          "--out", str(pred_out), "--device", "cpu"]) == 0
    depth = cv2.imread(str(pred_out / f"{frames[0].stem}_depth.png"), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == "uint16" and depth.shape == cv2.imread(str(frames[0])).shape[:2] and depth.max() > 0
    assert (pred_out / f"{frames[0].stem}_depth_color.png").exists()
    assert "unknown scale" in (pred_out / "README.txt").read_text()


class Killed(Exception):
    pass


def test_resume_continues_step_and_optimizer(tiny_set, tmp_path, monkeypatch):
    """Kill stage 1 after its step-3 checkpoint (at step 4), resume, finish: the step count and
    Adam's per-parameter step continue from the checkpoint instead of restarting."""
    out = tmp_path / "run"
    real = train.infinite_batches

    def dying(loader, start_step, seed):
        for i, batch in enumerate(real(loader, start_step, seed)):
            if start_step + i == 4:
                raise Killed
            yield batch

    monkeypatch.setattr(train, "infinite_batches", dying)
    with pytest.raises(Killed):
        train.main(args(tiny_set, tmp_path, out, "--no-eval"))
    ck = torch.load(out / "stage1.pt", weights_only=True)
    assert ck["step"] == 3 and not ck["done"]
    assert all(int(s["step"]) == 3 for s in ck["optimizer"]["state"].values())
    monkeypatch.setattr(train, "infinite_batches", real)
    with pytest.raises(SystemExit, match="--resume"):
        train.main(args(tiny_set, tmp_path, out, "--no-eval"))
    assert train.main(args(tiny_set, tmp_path, out, "--no-eval", "--resume")) == 0
    ck = torch.load(out / "stage1.pt", weights_only=True)
    assert ck["step"] == 6 and ck["done"]
    assert all(int(s["step"]) == 6 for s in ck["optimizer"]["state"].values())
    assert torch.load(out / "stage3.pt", weights_only=True)["done"]


def test_ground_truth_teacher_diagnostic(tiny_set, tmp_path):
    """supervision: flow_gt trains stage 3 from the rigid flow of the true depth and pose (no SF-Net,
    no stage 1), and its teacher is that flow exactly (against the plain-torch reference)."""
    from configs import load_config
    from kernels.reference import rigid_flow_ref

    out = tmp_path / "oracle"
    assert train.main(args(tiny_set, tmp_path, out, "--config", "configs/diagnostic/oracle_gtflow_fposenet.yaml")) == 0
    assert (out / "stage3.pt").exists() and not (out / "stage1.pt").exists()
    m = json.loads((out / "metrics.json").read_text())
    assert 0 < m["depth"]["abs_rel"] < 1 and "sfnet" not in m["flow"] and "rot_deg" in m["pose"]

    cfg = load_config(["configs/tiny.yaml", "configs/diagnostic/oracle_gtflow_fposenet.yaml"], [f"data.root={tiny_set}"])
    item = train.build_dataset(cfg, tiny_set, "train")[0]
    batch = {k: v.unsqueeze(0) for k, v in item.items() if torch.is_tensor(v)}
    flows = train.teacher_flows(cfg, train.kernels.ops("warp"), None, batch)
    assert len(flows) == batch["images_src"].shape[1]
    for s, f in enumerate(flows):
        ref = rigid_flow_ref(batch["depth_tgt"].double(), batch["K"].double(), batch["T_src_tgt"][:, s].double())[0]
        torch.testing.assert_close(f.double(), ref, rtol=1e-4, atol=1e-3)
        assert f.abs().max() > 0.05  # the pairs move
    with pytest.raises(ValueError, match="flow_gt needs a dataset with ground-truth depth and poses"):
        train.teacher_flows(cfg, train.kernels.ops("warp"), None, {k: v for k, v in batch.items() if k != "depth_tgt"})
    holed = dict(batch, depth_tgt=batch["depth_tgt"].clone())
    holed["depth_tgt"][0, 0, 2, 3] = 0.0  # a hole would backproject to the camera centre
    with pytest.raises(ValueError, match="flow_gt needs dense ground-truth depth"):
        train.teacher_flows(cfg, train.kernels.ops("warp"), None, holed)
