"""Stage 2's parallax test over a sample's pairs (``filter.pairs``): on frames made by known warps of
one textured image, the widest pair and each target-source pair give the decisions the warps imply."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from configs import load_config
from training.rotation_filter import _parallax_tests

H, W = 96, 128
K = np.array([[104.0, 0, 63.5], [0, 104.0, 47.5], [0, 0, 1]])


def _texture(seed=0):
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (H * 2, W * 2, 3)).astype(np.float32), (0, 0), 2.0)
    for _ in range(60):  # corners and blobs for SIFT
        x, y = rng.integers(0, 2 * W), rng.integers(0, 2 * H)
        cv2.circle(img, (int(x), int(y)), int(rng.integers(3, 9)), [float(c) for c in rng.uniform(0, 255, 3)], -1)
    return img


def _rot_h(deg):
    a = math.radians(deg)
    Rm = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    return K @ Rm @ np.linalg.inv(K)


def _zoom_h(s):
    """A forward move towards a fronto-parallel plane: pixels scale about the principal point (no
    rotation fits it: the residual is about (s - 1) x the distance from the centre)."""
    c = np.array([[1, 0, K[0, 2]], [0, 1, K[1, 2]], [0, 0, 1]])
    return c @ np.diag([s, s, 1.0]) @ np.linalg.inv(c)


def _frame(tex, Hm):
    """The target crop (centre of tex) mapped by Hm: src(x) = tgt(Hm^-1 x)."""
    shift = np.array([[1, 0, W / 2], [0, 1, H / 2], [0, 0, 1]])  # target pixel -> texture pixel
    out = cv2.warpPerspective(tex, shift @ np.linalg.inv(Hm), (W, H), flags=cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR)
    return torch.from_numpy(out / 255.0).permute(2, 0, 1).float().contiguous()


class _Samples(torch.utils.data.Dataset):
    """Items with sources at offsets (-2, 2): (name, warp of source -2, warp of source +2)."""

    def __init__(self, cases):
        self.items = []
        for i, (name, h0, h1) in enumerate(cases):
            tex = _texture(i)
            self.items.append({"key": name, "image_tgt": _frame(tex, np.eye(3)),
                               "images_src": [_frame(tex, h0), _frame(tex, h1)], "K": torch.from_numpy(K)})

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        return self.items[i]


CASES = [("rotations", _rot_h(-2.0), _rot_h(2.0)),  # a rotation both ways: every test says rotation
         ("rotation_then_move", _rot_h(-2.0), _zoom_h(1.06)),  # one pair moves: no test says rotation
         ("there_and_back", _zoom_h(1.06), _zoom_h(1.06))]  # the outer frames agree, the target lies between


@pytest.mark.parametrize("pairs, expected", [("widest", [True, False, True]), ("sources", [True, False, False])])
def test_parallax_pairs(pairs, expected):
    cfg = load_config(["configs/quick.yaml"], [f"filter.pairs={pairs}", "data.offsets=[-2,2]", "data.num_workers=0"])
    tests = _parallax_tests(cfg, _Samples(CASES))
    assert [tests[name][0] for name, _, _ in CASES] == expected
    for name, _, _ in CASES:
        values = tests[name][1]
        assert len(values) == (1 if pairs == "widest" else 2) and all(v is not None for v in values)
    # The residuals are the warps': matching noise for a rotation, about 0.06 x radius for the zoom.
    rot = tests["rotations"][1]
    assert max(rot) < 0.2
    if pairs == "sources":
        assert tests["rotation_then_move"][1][0] < 0.2 < 1.0 < tests["rotation_then_move"][1][1]


def test_sample_without_matches_is_kept():
    flat = torch.full((3, H, W), 0.5)
    ds = [{"key": "blank", "image_tgt": flat, "images_src": [flat, flat], "K": torch.from_numpy(K)}]
    cfg = load_config(["configs/quick.yaml"], ["filter.pairs=sources", "data.offsets=[-2,2]"])
    assert _parallax_tests(cfg, ds) == {"blank": (False, [None, None])}


def test_filter_json_is_reused_only_for_the_settings_it_was_written_for(tmp_path, caplog):
    """stage2_filter reads back a filter.json written for the same settings (a hand-edited list comes
    back as it is) and recomputes one written for other settings or none recorded (a run folder
    prefilled from another job), its decisions then those of the parallax test under the new settings."""
    import json
    import logging
    from types import SimpleNamespace

    from training.rotation_filter import stage2_filter

    rt = SimpleNamespace(is_main=True, barrier=lambda: None)
    samples = _Samples(CASES)
    path = tmp_path / "filter.json"

    def cfg(pairs):
        return load_config(["configs/quick.yaml"], [f"filter.pairs={pairs}", "data.offsets=[-2,2]", "data.num_workers=0"])

    def expected(pairs):  # the decisions straight from the test
        return [name for name, (rotation, _) in _parallax_tests(cfg(pairs), samples).items() if not rotation]

    assert stage2_filter(cfg("widest"), rt, tmp_path, samples, None) == expected("widest") == ["rotation_then_move"]
    record = json.loads(path.read_text())
    record["kept"] = ["edited"]
    path.write_text(json.dumps(record))
    assert stage2_filter(cfg("widest"), rt, tmp_path, samples, None) == ["edited"]  # same settings: read back

    with caplog.at_level(logging.WARNING, logger="training.rotation_filter"):
        kept = stage2_filter(cfg("sources"), rt, tmp_path, samples, None)
    assert kept == expected("sources") == ["rotation_then_move", "there_and_back"]
    assert "written for other settings" in caplog.text
    assert json.loads(path.read_text())["settings"]["pairs"] == "sources"

    record = json.loads(path.read_text())
    del record["settings"]  # written before the settings were recorded
    record["kept"] = ["edited"]
    path.write_text(json.dumps(record))
    assert stage2_filter(cfg("sources"), rt, tmp_path, samples, None) == expected("sources")
