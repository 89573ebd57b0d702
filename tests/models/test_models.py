"""models: SF-Net, DepthNet, PoseNet and the pose transforms, on the CPU at small sizes."""
from __future__ import annotations

import logging
import math

import pytest
import torch

from kernels.reference import cspn_propagate_ref
from models import DepthNet, PoseNet, SFNet, load_state, mat_to_pose_vec, pose_vec_to_mat, relative_pose_error
from models.depthnet import ResNetEncoder
from models.transforms import axis_angle_to_matrix

SIZES = ((48, 64), (50, 70))


def _seeds(B, H, W, density=0.05):
    mask = (torch.rand(B, 1, H, W) < density).float()
    seeds = torch.randn(B, 2, H, W) * 4 * mask
    return seeds, mask


def _assert_all_grads(net: torch.nn.Module):
    for name, p in net.named_parameters():
        assert p.grad is not None, f"no gradient reached {name}"
        assert torch.isfinite(p.grad).all(), f"non-finite gradient in {name}"
        assert p.grad.abs().sum() > 0, f"zero gradient in {name}"


# ----------------------------------------------------------------------------------------------
# transforms


def _skew_ref(w):
    K = torch.zeros(*w.shape[:-1], 3, 3, dtype=w.dtype)
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    return K - K.transpose(-1, -2)


def _rot(axis: str, deg: float) -> torch.Tensor:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    R = {"x": [[1, 0, 0], [0, c, -s], [0, s, c]], "y": [[c, 0, s], [0, 1, 0], [-s, 0, c]],
         "z": [[c, -s, 0], [s, c, 0], [0, 0, 1]]}[axis]
    return torch.tensor(R, dtype=torch.float64)


def _T(R, t):
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3], T[:3, 3] = R, torch.tensor(t, dtype=torch.float64)
    return T


ANGLES = (0.0, 1e-9, 1e-4, 0.05, 0.0999, 0.1, 0.1001, 0.5, 1.5, 2.5, 3.0, math.pi - 1e-4)


def _axis_angles(dtype=torch.float64):
    axes = torch.nn.functional.normalize(torch.randn(len(ANGLES), 3, dtype=torch.float64), dim=-1)
    return (axes * torch.tensor(ANGLES, dtype=torch.float64)[:, None]).to(dtype)


def test_pose_vec_to_mat_matches_matrix_exponential():
    w = _axis_angles()
    t = torch.randn(len(ANGLES), 3, dtype=torch.float64)
    T = pose_vec_to_mat(w, t)
    expected = torch.linalg.matrix_exp(_skew_ref(w))
    assert (T[:, :3, :3] - expected).abs().max() < 1e-13
    assert torch.equal(T[:, :3, 3], t)
    assert torch.equal(T[:, 3], torch.tensor([0, 0, 0, 1.0], dtype=torch.float64).expand(len(ANGLES), 4))
    R = T[:, :3, :3]
    assert (R @ R.transpose(1, 2) - torch.eye(3, dtype=torch.float64)).abs().max() < 1e-13
    assert (torch.linalg.det(R) - 1).abs().max() < 1e-13
    R32 = pose_vec_to_mat(w.float(), t.float())[:, :3, :3]
    assert (R32.double() - expected).abs().max() < 1e-6


def test_pose_vec_to_mat_batch_dims_and_bad_input():
    w, t = torch.randn(2, 5, 3) * 0.3, torch.randn(2, 5, 3)
    T = pose_vec_to_mat(w, t)
    assert T.shape == (2, 5, 4, 4)
    assert torch.allclose(T[1, 3], pose_vec_to_mat(w[1, 3:4], t[1, 3:4])[0])
    with pytest.raises(ValueError, match="axisangle"):
        pose_vec_to_mat(torch.zeros(2, 4), torch.zeros(2, 3))
    with pytest.raises(ValueError, match="translation"):
        pose_vec_to_mat(torch.zeros(2, 3), torch.zeros(3, 3))


@pytest.mark.parametrize("angle", [0.0, 1e-6, 0.1, 0.7, 3.0])
def test_rodrigues_gradient_matches_matrix_exponential(angle):
    w = (torch.nn.functional.normalize(torch.randn(3, dtype=torch.float64), dim=0) * angle).requires_grad_()
    g = torch.randn(3, 3, dtype=torch.float64)
    (ours,) = torch.autograd.grad((axis_angle_to_matrix(w) * g).sum(), w)
    (ref,) = torch.autograd.grad((torch.linalg.matrix_exp(_skew_ref(w)) * g).sum(), w)
    assert torch.isfinite(ours).all()
    assert (ours - ref).abs().max() < 1e-10


def test_mat_to_pose_vec_round_trip():
    w = _axis_angles()
    t = torch.randn(len(ANGLES), 3, dtype=torch.float64)
    w2, t2 = mat_to_pose_vec(pose_vec_to_mat(w, t))
    assert (w2 - w).abs().max() < 1e-9
    assert torch.equal(t2, t)
    # At exactly pi the axis sign is ambiguous, but the matrix must come back.
    T = _T(_rot("y", 180.0), [1, 2, 3])
    assert (pose_vec_to_mat(*mat_to_pose_vec(T)) - T).abs().max() < 1e-12
    assert abs(float(mat_to_pose_vec(T)[0].norm()) - math.pi) < 1e-12


def test_relative_pose_error_hand_computed():
    I = torch.eye(4, dtype=torch.float64)
    te, re = relative_pose_error(_T(_rot("z", 30.0), [3, 4, 0]), I)
    assert abs(float(te) - 5) < 1e-12 and abs(float(re) - 30) < 1e-9
    T_gt = _T(_rot("x", 90.0), [1, 2, 3])
    te, re = relative_pose_error(T_gt @ _T(_rot("y", 45.0), [0, 0, 0]), T_gt)
    assert abs(float(te)) < 1e-12 and abs(float(re) - 45) < 1e-9
    T_pred = _T(_rot("x", 90.0) @ _rot("z", 180.0), [1, 2, 5])
    te, re = relative_pose_error(torch.stack([T_pred, T_gt]), torch.stack([T_gt, T_gt]))
    assert torch.allclose(te, torch.tensor([2.0, 0.0], dtype=torch.float64), atol=1e-12)
    assert torch.allclose(re, torch.tensor([180.0, 0.0], dtype=torch.float64), atol=1e-6)


# ----------------------------------------------------------------------------------------------
# SF-Net


@pytest.mark.parametrize("size", SIZES)
def test_sfnet_shapes_seeds_and_cspn_wiring(size):
    H, W = size
    net = SFNet(base_channels=4, cspn_steps=5, max_flow=0.5, ops="torch", seed_fill=False)
    tgt, src = torch.rand(2, 3, H, W), torch.rand(2, 3, H, W)
    seeds, mask = _seeds(2, H, W)
    out = net(tgt, src, seeds, mask)
    assert out["flow"].shape == out["coarse"].shape == (2, 2, H, W)
    assert out["affinity"].shape == (2, 8, H, W)
    assert torch.isfinite(out["flow"]).all()
    sel = mask.expand(-1, 2, -1, -1) > 0
    assert torch.equal(out["flow"][sel], seeds[sel])
    assert torch.equal(out["flow"], cspn_propagate_ref(out["coarse"], out["affinity"], seeds, mask, 5))
    # Near-zero initial coarse flow, far below its bound max_flow * (W, H).
    assert out["coarse"].abs().max() < 0.02 * 0.5 * W


def test_sfnet_without_propagation_takes_only_rgb():
    net = SFNet(base_channels=4, propagation=False, ops="torch")
    assert net.encoder[0][0][0].in_channels == 6 and net.head.out_channels == 2
    tgt, src = torch.rand(2, 3, 50, 70), torch.rand(2, 3, 50, 70)
    out = net(tgt, src)
    assert out["affinity"] is None and out["flow"] is out["coarse"]
    assert out["flow"].shape == (2, 2, 50, 70)
    seeds, mask = _seeds(2, 50, 70)
    assert torch.equal(net(tgt, src, seeds, mask)["flow"], out["flow"])
    assert SFNet(base_channels=4, ops="torch").encoder[0][0][0].in_channels == 9


def test_sfnet_bad_input():
    net = SFNet(base_channels=4, ops="torch")
    tgt = torch.rand(1, 3, 16, 16)
    seeds, mask = _seeds(1, 16, 16)
    with pytest.raises(ValueError, match="seeds"):
        net(tgt, tgt)
    with pytest.raises(ValueError, match="seed_mask"):
        net(tgt, tgt, seeds, mask[:, :, :8])
    with pytest.raises(ValueError, match="image_src"):
        net(tgt, torch.rand(1, 3, 16, 15), seeds, mask)
    with pytest.raises(ValueError, match="ops"):
        SFNet(ops="cuda")


@pytest.mark.parametrize("propagation", [True, False])
def test_sfnet_gradients_reach_every_parameter(propagation):
    net = SFNet(base_channels=4, propagation=propagation, cspn_steps=3, ops="torch")
    seeds, mask = _seeds(2, 48, 64)
    out = net(torch.rand(2, 3, 48, 64), torch.rand(2, 3, 48, 64), seeds, mask)
    (out["flow"] * torch.randn_like(out["flow"])).sum().backward()
    _assert_all_grads(net)


def test_sfnet_warp_backend_matches_torch():
    torch.manual_seed(1)
    net_t = SFNet(base_channels=4, cspn_steps=4, ops="torch")
    net_w = SFNet(base_channels=4, cspn_steps=4, ops="warp")
    net_w.load_state_dict(net_t.state_dict())
    tgt, src = torch.rand(2, 3, 50, 70), torch.rand(2, 3, 50, 70)
    seeds, mask = _seeds(2, 50, 70)
    g = torch.randn(2, 2, 50, 70)
    flows = []
    for net in (net_t, net_w):
        flow = net(tgt, src, seeds, mask)["flow"]
        (flow * g).sum().backward()
        flows.append(flow.detach())
    assert (flows[0] - flows[1]).abs().max() < 1e-4 * max(float(flows[0].abs().max()), 1)
    for (name, p_t), p_w in zip(net_t.named_parameters(), net_w.parameters()):
        scale = max(float(p_t.grad.abs().max()), 1e-6)
        assert (p_t.grad - p_w.grad).abs().max() < 1e-3 * scale, name


# ----------------------------------------------------------------------------------------------
# DepthNet


def _small_depthnet(**kw):
    return DepthNet(encoder_width=8, decoder_channels=4, **kw)


def _native_size(n: int, s: int) -> int:
    for _ in range(s):  # every stride-2 layer of the ResNet (7x7 conv, max pool, 3x3 convs) ceil-divides
        n = (n + 1) // 2
    return n


@pytest.mark.parametrize("size", SIZES)
def test_depthnet_shapes_and_ranges(size):
    H, W = size
    torch.manual_seed(3)
    net = _small_depthnet(normalize="none", center_logits=False, min_depth=0.1, max_depth=10.0).eval()
    x = torch.rand(2, 3, H, W)
    out = net(x)
    assert len(out["depth"]) == len(out["disp"]) == 4
    for d, disp in zip(out["depth"], out["disp"]):
        assert d.shape == disp.shape == (2, 1, H, W)
        assert (d >= 0.1).all() and (d <= 10.0).all()
        assert torch.allclose(d, 1 / (1 / 10.0 + (1 / 0.1 - 1 / 10.0) * disp), rtol=1e-6)
    for mode in ("mean", "mean_disp"):
        other = _small_depthnet(normalize=mode, center_logits=False).eval()
        other.load_state_dict(net.state_dict())
        for d_raw, d in zip(out["depth"], other(x)["depth"]):
            if mode == "mean":
                assert torch.allclose(d.mean(dim=(1, 2, 3)), torch.ones(2), atol=1e-5)
                assert torch.allclose(d, d_raw / d_raw.mean(dim=(1, 2, 3), keepdim=True), rtol=1e-5)
            else:
                assert torch.allclose((1 / d).mean(dim=(1, 2, 3)), torch.ones(2), atol=1e-5)
    native = _small_depthnet(upsample=False, scales=(0, 1, 2, 3, 4)).eval()
    for s, d in enumerate(native(x)["depth"]):
        assert d.shape == (2, 1, _native_size(H, s), _native_size(W, s))


def test_depthnet_collapsed_predicts_one():
    net = _small_depthnet(normalize="mean").eval()
    with torch.no_grad():
        for conv in net.dispconv.values():
            conv.weight.zero_()
            conv.bias.fill_(0.3)
    for d in net(torch.rand(2, 3, 48, 64))["depth"]:
        assert torch.allclose(d, torch.ones_like(d), atol=1e-6)


@pytest.mark.parametrize("normalize", ["mean", "mean_disp"])
def test_depthnet_centred_logits(normalize):
    """center_logits: per image and scale the disparity logits have mean 0 (checked through
    torch.logit of the native-size disparities), so a common offset of the logits (the heads' bias)
    changes nothing and gets no gradient; without it the offset moves every disparity."""
    torch.manual_seed(4)
    x = torch.rand(2, 3, 40, 56)
    kw = dict(normalize=normalize, upsample=False, scales=(0, 1, 2, 3))
    net = _small_depthnet(center_logits=True, **kw).eval()
    plain = _small_depthnet(center_logits=False, **kw).eval()
    plain.load_state_dict(net.state_dict())
    out = net(x)
    for disp in out["disp"]:
        logit = torch.logit(disp.double())
        assert torch.allclose(logit.mean(dim=(1, 2, 3)), torch.zeros(2, dtype=torch.float64), atol=1e-4)
    before = plain(x)["depth"]
    with torch.no_grad():
        for conv in list(net.dispconv.values()) + list(plain.dispconv.values()):
            conv.bias.add_(3.0)
    for d0, d1, p0, p1 in zip(out["depth"], net(x)["depth"], before, plain(x)["depth"]):
        assert torch.allclose(d0, d1, rtol=1e-5, atol=1e-6)
        assert not torch.allclose(p0, p1, rtol=1e-3)
    net.train()
    sum((d * torch.randn_like(d)).sum() for d in net(x)["depth"]).backward()
    for conv in net.dispconv.values():
        assert conv.bias.grad.abs().max() < 1e-4 * conv.weight.grad.abs().max()  # float32 cancellation


def test_depthnet_normalises_input_with_imagenet_statistics():
    net = _small_depthnet().eval()
    seen = []
    net.encoder.register_forward_pre_hook(lambda m, args: seen.append(args[0]))
    x = torch.rand(1, 3, 32, 32)
    net(x)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    assert torch.allclose(seen[0], (x - mean) / std)


def test_depthnet_gradients_reach_every_parameter():
    net = _small_depthnet(normalize="mean")
    out = net(torch.rand(2, 3, 48, 64))
    sum(((d * torch.randn_like(d)).sum() for d in out["depth"])).backward()
    _assert_all_grads(net)


def _torchvision_resnet_spec(blocks):
    """torchvision's ResNet (BasicBlock) state_dict keys and shapes, fc included, written out by hand."""
    spec = {"conv1.weight": (64, 3, 7, 7), "fc.weight": (1000, 512), "fc.bias": (1000,)}

    def bn(prefix, c):
        spec.update({f"{prefix}.weight": (c,), f"{prefix}.bias": (c,), f"{prefix}.running_mean": (c,),
                     f"{prefix}.running_var": (c,), f"{prefix}.num_batches_tracked": ()})

    bn("bn1", 64)
    cin = 64
    for layer, n in enumerate(blocks, start=1):
        planes = 64 * 2 ** (layer - 1)
        for j in range(n):
            p = f"layer{layer}.{j}"
            c_first = cin if j == 0 else planes
            spec[f"{p}.conv1.weight"] = (planes, c_first, 3, 3)
            bn(f"{p}.bn1", planes)
            spec[f"{p}.conv2.weight"] = (planes, planes, 3, 3)
            bn(f"{p}.bn2", planes)
            if j == 0 and layer > 1:
                spec[f"{p}.downsample.0.weight"] = (planes, cin, 1, 1)
                bn(f"{p}.downsample.1", planes)
        cin = planes
    return spec


@pytest.mark.parametrize(
    "num_layers, blocks, n_params", [(18, (2, 2, 2, 2), 11_689_512), (34, (3, 4, 6, 3), 21_797_672)]
)
def test_resnet_encoder_has_torchvision_keys(num_layers, blocks, n_params):
    spec = _torchvision_resnet_spec(blocks)
    if num_layers == 18:
        assert len(spec) == 122  # len(torchvision.models.resnet18().state_dict())
    enc = ResNetEncoder(num_layers).state_dict()
    assert set(enc) == set(spec) - {"fc.weight", "fc.bias"}
    for k, v in enc.items():
        assert tuple(v.shape) == spec[k], k
    # torchvision's published parameter counts, minus the 512 x 1000 + 1000 classifier.
    assert sum(p.numel() for p in ResNetEncoder(num_layers).parameters()) == n_params - 513_000


def test_depthnet_loads_torchvision_format_weights(tmp_path, caplog):
    source = ResNetEncoder(18)
    with torch.no_grad():
        for t in source.state_dict().values():
            if t.is_floating_point():
                t.uniform_(0.5, 1.5)
    state = dict(source.state_dict())
    state["fc.weight"], state["fc.bias"] = torch.randn(1000, 512), torch.randn(1000)
    path = tmp_path / "resnet18-torchvision.pth"
    torch.save(state, path)
    net = DepthNet(num_layers=18, pretrained_path=str(path), decoder_channels=4)
    for k, v in source.state_dict().items():
        assert torch.equal(net.encoder.state_dict()[k], v), k

    del state["layer3.1.bn2.running_var"]
    torch.save(state, path)
    with caplog.at_level(logging.WARNING), pytest.raises(KeyError, match="layer3.1.bn2.running_var"):
        DepthNet(pretrained_path=str(path), decoder_channels=4)
    assert "layer3.1.bn2.running_var" in caplog.text
    with pytest.raises(ValueError, match="encoder_width"):
        DepthNet(pretrained_path=str(path), encoder_width=32)


# ----------------------------------------------------------------------------------------------
# PoseNet


@pytest.mark.parametrize("size", SIZES)
@pytest.mark.parametrize("mode", ["rgb", "flow"])
def test_posenet_outputs(size, mode):
    H, W = size
    net = PoseNet(input=mode, base_channels=4)
    assert net.encoder[0][0].in_channels == (6 if mode == "rgb" else 4)
    tgt, src, flow = torch.rand(2, 3, H, W), torch.rand(2, 3, H, W), torch.randn(2, 2, H, W) * 5
    out = net(tgt, src, flow)
    T, vec = out["T_src_tgt"], out["pose_vec"]
    assert T.shape == (2, 4, 4) and vec.shape == (2, 6)
    assert torch.allclose(T, pose_vec_to_mat(vec[:, :3], vec[:, 3:]))
    assert vec.abs().max() < 0.05  # scaled by 0.01: near the identity at init
    # Each variant reads only its own inputs.
    other = net(torch.rand(2, 3, H, W), torch.rand(2, 3, H, W), flow) if mode == "flow" else net(tgt, src, flow * 2)
    assert torch.equal(other["pose_vec"], vec)
    (vec * torch.randn_like(vec)).sum().backward()
    _assert_all_grads(net)


@pytest.mark.parametrize("flow_scale", [1.0, 50.0])
def test_posenet_flow_input_normalisation(flow_scale):
    """F-PoseNet's input: the flow in normalised coordinates times flow_scale, then x and y."""
    H, W = 10, 14
    net = PoseNet(input="flow", base_channels=2, flow_scale=flow_scale)
    seen = []
    net.encoder.register_forward_pre_hook(lambda m, args: seen.append(args[0]))
    flow = torch.randn(1, 2, H, W) * 3
    net(flow=flow)
    xs = (torch.arange(W) * 2.0 / (W - 1) - 1).expand(H, W)
    ys = (torch.arange(H) * 2.0 / (H - 1) - 1)[:, None].expand(H, W)
    fx, fy = flow[0, 0] * 2 / (W - 1) * flow_scale, flow[0, 1] * 2 / (H - 1) * flow_scale
    expected = torch.stack([fx, fy, xs, ys])[None]
    assert torch.allclose(seen[0], expected, atol=1e-5)


def test_posenet_pose_scale_multiplies_the_output():
    """pose.pose_scale: the same weights give pose_scale x the head's mean (config to net)."""
    from configs import load_config
    from training.networks import build_depth_pose

    torch.manual_seed(0)
    a = build_depth_pose(load_config(None, ["pose.pose_scale=0.1"]))[1].eval()
    b = build_depth_pose(load_config(None, []))[1].eval()
    b.load_state_dict(a.state_dict())
    flow = torch.randn(2, 2, 24, 32)
    assert a.pose_scale == 0.1 and b.pose_scale == 0.01
    assert torch.allclose(a(flow=flow)["pose_vec"], 10 * b(flow=flow)["pose_vec"], rtol=1e-5, atol=1e-8)


def test_posenet_several_sources_and_bad_input():
    net = PoseNet(input="rgb", num_sources=2, base_channels=2)
    tgt, s1, s2 = (torch.rand(2, 3, 32, 32) for _ in range(3))
    out = net(tgt, [s1, s2])
    assert out["T_src_tgt"].shape == (2, 2, 4, 4) and out["pose_vec"].shape == (2, 2, 6)
    assert torch.equal(net(tgt, torch.cat([s1, s2], 1))["pose_vec"], out["pose_vec"])
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="flow_scale must be a finite number > 0"):
            PoseNet(input="flow", flow_scale=bad)
        with pytest.raises(ValueError, match="pose_scale must be a finite number > 0"):
            PoseNet(input="flow", pose_scale=bad)
    with pytest.raises(ValueError, match="num_sources"):
        net(tgt, [s1])
    with pytest.raises(ValueError, match="flow"):
        PoseNet(input="flow")(tgt, s1)
    with pytest.raises(ValueError, match="input"):
        PoseNet(input="depth")


# ----------------------------------------------------------------------------------------------
# checkpoints


def test_checkpoint_round_trip_gives_identical_outputs(tmp_path, caplog):
    make = lambda: {  # noqa: E731
        "sfnet": SFNet(base_channels=4, cspn_steps=3, ops="torch"),
        "depth": _small_depthnet(),
        "pose": PoseNet(input="flow", base_channels=4),
    }
    torch.manual_seed(10)
    nets = make()
    path = tmp_path / "ckpt.pt"
    torch.save({"models": {k: m.state_dict() for k, m in nets.items()}, "step": 7}, path)
    torch.manual_seed(11)
    fresh = make()
    for k, m in fresh.items():
        assert load_state(m, path, key=f"models.{k}") == ([], [])
    tgt, src = torch.rand(2, 3, 50, 70), torch.rand(2, 3, 50, 70)
    seeds, mask = _seeds(2, 50, 70)
    outs = []
    for group in (nets, fresh):
        for m in group.values():
            m.eval()
        with torch.no_grad():
            flow = group["sfnet"](tgt, src, seeds, mask)["flow"]
            outs.append((flow, group["depth"](tgt)["depth"][0], group["pose"](flow=flow)["T_src_tgt"]))
    for a, b in zip(*outs):
        assert torch.equal(a, b)

    # Missing and unexpected keys are reported, and raise unless strict=False.
    state = dict(nets["pose"].state_dict())
    state["extra.weight"] = state.pop("head.bias")
    with caplog.at_level(logging.WARNING), pytest.raises(KeyError, match="head.bias"):
        load_state(fresh["pose"], state)
    assert "extra.weight" in caplog.text and "head.bias" in caplog.text
    assert load_state(fresh["pose"], state, strict=False) == (["head.bias"], ["extra.weight"])
    with pytest.raises(KeyError, match="models"):
        load_state(fresh["pose"], path, key="model.pose")
    with pytest.raises(ValueError, match="shape mismatch"):
        load_state(PoseNet(input="rgb", base_channels=4), path, key="models.pose")


def test_densify_seeds_interpolates():
    """Normalised-convolution fill: constant seeds give that constant everywhere (exactly), an affine
    flow sampled at 2% of the pixels comes back to a small fraction of its magnitude, no seeds
    give zeros."""
    from models.sfnet import densify_seeds

    torch.manual_seed(0)
    H, W = 48, 64
    mask = (torch.rand(2, 1, H, W) < 0.02).float()
    const = torch.tensor([3.0, -1.5]).view(1, 2, 1, 1).expand(2, 2, H, W)
    torch.testing.assert_close(densify_seeds(const * mask, mask), const.contiguous(), rtol=1e-5, atol=1e-5)
    y, x = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    affine = torch.stack([0.1 * x + 2, -0.05 * y + 1])[None].expand(2, 2, H, W)
    err = (densify_seeds(affine * mask, mask) - affine).abs().mean()
    assert err < 0.1 * affine.abs().mean()
    assert densify_seeds(torch.zeros(1, 2, 5, 7), torch.zeros(1, 1, 5, 7)).abs().max() == 0


def test_sfnet_seed_fill_gives_the_seeds_prior():
    """With seed_fill the untrained net's coarse flow already follows constant seeds."""
    from models.sfnet import SFNet

    torch.manual_seed(0)
    img = torch.rand(1, 3, 32, 40)
    mask = (torch.rand(1, 1, 32, 40) < 0.05).float()
    seeds = torch.tensor([4.0, 2.0]).view(1, 2, 1, 1) * mask
    with_fill = SFNet(base_channels=4, cspn_steps=2, ops="torch")(img, img, seeds, mask)["coarse"]
    without = SFNet(base_channels=4, cspn_steps=2, ops="torch", seed_fill=False)(img, img, seeds, mask)["coarse"]
    assert (with_fill[:, 0] - 4.0).abs().mean() < 0.5 and without[:, 0].abs().mean() < 0.5


def _rotation_flow(B=2, H=37, W=51, deg=3.0, seed=0):
    """The exact flow of a camera rotation (a homography K R K^-1), from kernels.reference."""
    from kernels.reference import rigid_flow_ref
    from models.transforms import pose_vec_to_mat

    g = torch.Generator().manual_seed(seed)
    K = torch.tensor([[0.8 * W, 0, (W - 1) / 2], [0, 0.8 * W, (H - 1) / 2], [0, 0, 1]], dtype=torch.float64).expand(B, 3, 3)
    rot = torch.deg2rad(torch.tensor(deg, dtype=torch.float64)) * torch.nn.functional.normalize(torch.randn(B, 3, generator=g, dtype=torch.float64), dim=1)
    depth = 1 + 3 * torch.rand(B, 1, H, W, generator=g, dtype=torch.float64)  # no translation: depth-free
    return rigid_flow_ref(depth, K, pose_vec_to_mat(rot, torch.zeros(B, 3, dtype=torch.float64)))[0].float(), g


def test_homography_flow_recovers_a_rotation_from_seeds_with_outliers():
    """homography_flow against the exact flow of a rotation: seeds at 3 % of the pixels, a tenth of
    them moved by 5-10 px, give the flow everywhere (also at the borders, where the normalised-
    convolution fill flattens it); fewer than 8 seeds give zeros."""
    from models.sfnet import densify_seeds, homography_flow

    flow, g = _rotation_flow()
    mask = (torch.rand(flow[:, :1].shape, generator=g) < 0.03).float()
    bad = (torch.rand(flow[:, :1].shape, generator=g) < 0.1).float() * mask
    seeds = (flow + bad * (5 + 5 * torch.rand(flow.shape, generator=g))) * mask
    est = homography_flow(seeds, mask)
    assert (est - flow).norm(dim=1).max() < 0.02
    assert (densify_seeds(seeds, mask) - flow).norm(dim=1).mean() > 10 * (est - flow).norm(dim=1).mean()
    few = torch.zeros_like(mask)
    few.view(-1)[:7] = 1
    assert homography_flow(seeds * few, few).abs().max() == 0


def test_sfnet_fill_base_homography_follows_a_rotation():
    """With fill_base "homography" the untrained net's coarse flow is the rotation's flow up to its
    small initial residual; with the plain fill it is flattened towards the seeds' mean."""
    from models.sfnet import SFNet

    flow, g = _rotation_flow(B=1, H=32, W=40, seed=1)
    mask = (torch.rand(flow[:, :1].shape, generator=g) < 0.05).float()
    img = torch.rand(1, 3, 32, 40, generator=g)
    torch.manual_seed(0)
    homog = SFNet(base_channels=4, cspn_steps=2, ops="torch", fill_base="homography")(img, img, flow * mask, mask)["coarse"]
    torch.manual_seed(0)
    plain = SFNet(base_channels=4, cspn_steps=2, ops="torch")(img, img, flow * mask, mask)["coarse"]
    e_h, e_p = (homog - flow).norm(dim=1).mean(), (plain - flow).norm(dim=1).mean()
    assert e_h < 0.1 and e_p > 3 * e_h
