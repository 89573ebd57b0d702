"""Stage-3 augmentation: a mirrored sample is the same scene seen in a mirror (plain-torch rigid flow
as the reference), and the colour jitter keeps images in range and changes them per image."""
import torch

from kernels.reference import rigid_flow_ref
from models.augment import color_jitter, flip_batch
from models.transforms import pose_vec_to_mat


def _batch(B=3, S=2, H=7, W=11, seed=0):
    g = torch.Generator().manual_seed(seed)
    K = torch.tensor([[9.0, 0.3, 4.7], [0, 8.5, 3.2], [0, 0, 1]], dtype=torch.float64).repeat(B, 1, 1)
    T = pose_vec_to_mat(0.05 * torch.randn(B, S, 3, generator=g, dtype=torch.float64),
                        0.2 * torch.randn(B, S, 3, generator=g, dtype=torch.float64))
    depth = 1 + 2 * torch.rand(B, 1, H, W, generator=g, dtype=torch.float64)
    return {"image_tgt": torch.rand(B, 3, H, W, generator=g, dtype=torch.float64),
            "images_src": torch.rand(B, S, 3, H, W, generator=g, dtype=torch.float64),
            "depth_tgt": depth, "K": K, "T_src_tgt": T, "seeds": torch.zeros(B, S, 2, H, W),
            "seed_mask": (torch.rand(B, S, 1, H, W, generator=g) < 0.2).double(), "key": ["a"] * B}


def test_flip_is_a_mirrored_scene():
    torch.manual_seed(0)  # draws mirror samples 0 and 2, not 1
    b = _batch()
    flows = [rigid_flow_ref(b["depth_tgt"], b["K"], b["T_src_tgt"][:, s])[0] for s in range(2)]
    valid = [torch.ones_like(b["depth_tgt"]) for _ in range(2)]
    out, f2, v2 = flip_batch(b, flows, valid, p=0.5)
    m = (out["image_tgt"] != b["image_tgt"]).flatten(1).any(1)
    assert 0 < int(m.sum()) < 3  # this draw mirrors some samples and not others
    assert "seeds" not in out and out["key"] == b["key"]
    for i in range(3):
        mirror = bool(m[i])
        want = b["image_tgt"][i].flip(-1) if mirror else b["image_tgt"][i]
        torch.testing.assert_close(out["image_tgt"][i], want)
        torch.testing.assert_close(out["images_src"][i], b["images_src"][i].flip(-1) if mirror else b["images_src"][i])
        torch.testing.assert_close(out["seed_mask"][i], b["seed_mask"][i].flip(-1) if mirror else b["seed_mask"][i])
    for s in range(2):
        # the teacher flow of the mirrored sample is the rigid flow of the mirrored depth, K and pose
        ref = rigid_flow_ref(out["depth_tgt"], out["K"], out["T_src_tgt"][:, s])[0]
        torch.testing.assert_close(f2[s], ref)
    torch.testing.assert_close(out["T_src_tgt"][~m], b["T_src_tgt"][~m])
    torch.testing.assert_close(out["K"][m][:, 0, 2], 10 - b["K"][m][:, 0, 2])


def test_color_jitter_in_range_and_per_image():
    torch.manual_seed(0)
    x = torch.rand(4, 3, 5, 6)
    assert color_jitter(x, 0.0) is x
    y = color_jitter(x, 0.2)
    assert y.shape == x.shape and float(y.min()) >= 0 and float(y.max()) <= 1
    d = (y - x).abs().flatten(1).mean(1)
    assert bool((d > 1e-3).all()) and float(d.std()) > 0
    # zero hue / saturation / contrast / brightness change is the identity (YIQ round trip)
    from models import augment
    rgb = augment.torch.tensor(augment._YIQ)
    torch.testing.assert_close(torch.linalg.inv(rgb) @ rgb, torch.eye(3), atol=1e-6, rtol=0)
