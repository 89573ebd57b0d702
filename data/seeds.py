"""Sparse flow seeds from feature matching, the input SF-Net propagates (paper, Sec. 3.2).

For a target/source pair: detect and describe features (SIFT by default; SURF, the paper's choice,
when the installed OpenCV has it; ORB and AKAZE as options), match target to source with Lowe's ratio
test, keep mutual nearest neighbours, refine each source position by Lucas-Kanade, drop gross
outliers with a fundamental-matrix RANSAC and then the matches whose flow disagrees with their
neighbours'. Each surviving match ``(p_tgt, p_src)`` writes ``p_src - p_tgt`` into the pixel of the
sparse map nearest to ``p_tgt`` (the best match wins when several fall in one pixel).

Measured against ground-truth flow (``python -m data.seeds --synthetic DIR --tum DIR``):

================================  ==================  ==================  ====================
set, resolution                   seeds within 1 px   within 2 px         seeds / 1000 px
================================  ==================  ==================  ====================
synthetic quick 96x128 (2x up)    0.93 (plain 0.58)   0.97 (plain 0.66)   6.4 (plain 3.3)
TUM fr1_xyz, +1 frame, 192x256    0.94 (plain 0.84)   1.00 (plain 0.92)   22.6 (plain 19.9)
TUM fr1_xyz, +1 frame, 480x640    0.52 (plain 0.44)   0.86 (plain 0.76)   3.6 (plain 3.2)
================================  ==================  ==================  ====================

"plain" is OpenCV's SIFT with Lowe's ratio test alone (:data:`PLAIN_SIFT`). TUM's truth is the
rigid flow of its depth and mocap pose, itself good to 1-2 px at 480x640 (the mocap pose and an
EPnP pose from the images differ by 0.1-0.8 degrees), which caps the 480x640 figures.

Conventions are those of :mod:`kernels`: pixel centres at integer coordinates, flow channel 0 = x,
``flow_tgt_src(p) = p_src - p_tgt``. Resolutions relate by the half-pixel rule of ``cv2.resize`` and
``F.interpolate(align_corners=False)``: ``x_b = (x_a + 0.5) * W_b / W_a - 0.5``.

Entry points: :func:`match_seeds` (one pair), :class:`SeedCache` (batched, cached on disk),
:func:`evaluate_seeds` (accuracy and density against ground-truth flow).

The parts, each re-exported here: :mod:`data.seed_settings` (settings, the per-pair report),
:mod:`data.feature_matching` (matching and the seed map), :mod:`data.match_filters` (the checks
after the ratio test), :mod:`data.seed_cache` (:class:`SeedCache`) and :mod:`data.seed_eval`
(evaluation). This module holds the command line.
"""
from __future__ import annotations

import dataclasses
import json
import logging

from data.feature_matching import image_size as _image_size  # noqa: F401 - the old private name
from data.feature_matching import match_points, match_seeds, seeds_from_matches, to_gray_u8
from data.seed_cache import SeedCache
from data.seed_eval import evaluate_seeds, evaluate_synthetic, evaluate_tum, texture_regions
from data.seed_settings import (  # noqa: F401 - re-exported
    CACHE_FORMAT,
    DETECTORS,
    PLAIN_SIFT,
    REASON_FEW_KEYPOINTS,
    REASON_FEW_MATCHES,
    REASON_OK,
    SeedInfo,
    SeedSettings,
    has_surf,
)

log = logging.getLogger(__name__)

__all__ = [
    "SeedSettings",
    "SeedInfo",
    "match_points",
    "match_seeds",
    "seeds_from_matches",
    "SeedCache",
    "evaluate_seeds",
    "has_surf",
    "to_gray_u8",
    "texture_regions",
    "evaluate_synthetic",
    "evaluate_tum",
    "PLAIN_SIFT",
]


# The old private helper, kept for callers of data.seeds._progress (data.rotation); the parts call
# data.progress.progress directly.
def _progress(iterable, total=None, desc=""):
    try:
        from data.progress import progress
    except ImportError:
        return iterable
    return progress(iterable, total=total, desc=desc)


def main(argv: list[str] | None = None) -> int:
    """Print the seed figures as JSON: ``python -m data.seeds [--synthetic DIR] [--tum DIR]``."""
    import argparse

    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("--synthetic", help="a synthetic set (python -m data.synthetic --preset ... --out DIR)")
    ap.add_argument("--upsample", type=float, default=2.0, help="matching upsampling on the synthetic set")
    ap.add_argument("--tum", help="a TUM RGB-D sequence, e.g. ../shared/data/tum_fr1_xyz")
    ap.add_argument("--offsets", type=int, nargs="+", default=[1, 10], help="TUM source offsets")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    keep = ("pairs", "too_few", "pairs_per_s", "all", "textured", "textureless")
    out: dict = {}
    for name, s in (("pipeline", SeedSettings()), ("plain_sift", PLAIN_SIFT)):
        if args.synthetic:
            r = evaluate_synthetic(args.synthetic, dataclasses.replace(s, upsample=args.upsample))
            out[f"synthetic/{name}"] = {k: r[k] for k in keep if k in r}
        for off in args.offsets if args.tum else ():
            for label, out_size in (("192x256", (192, 256)), ("480x640", None)):
                r = evaluate_tum(args.tum, s, off, out_size=out_size)
                out[f"tum/offset{off}/{label}/{name}"] = {k: r[k] for k in keep if k in r}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
