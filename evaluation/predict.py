"""Depth for a user's footage (``eval.py predict``): a folder of images or a video, through a stage-3
checkpoint's DepthNet, to 16-bit PNGs in millimetres, colour maps and a contact sheet."""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch

from cli import UserError
from training.checkpoint import load_stage3_checkpoint
from training.networks import build_depth_pose
from training.runtime import Runtime

log = logging.getLogger(__name__)


def _frames(source: Path):
    """(name, RGB uint8 HxWx3) for each image in a folder (sorted) or each frame of a video."""
    import cv2

    if source.is_dir():
        files = sorted(p for p in source.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".ppm", ".bmp"))
        if not files:
            raise UserError(f"--input {source} holds no .png/.jpg/.ppm/.bmp images")
        for p in files:
            img = cv2.imread(str(p), cv2.IMREAD_COLOR)
            if img is None:
                log.warning("skipping unreadable image %s", p)
                continue
            yield p.stem, cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        return
    if not source.is_file():
        raise UserError(f"--input {source} is neither a folder of images nor a video file")
    cap = cv2.VideoCapture(str(source))
    if not cap.isOpened():
        raise UserError(f"--input {source}: OpenCV cannot open it as a video; give a folder of images or a video file")
    i = 0
    while True:
        ok, img = cap.read()
        if not ok:
            break
        yield f"{i:06d}", cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        i += 1


@torch.no_grad()
def predict(checkpoint: Path, source: Path, out: Path, scale: float | None = None, device: str = "auto") -> int:
    """Write depth for every frame: 16-bit PNG in millimetres and a colour-mapped PNG, and
    ``contact_sheet.png``, input | depth of a few evenly spaced frames."""
    import cv2

    from configs import saved_config
    from data.progress import progress
    from data.visualize import ContactSheet, depth_to_rgb

    ckpt = load_stage3_checkpoint(checkpoint)
    cfg = saved_config(ckpt["config"])
    dev = Runtime(device, single=True).device
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"--out {out} cannot be made a folder ({e.strerror}); pick another --out") from None
    depthnet, _ = build_depth_pose(cfg)
    depthnet.load_state_dict(ckpt["models"]["depth"])
    depthnet = depthnet.to(dev).eval()
    count = 0
    sheet = ContactSheet()
    for name, rgb in progress(_frames(source), desc="predict"):
        h, w = rgb.shape[:2]
        small = cv2.resize(rgb, (cfg.data.width, cfg.data.height), interpolation=cv2.INTER_AREA)
        x = torch.from_numpy(small).permute(2, 0, 1).float().div(255).unsqueeze(0).to(dev)
        d = depthnet(x)["depth"][0]
        d = torch.nn.functional.interpolate(d, (h, w), mode="bilinear", align_corners=False)[0, 0].cpu().numpy()
        d = d * (scale if scale else 1.0)
        mm = np.clip(np.round(d * 1000), 0, 65535).astype(np.uint16)
        cv2.imwrite(str(out / f"{name}_depth.png"), mm)
        cv2.imwrite(str(out / f"{name}_depth_color.png"), cv2.cvtColor(depth_to_rgb(d), cv2.COLOR_RGB2BGR))
        sheet.add(name, rgb, d)
        count += 1
    unit = {"mean": "the image's mean depth", "mean_disp": "the inverse of the image's mean inverse depth"}
    note = (f"depth in millimetres scaled by the user's factor {scale}" if scale else
            "depth up to an unknown scale (monocular model, scale-normalised): values are relative, "
            f"1000 = {unit[cfg.depth.normalize]}" if cfg.depth.normalize in unit else
            "depth in millimetres as the model predicts it (no normalisation; monocular: the scale is the training's)")
    if not count:
        raise UserError(f"--input {source}: no frame could be read (the warnings above say why)")
    sheet.save(out / "contact_sheet.png")
    sheet_note = f"contact_sheet.png: input | depth of frames {', '.join(sheet.names())}\n"
    (out / "README.txt").write_text(f"{count} frames from {source}\n{note}\n{sheet_note}")
    print(f"wrote {count} depth maps and contact_sheet.png to {out}: {note}")
    return 0

