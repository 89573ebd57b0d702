"""Your own video (data/video.py): a folder of frames or a video file, intrinsics.txt or a field of view,
the bad inputs a user meets, and the TUM sample exported as a plain folder (data/export_frames.py)
against the TUM loader; train.py and eval.py predict on such a folder end to end.

References: frames the test writes itself, intrinsics worked out by hand (scaling under the pixel-centre
rule, the pinhole of a 90-degree field of view), the frames OpenCV decodes from the test's own clip,
and the TUM loader.
"""
from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
import torch

from conftest import shared_data
from data.export_frames import export_frames
from data.registry import build_dataset
from data.tum import TUMDataset
from data.video import VideoFrames, natural_key, read_video_intrinsics
from data.visualize import ContactSheet

RNG = np.random.default_rng(0)
K_TXT = "20 0 15.5\n0 21 11.5\n0 0 1\n"  # for 32x24 frames
K = np.array([[20.0, 0, 15.5], [0, 21, 11.5], [0, 0, 1]])


def frame(i, h=24, w=32):
    """A smooth picture that changes with i (survives JPEG / MJPG compression)."""
    y, x = np.mgrid[0:h, 0:w]
    r = 128 + 100 * np.sin((x + 3 * i) / 5.0)
    g = 128 + 100 * np.cos((y - 2 * i) / 4.0)
    b = 128 + 80 * np.sin((x + y + 5 * i) / 7.0)
    return np.stack([r, g, b], -1).round().astype(np.uint8)


def write_folder(d, names, h=24, w=32, intrinsics=K_TXT):
    d.mkdir(parents=True, exist_ok=True)
    imgs = {}
    for i, name in enumerate(names):
        imgs[name] = frame(i, h, w)
        assert cv2.imwrite(str(d / name), imgs[name][..., ::-1])
    if intrinsics is not None:
        (d / "intrinsics.txt").write_text(intrinsics)
    return imgs


def one_line_error(exc_info):
    assert "\n" not in str(exc_info.value), str(exc_info.value)


# ------------------------------------------------------------------------------------------------
# a folder of frames
# ------------------------------------------------------------------------------------------------


def test_folder_order_stride_depth_and_values(tmp_path):
    names = [f"frame_{n}.png" for n in (10, 2, 1, 11, 3)] + ["frame_4.jpg"]
    imgs = write_folder(tmp_path / "walk", names)
    assert sorted(names, key=natural_key) == ["frame_1.png", "frame_2.png", "frame_3.png", "frame_4.jpg",
                                             "frame_10.png", "frame_11.png"]
    ds = VideoFrames(tmp_path / "walk", offsets=(-1, 1))
    assert ds.keys == ["walk/frame_2", "walk/frame_3", "walk/frame_4", "walk/frame_10"]
    it = ds[0]
    np.testing.assert_allclose(it["image_tgt"].numpy(), imgs["frame_2.png"].transpose(2, 0, 1) / 255.0, atol=1e-6)
    np.testing.assert_allclose(it["images_src"][1].numpy(), imgs["frame_3.png"].transpose(2, 0, 1) / 255.0, atol=1e-6)
    np.testing.assert_allclose(it["K"].numpy(), K)
    assert "T_src_tgt" not in it and "depth_tgt" not in it
    # stride 2 keeps frames 1, 3, 10 (of 1, 2, 3, 4, 10, 11); offsets count the kept frames
    assert VideoFrames(tmp_path / "walk", offsets=(-1, 1), stride=2).keys == ["walk/frame_3"]
    # depth/ with the frames' names, uint16 mm
    depths = {}
    for name in names:
        depths[name] = RNG.integers(0, 6000, (24, 32)).astype(np.uint16)
        (tmp_path / "walk" / "depth").mkdir(exist_ok=True)
        assert cv2.imwrite(str(tmp_path / "walk" / "depth" / f"{name.rsplit('.', 1)[0]}.png"), depths[name])
    it = VideoFrames(tmp_path / "walk", size=(12, 16), offsets=(-1, 1))[2]  # target frame_4
    np.testing.assert_allclose(it["depth_tgt"][0].numpy(), depths["frame_4.jpg"][1::2, 1::2] / 1000.0, rtol=1e-6)
    # the intrinsics halved under the pixel-centre rule: f / 2, (c + 0.5) / 2 - 0.5
    np.testing.assert_allclose(it["K"].numpy(), [[10, 0, 7.5], [0, 10.5, 5.5], [0, 0, 1]], rtol=1e-6)


def test_image_size_reads_headers(tmp_path):
    from data.image_io import UnreadableFileError, image_size

    img = frame(0, 37, 53)
    for name, params in [("a.png", []), ("a.jpg", []), ("p.jpg", [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])]:
        assert cv2.imwrite(str(tmp_path / name), img, params)
        assert image_size(tmp_path / name) == cv2.imread(str(tmp_path / name)).shape[:2] == (37, 53)
    _truncate(tmp_path / "a.jpg")
    with pytest.raises(UnreadableFileError, match="truncated JPEG"):
        image_size(tmp_path / "a.jpg")


def test_intrinsics_formats_scaling_and_field_of_view(tmp_path):
    p = tmp_path / "intrinsics.txt"
    p.write_text("# calibrated\n" + K_TXT)
    np.testing.assert_allclose(read_video_intrinsics(p, (24, 32)), K)
    p.write_text("20 21 15.5 11.5\n")
    np.testing.assert_allclose(read_video_intrinsics(p, (24, 32)), K)
    # calibrated at 2x the frames' size: f / 2 and (c + 0.5) / 2 - 0.5
    p.write_text("40 42 31.5 23.5  # at full resolution\n64 48\n")
    np.testing.assert_allclose(read_video_intrinsics(p, (24, 32)), K, atol=1e-12)
    p.write_text("40 0 31.5\n0 42 23.5\n0 0 1\n64 48\n")
    np.testing.assert_allclose(read_video_intrinsics(p, (24, 32)), K, atol=1e-12)
    # no file: a 90-degree field of view puts the image's edge at 45 degrees, f = W / 2
    K90 = read_video_intrinsics(tmp_path / "absent.txt", (24, 32), fov_deg=90.0)
    np.testing.assert_allclose(K90, [[16, 0, 15.5], [0, 16, 11.5], [0, 0, 1]], atol=1e-12)
    K60 = read_video_intrinsics(tmp_path / "absent.txt", (24, 32), fov_deg=60.0)
    assert math.isclose(math.degrees(2 * math.atan((32 / 2) / K60[0, 0])), 60.0)
    # a file wins over the field of view
    np.testing.assert_allclose(read_video_intrinsics(p, (24, 32), fov_deg=60.0), K, atol=1e-12)


BAD_INTRINSICS = [
    ("another aspect ratio", "40 42 31.5 23.5\n64 40\n",
     r"intrinsics for 64x40 do not fit the 32x24 frames \(another aspect ratio: cropped\?\)"),
    ("principal point outside", "300 300 320 240\n",
     r"the principal point \(320, 240\) lies outside the 32x24 frames: .*add a line 'width height'"),
    ("two numbers", "20 21\n", r"expected 3 lines of 3 numbers or one line 'fx fy cx cy'"),
    ("text", "fx fy cx cy\n", r"intrinsics.txt:1: expected numbers, got 'fx fy cx cy'"),
    ("size not integer", "20 21 15.5 11.5\n32.5 24\n", r"the last line must be the image size 'width height'"),
    ("negative focal", "-20 21 15.5 11.5\n", r"not a pinhole intrinsics matrix"),
]


@pytest.mark.parametrize("text, pattern", [c[1:] for c in BAD_INTRINSICS], ids=[c[0] for c in BAD_INTRINSICS])
def test_intrinsics_that_do_not_fit(tmp_path, text, pattern):
    write_folder(tmp_path / "v", [f"{i:03d}.png" for i in range(4)], intrinsics=text)
    with pytest.raises(ValueError, match=pattern) as e:
        VideoFrames(tmp_path / "v")
    one_line_error(e)
    assert "intrinsics.txt" in str(e.value)


def _truncate(p):
    p.write_bytes(p.read_bytes()[:100])


def _depth_without_002(d):
    (d / "depth").mkdir()
    for i in (0, 1, 3, 4, 5):
        cv2.imwrite(str(d / "depth" / f"{i:03d}.png"), np.ones((24, 32), np.uint16))


def _remove(d):
    for p in d.iterdir():
        p.unlink()
    d.rmdir()


BAD_FOLDERS = [
    ("empty folder", lambda d: [p.unlink() for p in d.glob("*.png")], ValueError,
     r"video folder .*/v holds no .png/.jpg/.jpeg frames; put the frames there, or pass a video file"),
    ("unreadable frame", lambda d: _truncate(d / "003.png"), ValueError,
     r"/v/003.png: unreadable frame \(truncated PNG.*\); replace or delete it"),
    ("not an image", lambda d: (d / "003.png").write_bytes(b"hello"), ValueError,
     r"/v/003.png: unreadable frame \(not a PNG file"),
    ("frames of different sizes", lambda d: cv2.imwrite(str(d / "002.png"), frame(0, 24, 30)), ValueError,
     r"/v/002.png is 30x24 but 000.png is 32x24: every frame must have one size"),
    ("no intrinsics, no field of view", lambda d: (d / "intrinsics.txt").unlink(), FileNotFoundError,
     r"/v/intrinsics.txt is missing: write the camera's intrinsics there .* --set data.fov_deg=DEGREES"),
    ("a depth map missing", _depth_without_002, ValueError,
     r"/v/depth/002.png is missing \(frame 002\): give every frame a depth map .*or remove"),
    ("one frame in two formats", lambda d: cv2.imwrite(str(d / "002.jpg"), frame(0)), ValueError,
     r"frames \['002'\] exist in two formats; keep one of each"),
    ("folder missing", _remove, FileNotFoundError,
     r"video root .*/v does not exist"),
]


@pytest.mark.parametrize("damage, exc, pattern", [c[1:] for c in BAD_FOLDERS], ids=[c[0] for c in BAD_FOLDERS])
def test_bad_folders(tmp_path, damage, exc, pattern):
    write_folder(tmp_path / "v", [f"{i:03d}.png" for i in range(6)])
    damage(tmp_path / "v")
    with pytest.raises(exc, match=pattern) as e:
        VideoFrames(tmp_path / "v", offsets=(-1, 1))
    one_line_error(e)


def test_too_few_frames_for_the_offsets(tmp_path):
    write_folder(tmp_path / "v", [f"{i:03d}.png" for i in range(6)])
    assert len(VideoFrames(tmp_path / "v", offsets=(-2, 2))) == 2
    with pytest.raises(ValueError, match=r"v: 6 frames \(stride 1\) are too few for offsets \(-3, 3\), whose items "
                                         r"span 7 frames; use smaller data.offsets") as e:
        VideoFrames(tmp_path / "v", offsets=(-3, 3))
    one_line_error(e)
    with pytest.raises(ValueError, match=r"3 frames \(stride 2\) are too few for offsets \(-2, 2\)"):
        VideoFrames(tmp_path / "v", offsets=(-2, 2), stride=2)
    with pytest.raises(ValueError, match=r"sequence 'v' has 6 frames, too few for a train and a val part"):
        VideoFrames(tmp_path / "v", offsets=(-1, 1), split="train")
    with pytest.raises(ValueError, match="stride must be an int >= 1, got 0"):
        VideoFrames(tmp_path / "v", stride=0)


# ------------------------------------------------------------------------------------------------
# a video file
# ------------------------------------------------------------------------------------------------


@pytest.fixture
def clip(tmp_path):
    """A 9-frame MJPG .avi at 32x24 with intrinsics.txt beside it, and the frames it was made from."""
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30, (32, 24))
    assert writer.isOpened(), "this OpenCV build cannot write MJPG"
    written = [frame(i) for i in range(9)]
    for img in written:
        writer.write(img[..., ::-1])
    writer.release()
    (tmp_path / "intrinsics.txt").write_text(K_TXT)
    return path, written


def test_video_file_works_like_a_folder(tmp_path, clip):
    path, written = clip
    # the reference: the frames OpenCV decodes from the clip, written as a plain folder
    cap = cv2.VideoCapture(str(path))
    decoded = []
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        decoded.append(bgr[..., ::-1])
    assert len(decoded) == 9
    for i, img in enumerate(decoded):  # in order, and close to what was written (MJPG is lossy)
        assert np.abs(img.astype(float) - written[i]).mean() < 8
        assert i == int(np.argmin([np.abs(img.astype(float) - w).mean() for w in written]))
    write_folder(tmp_path / "frames", [], intrinsics=K_TXT)
    for i, img in enumerate(decoded):
        cv2.imwrite(str(tmp_path / "frames" / f"{i:06d}.png"), img[..., ::-1])
    for size, atol in [(None, 0.0), ((12, 16), 0.5 / 255 + 1e-6)]:  # resized video frames are kept as 8 bits
        video = build_dataset("video", path, size=size, offsets=(-2, 2))
        folder = VideoFrames(tmp_path / "frames", size=size, offsets=(-2, 2))
        assert video.keys == [f"clip/{i:06d}" for i in range(2, 7)]
        assert [k.split("/")[1] for k in folder.keys] == [k.split("/")[1] for k in video.keys]
        for a, b in zip(video, folder):
            np.testing.assert_allclose(a["image_tgt"].numpy(), b["image_tgt"].numpy(), atol=atol, rtol=0)
            np.testing.assert_allclose(a["images_src"].numpy(), b["images_src"].numpy(), atol=atol, rtol=0)
            np.testing.assert_allclose(a["K"].numpy(), b["K"].numpy(), rtol=1e-6)
    # stride: every 3rd frame (0, 3, 6), keys keep the frame numbers in the video
    assert VideoFrames(path, offsets=(1,), stride=3).keys == ["clip/000000", "clip/000003"]
    # split: 9 frames at +-1, val = the last round(1.8) -> 3 frames (target 7), gap 1, train 0..4 (targets 1..3)
    assert VideoFrames(path, offsets=(-1, 1), split="val").keys == ["clip/000007"]
    assert VideoFrames(path, offsets=(-1, 1), split="train").keys == [f"clip/{i:06d}" for i in (1, 2, 3)]


def test_video_opencv_cannot_open(tmp_path):
    (tmp_path / "phone.mp4").write_bytes(b"not a video" * 100)
    (tmp_path / "intrinsics.txt").write_text(K_TXT)
    with pytest.raises(ValueError, match=r"phone.mp4: OpenCV cannot open it as a video .*convert it to a folder of "
                                         r"frames") as e:
        VideoFrames(tmp_path / "phone.mp4")
    one_line_error(e)


def test_video_too_short_and_without_intrinsics(tmp_path, clip):
    path, _ = clip
    with pytest.raises(ValueError, match=r"clip.avi: 9 frames \(stride 1\) are too few for offsets \(-5, 5\)"):
        VideoFrames(path, offsets=(-5, 5))
    (tmp_path / "intrinsics.txt").unlink()
    with pytest.raises(FileNotFoundError, match="intrinsics.txt is missing: .*data.fov_deg"):
        VideoFrames(path)
    K90 = VideoFrames(path, fov_deg=90.0)[0]["K"].numpy()
    np.testing.assert_allclose(K90, [[16, 0, 15.5], [0, 16, 11.5], [0, 0, 1]], atol=1e-6)


# ------------------------------------------------------------------------------------------------
# the contact sheet
# ------------------------------------------------------------------------------------------------


def test_contact_sheet_keeps_evenly_spaced_frames_in_bounded_memory(tmp_path):
    # 100 frames, 6 rows, worked by hand: the kept frames thin to 0, 16, ..., 96 (7), and
    # round(linspace(0, 6, 6)) = 0, 1, 2, 4, 5, 6 of them are drawn
    sheet = ContactSheet(rows=6, width=16)
    for i in range(100):
        sheet.add(str(i), frame(i), np.full((24, 32), 1.0 + i))
        assert len(sheet._kept) <= 12
    assert sheet.names() == ["0", "16", "32", "64", "80", "96"]
    for n in (1, 5, 6, 7, 13, 50, 333):
        s = ContactSheet(rows=6, width=16)
        for i in range(n):
            s.add(str(i), frame(i), np.ones((24, 32)))
        picked = [int(x) for x in s.names()]
        assert len(picked) == min(6, n) and picked[0] == 0 and picked == sorted(picked)
        assert picked[-1] >= (n - 1) * (1 - 1 / 6) - 1  # reaches near the end
    path = sheet.save(tmp_path / "sheet.png")
    img = cv2.imread(str(path))
    assert img.shape == (6 * (12 + 2) + 2, 2 * (16 + 2) + 2, 3)  # 6 rows of (input | depth), 16x12 thumbnails
    with pytest.raises(ValueError, match="no frame was added"):
        ContactSheet().save(tmp_path / "none.png")


# ------------------------------------------------------------------------------------------------
# the TUM sample as a plain folder
# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tum_folder(tmp_path_factory):
    root = shared_data("tum_fr1_xyz")
    out = export_frames("tum", root, tmp_path_factory.mktemp("export") / "tum_frames", show_progress=False)
    return root, out


def test_export_writes_the_layout(tum_folder, tmp_path):
    root, out = tum_folder
    assert len(list(out.glob("*.png"))) == len(list((out / "depth").glob("*.png"))) == 37
    lines = [ln for ln in (out / "intrinsics.txt").read_text().splitlines() if not ln.startswith("#")]
    assert lines == ["525.0 0.0 319.5", "0.0 525.0 239.5", "0.0 0.0 1.0", "640 480"]  # TUM's, at 640x480
    with pytest.raises(ValueError, match="already holds frames"):
        export_frames("tum", root, out, show_progress=False)
    with pytest.raises(ValueError, match="--dataset nyu_labeled is not a video dataset"):
        export_frames("nyu_labeled", shared_data("nyu_demo"), tmp_path / "x", show_progress=False)


@pytest.mark.parametrize("split", [None, "val"])
def test_exported_tum_gives_the_tum_loaders_items(tum_folder, split):
    root, out = tum_folder
    kw = dict(size=(48, 64), offsets=(-2, 2), split=split)
    tum, video = TUMDataset(root, **kw), VideoFrames(out, **kw)
    assert len(video) == len(tum) == (33 if split is None else 3)
    first = 2 if split is None else 32  # the first target: frame 2, or the val part's (frames 30..36) + 2
    assert video.keys == [f"tum_frames/{first + i:06d}" for i in range(len(tum))]
    for i in range(0, len(tum), 4):  # the contents of every 4th item (the rest follow the same code path)
        a, b = video[i], tum[i]
        assert torch.equal(a["image_tgt"], b["image_tgt"]) and torch.equal(a["images_src"], b["images_src"])
        np.testing.assert_allclose(a["K"].numpy(), b["K"].numpy(), rtol=1e-6)
        # TUM stores depth in 0.2 mm, the folder in mm: within half a millimetre, the same holes
        assert torch.equal(a["depth_tgt"] == 0, b["depth_tgt"] == 0)
        assert float((a["depth_tgt"] - b["depth_tgt"]).abs().max()) <= 0.5e-3 + 1e-6


def test_build_dataset_passes_the_video_settings(tum_folder):
    """train.build_dataset hands data.stride, data.fov_deg and the split settings to the video loader."""
    import train
    from configs import load_config

    _, out = tum_folder
    cfg = load_config("configs/video.yaml", [f"data.root={out}", "data.stride=2", "data.fov_deg=60"])
    # 19 of the 37 frames; at +-2 val takes the last max(round(3.8), 5) = 5 (one item), the gap 2,
    # train the first 12 (targets 2..9 of the kept frames = frames 4..18)
    val, tr = train.build_dataset(cfg, out, "val"), train.build_dataset(cfg, out, "train")
    assert val.keys == ["tum_frames/000032"]
    assert tr.keys == [f"tum_frames/{2 * t:06d}" for t in range(2, 10)]
    assert val.stride == 2  # intrinsics.txt is there: fov_deg is ignored with a warning
    np.testing.assert_allclose(val[0]["K"].numpy()[0, 0], 525 * 128 / 640, rtol=1e-6)


def test_exported_tum_trains_like_the_tum_loader_and_predicts(tum_folder, tmp_path):
    """Issue 19's acceptance at tiny size: train.py end to end, the same settings through the TUM loader
    and through the exported folder, learns the same DepthNet and scores the same depth metrics (the
    folder's depth is rounded to millimetres); then eval.py predict's pictures."""
    import eval as evaluate
    import train

    root, out = tum_folder
    sets = ["data.height=48", "data.width=64", "data.batch_size=2", "device=cpu", "sfnet.base_channels=8",
            "sfnet.cspn_steps=4", "depth.encoder_width=16", "depth.decoder_channels=8", "pose.base_channels=8",
            "stage1.steps=2", "stage3.steps=2", "seeds.upsample=1.0", "data.val_fraction=0.2",
            "data.offsets=[-2,2]", "eval.offsets=[]",  # the same items through both (tum.yaml trains four apart)
            "depth.coords=true", "augment.flip=true", "augment.color=0.2"]  # tum.yaml's, which video.yaml leaves off
    runs, metrics = {}, {}
    for name, config, data in [("tum", "configs/tum.yaml", root), ("video", "configs/video.yaml", out)]:
        runs[name] = tmp_path / name / "run"
        args = [f"data.root={data}", f"data.cache_dir={tmp_path / name}", *sets]
        assert train.main(["--config", config, "--out", str(runs[name]), *[a for s in args for a in ("--set", s)]]) == 0
        metrics[name] = json.loads((runs[name] / "metrics.json").read_text())
    assert metrics["tum"]["images"] == metrics["video"]["images"] == 3
    assert "pose" in metrics["tum"] and "pose" not in metrics["video"]  # the folder has no poses
    weights = {k: torch.load(runs[k] / "stage3.pt", weights_only=True)["models"]["depth"] for k in runs}
    assert all(torch.equal(weights["tum"][p], weights["video"][p]) for p in weights["tum"])
    for key, value in metrics["tum"]["depth"].items():
        assert abs(metrics["video"]["depth"][key] - value) <= 1e-3 * max(1.0, abs(value)), (key, metrics)

    frames = tmp_path / "seven_frames"  # predict on a few frames (writing 640x480 PNGs is slow here)
    frames.mkdir()
    for i in range(7):
        (frames / f"{i:06d}.png").write_bytes((out / f"{i:06d}.png").read_bytes())
    pred = tmp_path / "pred"
    assert evaluate.main(["predict", "--checkpoint", str(runs["video"] / "stage3.pt"), "--input", str(frames),
                          "--out", str(pred), "--device", "cpu"]) == 0
    assert len(list(pred.glob("*_depth.png"))) == 7
    sheet = cv2.imread(str(pred / "contact_sheet.png"))
    assert sheet.shape == (6 * (192 + 2) + 2, 2 * (256 + 2) + 2, 3)  # 6 rows of 256x192 thumbnails (input | depth)
    # round(linspace(0, 6, 6)) = 0, 1, 2, 4, 5, 6
    assert "contact_sheet.png: input | depth of frames 000000, 000001, 000002, 000004, 000005, 000006\n" in (
        pred / "README.txt").read_text()
