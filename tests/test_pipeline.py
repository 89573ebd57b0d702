"""End to end on the `tiny` synthetic set: all three stages and the evaluation; kill and resume."""
import json

import pytest
import torch

import train
import training.loop
from data import synthetic


@pytest.fixture(scope="module")
def tiny_set(tmp_path_factory):
    return synthetic.generate("tiny", 0, tmp_path_factory.mktemp("tiny") / "set", progress=False)


def args(tiny_set, tmp_path, out, *extra):
    return ["--config", "configs/tiny.yaml", "--out", str(out), "--set", f"data.root={tiny_set}",
            "--set", f"data.cache_dir={tmp_path / 'cache'}", *extra]


def test_all_stages_and_eval(tiny_set, tmp_path, capsys):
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
    capsys.readouterr()
    with pytest.raises(SystemExit) as info:
        train.main(args(tiny_set, tmp_path, out))
    assert info.value.code == 2 and "already holds a run; pass --resume" in capsys.readouterr().err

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


def test_resume_continues_step_and_optimizer(tiny_set, tmp_path, monkeypatch, capsys):
    """Kill stage 1 after its step-3 checkpoint (at step 4), resume, finish: the step count and
    Adam's per-parameter step continue from the checkpoint instead of restarting."""
    out = tmp_path / "run"
    real = train.infinite_batches

    def dying(loader, start_step, seed):
        for i, batch in enumerate(real(loader, start_step, seed)):
            if start_step + i == 4:
                raise Killed
            yield batch

    monkeypatch.setattr(training.loop, "infinite_batches", dying)
    with pytest.raises(Killed):
        train.main(args(tiny_set, tmp_path, out, "--no-eval"))
    ck = torch.load(out / "stage1.pt", weights_only=True)
    assert ck["step"] == 3 and not ck["done"]
    assert all(int(s["step"]) == 3 for s in ck["optimizer"]["state"].values())
    monkeypatch.setattr(training.loop, "infinite_batches", real)
    capsys.readouterr()
    with pytest.raises(SystemExit) as info:
        train.main(args(tiny_set, tmp_path, out, "--no-eval"))
    assert info.value.code == 2 and "pass --resume to continue it" in capsys.readouterr().err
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
    flows, valid = train.teacher_flows(cfg, train.kernels.ops("warp"), None, batch)
    assert len(flows) == len(valid) == batch["images_src"].shape[1]
    for s, f in enumerate(flows):
        ref = rigid_flow_ref(batch["depth_tgt"].double(), batch["K"].double(), batch["T_src_tgt"][:, s].double())[0]
        torch.testing.assert_close(f.double(), ref, rtol=1e-4, atol=1e-3)
        assert f.abs().max() > 0.05  # the pairs move
        assert bool((valid[s] == 1).all())  # dense synthetic depth: defined everywhere
    with pytest.raises(ValueError, match="flow_gt needs a dataset with ground-truth depth and poses"):
        train.teacher_flows(cfg, train.kernels.ops("warp"), None, {k: v for k, v in batch.items() if k != "depth_tgt"})
    holed = dict(batch, depth_tgt=batch["depth_tgt"].clone())
    holed["depth_tgt"][0, 0, 2, 3] = 0.0  # a hole (real sensors) would backproject to the camera centre
    flows_h, valid_h = train.teacher_flows(cfg, train.kernels.ops("warp"), None, holed)
    for s in range(len(flows_h)):
        assert valid_h[s][0, 0, 2, 3] == 0 and valid_h[s].sum() == valid_h[s].numel() - 1
        assert bool((flows_h[s][0, :, 2, 3] == 0).all())
        torch.testing.assert_close(flows_h[s] * valid_h[s], flows[s] * valid_h[s])


def _tum_sequence_with_holes(root, n=12, hole_fraction=0.3):
    """A TUM RGB-D folder (rgb.txt, depth.txt, groundtruth.txt, 640x480 PNGs, depth x5000) of a
    camera sliding 1 cm a frame along x past a textured wall 2 m away; ``hole_fraction`` of every
    depth map, and a block of it, read 0 (no measurement), as a real sensor's do."""
    import cv2
    import numpy as np

    rng = np.random.default_rng(0)
    texture = cv2.resize(rng.integers(0, 256, (60, 90, 3), dtype=np.uint8), (720, 480), interpolation=cv2.INTER_CUBIC)
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    t0, rgb_lines, dep_lines, gt_lines = 1305031102.0, [], [], []
    for i in range(n):
        t = t0 + i / 30
        shift = round(525.0 * 0.01 * i / 2.0)  # fx * tx / Z pixels
        cv2.imwrite(str(root / "rgb" / f"{t:.6f}.png"), texture[:, shift:shift + 640])
        depth = np.full((480, 640), 2.0 * 5000, np.uint16)
        depth[rng.random((480, 640)) < hole_fraction] = 0
        depth[100:220, 200:360] = 0
        cv2.imwrite(str(root / "depth" / f"{t + 0.004:.6f}.png"), depth)
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        dep_lines.append(f"{t + 0.004:.6f} depth/{t + 0.004:.6f}.png")
    for t in np.arange(t0 - 0.05, t0 + n / 30 + 0.05, 0.01):
        gt_lines.append(f"{t:.4f} {0.3 * (t - t0):.9f} 0 0 0 0 0 1")
    (root / "rgb.txt").write_text("# color images\n" + "\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("# depth maps\n" + "\n".join(dep_lines) + "\n")
    (root / "groundtruth.txt").write_text("# ground truth trajectory\n" + "\n".join(gt_lines) + "\n")
    return root


def test_flow_gt_on_depth_with_holes_trains(tmp_path):
    """supervision: flow_gt on a TUM-like sequence whose depth has holes trains through (exit 0, no
    traceback): the ground-truth flow is masked where the depth is 0, so the berHu flow loss and the
    total loss logged at every step are finite and the holes do not dominate the flow term."""
    root = _tum_sequence_with_holes(tmp_path / "tum_holes")
    out = tmp_path / "run"
    argv = ["--config", "configs/tiny.yaml", "--config", "configs/diagnostic/oracle_gtflow_fposenet.yaml",
            "--out", str(out), "--no-eval", "--set", "data.dataset=tum", "--set", f"data.root={root}",
            "--set", f"data.cache_dir={tmp_path / 'cache'}", "--set", "data.height=32", "--set", "data.width=32",
            "--set", "stage3.steps=2", "--set", "stage3.log_every=1", "--set", "stage3.vis_every=100000"]
    assert train.main(argv) == 0
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    stage3 = [r for r in records if r.get("stage") == "stage3" and "train/flow" in r]
    assert [r["step"] for r in stage3] == [1, 2]  # a non-finite loss would have skipped its step
    for r in stage3:
        assert torch.isfinite(torch.tensor(r["train/flow"])) and r["train/flow"] > 0, r
        # masked: about 0.17 here; with the holes' flow left in (backprojected from the camera
        # centre) the berHu term is about 110, still finite, so the bound is what tells them apart
        assert r["train/flow"] < 5, r
        assert torch.isfinite(torch.tensor(r["train/loss"])), r
    assert torch.load(out / "stage3.pt", weights_only=True)["step"] == 2


@pytest.mark.parametrize("normalize", ["mean_disp", "mean", "none"])
def test_true_poses_match_normalised_depth(normalize):
    """pose.source: gt scales the true translation into the units of DepthNet's normalised depth, so
    the rigid flow of a depth proportional to the truth, normalised as DepthNet normalises it, with
    those poses is the true rigid flow (plain-torch reference)."""
    from kernels.reference import rigid_flow_ref
    from models.transforms import pose_vec_to_mat

    g = torch.Generator().manual_seed(0)
    B, H, W = 2, 9, 13
    depth = 1.0 + 3.0 * torch.rand(B, 1, H, W, generator=g, dtype=torch.float64)
    depth[0, 0, 1, 2] = 0.0  # a hole: left out of the scale
    K = torch.tensor([[12.0, 0, 6.0], [0, 12.0, 4.0], [0, 0, 1]], dtype=torch.float64).expand(B, 3, 3)
    T = pose_vec_to_mat(0.02 * torch.randn(B, 2, 3, generator=g, dtype=torch.float64),
                        0.1 * torch.randn(B, 2, 3, generator=g, dtype=torch.float64))
    batch = {"depth_tgt": depth, "T_src_tgt": T}
    poses = train.true_poses(batch, normalize)
    valid = depth > 0
    # A prediction proportional to the truth (any scale), normalised over the pixels with depth
    filled = torch.where(valid, depth, depth[valid].mean())
    pred = 7.0 * filled
    if normalize == "mean_disp":
        m = torch.stack([(1 / pred[b][valid[b]]).mean() for b in range(B)]).view(B, 1, 1, 1)
        pred_n = pred * m
    elif normalize == "mean":
        m = torch.stack([pred[b][valid[b]].mean() for b in range(B)]).view(B, 1, 1, 1)
        pred_n = pred / m
    else:
        pred_n = filled  # no normalisation: the depth is metric and the translation unchanged
    for s in range(2):
        ref = rigid_flow_ref(filled, K, T[:, s])[0]
        got = rigid_flow_ref(pred_n, K, poses[s])[0]
        torch.testing.assert_close(got * valid, ref * valid)
        torch.testing.assert_close(poses[s][:, :3, :3], T[:, s, :3, :3])



def test_perturbed_true_poses_turn_by_the_error_and_refit_the_translation():
    """pose.gt_error_deg: each pose is turned by exactly that angle (from its key and source: the same
    batch gives the same poses, another key another axis) and its translation refit to the true rigid
    flow given the true depth, so that flow is explained better than with the turned pose and the true
    translation (plain-torch references); pose.gt_length_error scales the length alone, by a factor
    drawn per key (a different one for another key) with the rotation kept."""
    from configs import ConfigError, load_config
    from evaluation.metrics import pose_errors
    from kernels.reference import rigid_flow_ref
    from models.transforms import matrix_to_axis_angle, pose_vec_to_mat

    g = torch.Generator().manual_seed(3)
    B, H, W = 3, 17, 23
    depth = 2.0 + 2.0 * torch.rand(B, 1, H, W, generator=g, dtype=torch.float64)
    K = torch.tensor([[20.0, 0, 11.0], [0, 20.0, 8.0], [0, 0, 1]], dtype=torch.float64).expand(B, 3, 3)
    T = pose_vec_to_mat(0.03 * torch.randn(B, 2, 3, generator=g, dtype=torch.float64),
                        0.1 * torch.randn(B, 2, 3, generator=g, dtype=torch.float64))
    batch = {"depth_tgt": depth, "T_src_tgt": T, "K": K, "key": ["a", "b", "c"]}
    exact = train.true_poses(batch, "mean_disp")
    turned = train.true_poses(batch, "mean_disp", rotation_error_deg=1.5)
    again = train.true_poses(batch, "mean_disp", rotation_error_deg=1.5)
    other = train.true_poses({**batch, "key": ["c", "a", "b"]}, "mean_disp", rotation_error_deg=1.5)
    d_n = depth * (1 / depth).mean(dim=(1, 2, 3), keepdim=True)
    for s in range(2):
        R_err = exact[s][:, :3, :3].transpose(1, 2) @ turned[s][:, :3, :3]
        angle = torch.rad2deg(matrix_to_axis_angle(R_err).norm(dim=1))
        torch.testing.assert_close(angle, torch.full((B,), 1.5, dtype=torch.float64))
        torch.testing.assert_close(again[s], turned[s], rtol=0, atol=0)
        # the turn (applied on the left) is the key's: key "a" is at row 1 of `other`
        turn = lambda P: matrix_to_axis_angle(P[s][:, :3, :3] @ exact[s][:, :3, :3].transpose(1, 2))
        torch.testing.assert_close(turn(other)[1], turn(turned)[0])
        assert not torch.allclose(turn(other)[0], turn(turned)[0])
        truth = rigid_flow_ref(d_n, K, exact[s])[0]
        kept_t = turned[s].clone()
        kept_t[:, :3, 3] = exact[s][:, :3, 3]
        refit = (rigid_flow_ref(d_n, K, turned[s])[0] - truth).norm(dim=1).mean(dim=(1, 2))
        plain = (rigid_flow_ref(d_n, K, kept_t)[0] - truth).norm(dim=1).mean(dim=(1, 2))
        assert (refit < 0.8 * plain).all(), (refit, plain)
    longer = train.true_poses(batch, "mean_disp", length_error=0.3)
    ratio = torch.stack([longer[s][:, :3, 3].norm(dim=1) / exact[s][:, :3, 3].norm(dim=1) for s in range(2)])
    assert pose_errors(torch.cat(longer), torch.cat(exact))["trans_deg"] < 1e-6
    assert (ratio.log().abs() > 1e-3).all() and ratio.unique().numel() == 2 * B
    torch.testing.assert_close(torch.stack(longer)[..., :3, :3], torch.stack(exact)[..., :3, :3], rtol=0, atol=0)
    with pytest.raises(ValueError, match="no 'key'"):
        train.true_poses({k: v for k, v in batch.items() if k != "key"}, "mean_disp", rotation_error_deg=1.0)
    with pytest.raises(ConfigError, match="need pose.source gt"):
        load_config("configs/tiny.yaml", ["pose.gt_error_deg=1.0"])
    with pytest.raises(ConfigError, match="gt_length_error"):
        load_config("configs/tiny.yaml", ["pose.source=gt", "pose.gt_length_error=-0.1"])

def _teacher_setup(tiny_set, tmp_path):
    """tiny's config, the warp ops, an untrained SF-Net (seed 0) and the training set with its seeds."""
    from configs import load_config

    cfg = load_config("configs/tiny.yaml", [f"data.root={tiny_set}", f"data.cache_dir={tmp_path / 'c'}"])
    rt = train.Runtime("cpu", single=True)
    ds = train.build_dataset(cfg, tiny_set, "train")
    ds = train.WithSeeds(ds, train.compute_seeds(cfg, ds, tiny_set, rt))
    torch.manual_seed(0)
    return cfg, train.kernels.ops("warp"), train.build_sfnet(cfg).eval(), ds


def test_teacher_cache_returns_the_teachers_flows(tiny_set, tmp_path):
    """The stage-3 teacher cache gives, for a sample seen before, exactly SF-Net's flow of it (and
    runs SF-Net only for batches with a sample it has not seen)."""
    cfg, ops, sfnet, ds = _teacher_setup(tiny_set, tmp_path)
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=2)))
    want, _ = train.teacher_flows(cfg, ops, sfnet, batch)
    cache = train.TeacherCache()
    first, _ = cache(cfg, ops, sfnet, batch)
    calls = []
    sfnet.register_forward_hook(lambda *a: calls.append(1))
    second, valid = cache(cfg, ops, sfnet, batch)
    assert not calls and valid is None and len(second) == len(want)
    for a, b, c in zip(want, first, second):
        torch.testing.assert_close(b, a, rtol=0, atol=0)
        torch.testing.assert_close(c, a, rtol=0, atol=0)
    swapped = {k: (v.flip(0) if torch.is_tensor(v) else v[::-1]) for k, v in batch.items()}
    for a, c in zip(want, cache(cfg, ops, sfnet, swapped)[0]):
        torch.testing.assert_close(c, a.flip(0), rtol=0, atol=0)


def test_teacher_cache_holds_no_more_than_its_room(tiny_set, tmp_path, caplog):
    """A teacher cache with room for one sample keeps the first, warns once, and for the others runs
    SF-Net again and returns its flows as they are."""
    cfg, ops, sfnet, ds = _teacher_setup(tiny_set, tmp_path)
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=3)))
    want, _ = train.teacher_flows(cfg, ops, sfnet, batch)
    one = sum(f[0].nelement() * f.element_size() for f in want)
    cache = train.TeacherCache(room=1.5 * one)
    for _ in range(2):
        got, _ = cache(cfg, ops, sfnet, batch)
        for a, b in zip(want, got):
            torch.testing.assert_close(b, a, rtol=0, atol=0)
    assert list(cache.flows) == [batch["key"][0]] and cache.held == one
    assert caplog.text.count("the teacher cache is full at 1 samples") == 1


def test_flow_seed_radius_reaches_the_stage3_flow_term(tiny_set, tmp_path):
    """loss.flow_seed_radius changes stage 3's first berHu term from the same SF-Net and initialisation,
    and a radius covering the whole image gives the unmasked term."""
    import shutil

    first = tmp_path / "first"
    assert train.main(args(tiny_set, tmp_path, first, "--set", "stage3.steps=0", "--no-eval")) == 0
    flow = {}
    for radius in (0, 2, 1000):
        out = tmp_path / f"r{radius}"
        out.mkdir()
        for name in ("stage1.pt", "filter.json"):
            shutil.copy(first / name, out / name)
        assert train.main(args(tiny_set, tmp_path, out, "--set", "stage3.steps=1", "--set", "stage3.log_every=1",
                               "--set", f"loss.flow_seed_radius={radius}", "--no-eval")) == 0
        rec = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
        flow[radius] = [r["train/flow"] for r in rec if r.get("stage") == "stage3"][0]
    assert flow[1000] == pytest.approx(flow[0], rel=1e-5)
    assert abs(flow[2] - flow[0]) > 1e-3 * flow[0]


def test_flow_pose_prefill_leaves_the_training_as_it_was(tiny_set, tmp_path, monkeypatch, caplog):
    """pose.source flow: stage 3 fills the teacher's flows and their poses for every training sample
    before its first step, and its losses are those of the run that fits them as the steps come."""
    import logging

    import training.stages

    flow = ["--set", "pose.source=flow", "--set", "pose.flow_length=depth", "--set", "augment.flip=true", "--no-eval"]
    with caplog.at_level(logging.INFO, logger="training.stages"):
        assert train.main(args(tiny_set, tmp_path, tmp_path / "prefilled", *flow)) == 0
    n = json.loads((tmp_path / "prefilled" / "filter.json").read_text())["kept_count"]  # stage 3's samples
    assert n > 0 and f"the poses they imply for {n} samples" in caplog.text
    monkeypatch.setattr(training.stages, "prefill_teacher", lambda *a, **k: 0)
    assert train.main(args(tiny_set, tmp_path, tmp_path / "as_they_come", *flow)) == 0

    def losses(run):
        return [r["train/loss"] for r in map(json.loads, (run / "metrics.jsonl").read_text().splitlines())
                if r["stage"] == "stage3"]

    # The fits of a batch of 32 and of 2 differ by ~5e-6 in float32, which six steps at lr 1e-3 carry
    # to ~1e-4 of the loss.
    first, later = losses(tmp_path / "prefilled"), losses(tmp_path / "as_they_come")
    assert len(first) == 3 and first[0] == pytest.approx(later[0], rel=1e-5)
    assert first == pytest.approx(later, rel=1e-3)


def test_eval_in_batches_scores_each_image_as_alone(tiny_set, tmp_path):
    """eval.batch_size only groups the images: the metrics of a batched evaluation (3, leaving a remainder)
    equal those of one image at a time, with the flow's pose aligned to the images (per-sample fits). The pose
    entries agree to float32's rounding (~5e-6), which turns tiny's few-cm translations by up to ~0.02 deg; an
    image scored with another's pose would move the mean errors by degrees."""
    import yaml

    from evaluation.evaluate import evaluate_run

    out = tmp_path / "run"
    pose = ["--set", "pose.source=flow", "--set", "pose.flow_length=depth", "--set", "pose.photo_refine=1",
            "--set", "loss.teacher_in_view=true", "--no-eval"]
    assert train.main(args(tiny_set, tmp_path, out, *pose)) == 0
    got = {}
    for size in (1, 3):
        cfg = yaml.safe_load((out / "config.yaml").read_text())
        cfg["eval"]["batch_size"] = size
        (out / "config.yaml").write_text(yaml.safe_dump(cfg))
        got[size] = evaluate_run(out, tmp_path / f"metrics_{size}.json")
    assert got[1]["images"] == got[3]["images"] >= 4 and got[3]["images"] % 3
    for part, rel, tol in (("depth", 1e-4, 1e-6), ("depth_constant", 1e-4, 1e-6), ("pose", 1e-3, 0.1)):
        for k, v in got[1][part].items():
            assert got[3][part][k] == pytest.approx(v, rel=rel, abs=tol), (part, k)
    for name in got[1]["flow"]:
        for k, v in got[1]["flow"][name].items():
            assert got[3]["flow"][name][k] == pytest.approx(v, rel=1e-4, abs=1e-6), (name, k)
    assert got[3]["depth_cv"] == pytest.approx(got[1]["depth_cv"], rel=1e-5)
