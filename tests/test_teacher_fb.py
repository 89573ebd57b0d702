"""loss.teacher_fb: SF-Net's flow tested forward-backward against the reversed pair's flow. The reversed
seeds against a per-seed loop, the mask against grid_sample and the test written out, and the teacher
and its cache giving SF-Net's masks."""
import numpy as np
import pytest
import torch
import torch.nn.functional as F

import kernels
import train
from configs import ConfigError, load_config
from data import synthetic
from training.networks import FB_ALPHA, backward_seeds, forward_backward_mask


@pytest.fixture(scope="module")
def tiny_set(tmp_path_factory):
    return synthetic.generate("tiny", 0, tmp_path_factory.mktemp("tiny") / "set", progress=False)


def _loop_backward_seeds(seeds, mask):
    B, _, H, W = seeds.shape
    out, got, taken = np.zeros((B, 2, H, W)), np.zeros((B, 1, H, W)), set()
    for b in range(B):
        for y in range(H):
            for x in range(W):  # row-major: the first seed to land on a pixel keeps it
                if mask[b, 0, y, x] <= 0.5:
                    continue
                u, v = seeds[b, :, y, x].tolist()
                xs, ys = int(np.round(x + u)), int(np.round(y + v))
                if 0 <= xs < W and 0 <= ys < H and (b, ys, xs) not in taken:
                    taken.add((b, ys, xs))
                    out[b, :, ys, xs] = (-u, -v)
                    got[b, 0, ys, xs] = 1
    return out, got


def test_backward_seeds_against_a_loop():
    torch.manual_seed(0)
    B, H, W = 2, 9, 13
    seeds = torch.randn(B, 2, H, W, dtype=torch.float64) * 3  # many land outside or on one pixel
    mask = (torch.rand(B, 1, H, W) < 0.4).double()
    seeds[0, :, 2, 3] = float("nan")  # a non-finite value where there is no seed is ignored
    mask[0, 0, 2, 3] = 0
    got, got_mask = backward_seeds(seeds.transpose(2, 3).contiguous().transpose(2, 3), mask)  # non-contiguous
    want, want_mask = _loop_backward_seeds(seeds.numpy(), mask.numpy())
    np.testing.assert_array_equal(got_mask.numpy(), want_mask)
    np.testing.assert_array_equal(got.numpy(), want)
    assert 0 < want_mask.sum() < mask.sum()  # some dropped, some kept


def _grid_sample_back(bwd, fwd):
    B, _, H, W = fwd.shape
    y, x = torch.meshgrid(torch.arange(H, dtype=fwd.dtype), torch.arange(W, dtype=fwd.dtype), indexing="ij")
    px, py = x + fwd[:, 0], y + fwd[:, 1]
    grid = torch.stack([2 * px / (W - 1) - 1, 2 * py / (H - 1) - 1], -1)
    back = F.grid_sample(bwd, grid, mode="bilinear", padding_mode="border", align_corners=True)
    inside = (px >= 0) & (px <= W - 1) & (py >= 0) & (py <= H - 1)
    return back, inside[:, None]


@pytest.mark.parametrize("name", ["torch", "warp"])
def test_forward_backward_mask_against_grid_sample(name):
    torch.manual_seed(1)
    B, H, W = 2, 11, 14
    fwd = torch.randn(B, 2, H, W, dtype=torch.float64) * 2
    bwd = -fwd + torch.randn(B, 2, H, W, dtype=torch.float64) * 0.8  # near the inverse: both outcomes
    got = forward_backward_mask(kernels.ops(name), fwd, bwd.transpose(2, 3).contiguous().transpose(2, 3))
    back, inside = _grid_sample_back(bwd, fwd)
    diff = ((fwd + back) ** 2).sum(1, keepdim=True)
    mag = (fwd ** 2).sum(1, keepdim=True) + (back ** 2).sum(1, keepdim=True)
    want = ((diff < FB_ALPHA[0] * mag + FB_ALPHA[1]) & inside).double()
    torch.testing.assert_close(got, want, rtol=0, atol=0)
    assert 0 < float(want.mean()) < 1


def test_a_translation_and_its_inverse_agree_inside_the_image():
    """A shift of 2 px right: the backward flow, a shift of 2 px left, agrees wherever p + 2 is inside."""
    H, W = 6, 9
    fwd = torch.zeros(1, 2, H, W, dtype=torch.float64)
    fwd[:, 0] = 2.0
    got = forward_backward_mask(kernels.ops("warp"), fwd, -fwd)
    want = torch.zeros(1, 1, H, W, dtype=torch.float64)
    want[..., : W - 2] = 1
    torch.testing.assert_close(got, want, rtol=0, atol=0)


def test_teacher_and_cache_give_the_masks_of_the_reversed_pairs(tiny_set, tmp_path):
    cfg = load_config("configs/tiny.yaml", [f"data.root={tiny_set}", f"data.cache_dir={tmp_path / 'c'}",
                                            "loss.teacher_fb=true"])
    rt = train.Runtime("cpu", single=True)
    ds = train.build_dataset(cfg, tiny_set, "train")
    ds = train.WithSeeds(ds, train.compute_seeds(cfg, ds, tiny_set, rt))
    torch.manual_seed(0)
    sfnet = train.build_sfnet(cfg).eval()
    ops = kernels.ops("warp")
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=2)))
    flows, valid = train.teacher_flows(cfg, ops, sfnet, batch)
    S = batch["images_src"].shape[1]
    for s in range(S):  # each source by hand: SF-Net on the reversed pair with the reversed seeds
        seeds, mask = backward_seeds(batch["seeds"][:, s], batch["seed_mask"][:, s])
        with torch.no_grad():
            back = sfnet(batch["images_src"][:, s], batch["image_tgt"], seeds, mask)["flow"]
        torch.testing.assert_close(valid[s], forward_backward_mask(ops, flows[s], back), rtol=0, atol=0)
    cache = train.TeacherCache()
    cache(cfg, ops, sfnet, batch)
    again_flows, again_valid = cache(cfg, ops, sfnet, batch)
    for a, b in zip(valid, again_valid):
        torch.testing.assert_close(b, a, rtol=0, atol=0)
    off = load_config("configs/tiny.yaml", [f"data.root={tiny_set}", f"data.cache_dir={tmp_path / 'c'}"])
    assert train.teacher_flows(off, ops, sfnet, batch)[1] is None


def test_refused_without_an_sfnet_teacher():
    for sup in ("photometric", "flow_gt"):
        with pytest.raises(ConfigError, match="loss.teacher_fb"):
            load_config("configs/tiny.yaml", ["loss.teacher_fb=true", f"supervision={sup}"])
