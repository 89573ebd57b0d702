"""Flow ground truth for data that has depth but no flow (NYU), by the paper's protocol (Sec. 4.4).

Feature matches between the pair, EPnP inside RANSAC with the target's ground-truth depth for the
relative pose, then the rigid flow of the ground-truth depth under that pose:

    X_i = depth_tgt(p_i) K^-1 [p_i, 1]              (3-D points of the matched target pixels)
    T_src_tgt = EPnP-RANSAC({X_i}, {q_i}, K)        (q_i the matched source pixels)
    flow_tgt_src, valid = rigid_flow(depth_tgt, K, T_src_tgt)

The RANSAC pose is refined by Levenberg-Marquardt on its inliers (``refine=True``, an addition to
the paper's plain EPnP that removes most of EPnP's own error). Where a pose is known (TUM, the
synthetic set), :func:`pose_flow` gives the same flow from it directly.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

from data.feature_matching import image_size, match_points
from data.seed_settings import REASON_FEW_MATCHES, REASON_OK, SeedSettings

log = logging.getLogger(__name__)

__all__ = ["EPnPInfo", "epnp_pose", "epnp_flow", "pose_flow", "rigid_flow_np", "dataset_flow_pairs",
           "synthetic_flow_pairs", "evaluate_epnp"]


@dataclass
class EPnPInfo:
    """Outcome of one EPnP-RANSAC pose.

    Attributes:
        matches: feature matches after the seed filters (see :class:`data.seeds.SeedInfo`).
        with_depth: of those, matches whose target pixel has a usable depth.
        inliers: EPnP-RANSAC inliers.
        reason: "ok" or "too few matches".
        T_src_tgt: (4, 4) float64 pose (identity when it failed).
        match_counts: the stage counts of the matching.
    """

    matches: int = 0
    with_depth: int = 0
    inliers: int = 0
    reason: str = REASON_OK
    T_src_tgt: np.ndarray = field(default_factory=lambda: np.eye(4))
    match_counts: dict = field(default_factory=dict)


def _np(x, name: str, dtype=np.float64) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    if not isinstance(x, np.ndarray):
        raise TypeError(f"{name} must be a numpy array or torch tensor, got {type(x).__name__}")
    return np.asarray(x, dtype=dtype)


def _depth_hw(depth, name: str = "depth_tgt") -> np.ndarray:
    d = _np(depth, name)
    if d.ndim == 3 and d.shape[0] == 1:
        d = d[0]
    if d.ndim != 2:
        raise ValueError(f"{name} must be (H, W) or (1, H, W), got shape {tuple(d.shape)}")
    return d


def _K(K) -> np.ndarray:
    k = _np(K, "K")
    if k.shape != (3, 3):
        raise ValueError(f"K must be (3, 3), got shape {tuple(k.shape)}")
    return k


def _sample_depth(depth: np.ndarray, pts: np.ndarray, max_rel_spread: float = 0.05) -> np.ndarray:
    """Bilinear depth at (N, 2) subpixel positions; nan where a corner is invalid or the corners
    disagree by more than ``max_rel_spread`` (a depth edge, where interpolating would invent a point)."""
    H, W = depth.shape
    x0 = np.floor(pts[:, 0]).astype(np.int64)
    y0 = np.floor(pts[:, 1]).astype(np.int64)
    ok = (x0 >= 0) & (y0 >= 0) & (x0 + 1 < W) & (y0 + 1 < H)
    out = np.full(len(pts), np.nan)
    x0, y0, p = x0[ok], y0[ok], pts[ok]
    c = np.stack([depth[y0, x0], depth[y0, x0 + 1], depth[y0 + 1, x0], depth[y0 + 1, x0 + 1]], 1)
    fx, fy = p[:, 0] - x0, p[:, 1] - y0
    w = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], 1)
    good = (c > 0).all(1) & (c.max(1) - c.min(1) <= max_rel_spread * c.min(1))
    out[np.nonzero(ok)[0]] = np.where(good, (c * w).sum(1), np.nan)
    return out


def epnp_pose(
    image_tgt,
    image_src,
    depth_tgt,
    K,
    *,
    settings: SeedSettings | None = None,
    ransac_px: float = 1.0,
    iterations: int = 2000,
    min_inliers: int = 12,
    refine: bool = True,
) -> EPnPInfo:
    """Relative pose ``T_src_tgt`` from feature matches and the target's depth (EPnP in RANSAC).

    Args:
        image_tgt, image_src: RGB images, see :func:`data.seeds.to_gray_u8`.
        depth_tgt: (H, W) or (1, H, W) depth of the target in metres, 0 = invalid, at the images'
            resolution.
        K: (3, 3) intrinsics at that resolution.
        settings: matching settings (default: :class:`data.seeds.SeedSettings` with
            ``upsample = max(1, 256 / max(H, W))``, since small images give too few matches).
        ransac_px: EPnP-RANSAC reprojection threshold in pixels.
        iterations: RANSAC iterations.
        min_inliers: fewer inliers give reason "too few matches" and the identity pose.
        refine: refine the RANSAC pose by Levenberg-Marquardt on the inliers.
    """
    d = _depth_hw(depth_tgt)
    k = _K(K)
    if d.shape != tuple(image_size(image_tgt)):
        raise ValueError(f"depth_tgt must have the images' size {image_size(image_tgt)}, got {d.shape}")
    if settings is None:
        settings = SeedSettings(upsample=max(1.0, 256 / max(image_size(image_tgt))))
    m = match_points(image_tgt, image_src, settings)
    info = EPnPInfo(matches=len(m.pts_tgt), match_counts=m.counts())
    z = _sample_depth(d, m.pts_tgt) if len(m.pts_tgt) else np.zeros(0)
    ok = np.isfinite(z)
    info.with_depth = int(ok.sum())
    if info.with_depth < max(min_inliers, 4):
        info.reason = REASON_FEW_MATCHES
        return info
    p_t, p_s = m.pts_tgt[ok], m.pts_src[ok]
    X = np.concatenate([p_t, np.ones((len(p_t), 1))], 1) @ np.linalg.inv(k).T * z[ok, None]
    try:
        found, rvec, tvec, inl = cv2.solvePnPRansac(
            X, p_s, k, None, iterationsCount=iterations, reprojectionError=ransac_px, confidence=0.9999,
            flags=cv2.SOLVEPNP_EPNP)
    except cv2.error as e:
        log.debug("solvePnPRansac failed: %s", e)
        found, inl = False, None
    if not found or inl is None or len(inl) < min_inliers:
        info.reason = REASON_FEW_MATCHES
        info.inliers = 0 if inl is None else len(inl)
        return info
    inl = inl.ravel()
    if refine:
        rvec, tvec = cv2.solvePnPRefineLM(X[inl], p_s[inl], k, None, rvec, tvec)
    info.inliers = len(inl)
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.ravel()
    info.T_src_tgt = T
    return info


def rigid_flow_np(depth_tgt, K, T_src_tgt, backend: str = "torch") -> tuple[np.ndarray, np.ndarray]:
    """The ``rigid_flow`` op (float64) on numpy inputs; valid also requires depth > 0.

    Returns:
        flow (2, H, W) and valid (1, H, W), float32 numpy.
    """
    import kernels

    d = torch.from_numpy(_depth_hw(depth_tgt))[None, None]
    k = torch.from_numpy(_K(K))[None]
    T = torch.from_numpy(_np(T_src_tgt, "T_src_tgt"))[None]
    flow, valid = kernels.ops(backend).rigid_flow(d, k, T)
    valid = valid * (d > 0)
    return flow[0].float().numpy(), valid[0].float().numpy()


def pose_flow(depth_tgt, K, T_wc_tgt, T_wc_src, backend: str = "torch") -> tuple[np.ndarray, np.ndarray]:
    """Rigid flow from camera-to-world poses: ``T_src_tgt = T_wc_src^-1 T_wc_tgt``.

    Returns:
        flow_tgt_src (2, H, W) and valid (1, H, W), float32 numpy.
    """
    T = np.linalg.inv(_np(T_wc_src, "T_wc_src")) @ _np(T_wc_tgt, "T_wc_tgt")
    return rigid_flow_np(depth_tgt, K, T, backend)


def epnp_flow(image_tgt, image_src, depth_tgt, K, *, return_info: bool = False, backend: str = "torch", **kwargs):
    """Ground-truth-like flow of a pair: EPnP-RANSAC pose from matches, then rigid flow of the depth.

    Args:
        image_tgt, image_src: RGB images, (3, H, W) float in [0, 1] or (H, W, 3) uint8.
        depth_tgt: (H, W) or (1, H, W) target depth, 0 = invalid.
        K: (3, 3) intrinsics.
        return_info: also return the :class:`EPnPInfo`.
        backend: ``kernels.ops`` backend of ``rigid_flow`` ("torch" or "warp").
        **kwargs: passed to :func:`epnp_pose`.

    Returns:
        flow_tgt_src (2, H, W) float32 and valid (1, H, W) float32 (depth > 0 and in front of the
        source camera); all zero when the pose failed (``info.reason``). Torch tensors when
        ``image_tgt`` is one, else numpy. With ``return_info``: ``(flow, valid, info)``.
    """
    info = epnp_pose(image_tgt, image_src, depth_tgt, K, **kwargs)
    H, W = image_size(image_tgt)
    if info.reason == REASON_OK:
        flow, valid = rigid_flow_np(depth_tgt, K, info.T_src_tgt, backend)
    else:
        flow, valid = np.zeros((2, H, W), np.float32), np.zeros((1, H, W), np.float32)
    if isinstance(image_tgt, torch.Tensor):
        flow, valid = torch.from_numpy(flow), torch.from_numpy(valid)
    return (flow, valid, info) if return_info else (flow, valid)


def dataset_flow_pairs(dataset, out_size: tuple[int, int] | None = None, source: int = 0, step: int = 1):
    """``(image_tgt, image_src, flow_gt, valid_gt)`` from a dataset with depth and poses, for
    :func:`data.seeds.evaluate_seeds`.

    Args:
        dataset: a :class:`data.sequences.SequenceDataset` with ``has_poses`` and ``has_depth`` (items
            with ``image_tgt``, ``images_src``, ``depth_tgt``, ``K``, ``T_src_tgt``).
        out_size: (H, W) of the ground-truth flow; None for the images' size. Otherwise the depth is
            resized by nearest neighbour and K scaled (half-pixel rule), as the loaders do.
        source: which source frame of each item.
        step: use every ``step``-th item.

    Yields:
        image_tgt, image_src (3, H, W) float32 numpy; flow_gt (2, h, w) and valid_gt (1, h, w).
    """
    from data.sequences import resize_depth_nearest, scale_intrinsics

    for i in range(0, len(dataset), step):
        item = dataset[i]
        depth = item["depth_tgt"][0].numpy().astype(np.float64)
        K = item["K"].numpy().astype(np.float64)
        if out_size is not None and tuple(out_size) != depth.shape:
            K = scale_intrinsics(K, depth.shape, out_size)
            depth = resize_depth_nearest(depth, out_size)
        flow, valid = rigid_flow_np(depth, K, item["T_src_tgt"][source].numpy().astype(np.float64))
        yield item["image_tgt"].numpy(), item["images_src"][source].numpy(), flow, valid


def synthetic_flow_pairs(root, offset: int = 1, split: str | None = None):
    """Consecutive pairs of a synthetic set (:mod:`data.synthetic`) with their ground truth.

    Args:
        root: the set's folder (``data.synthetic.generate``'s ``out``).
        offset: source frame = target frame + offset.
        split: None (all sequences), "train" or "val".

    Yields:
        dicts with ``key`` ("<seq>/<i>-<j>"), ``image_tgt``, ``image_src`` (H, W, 3) uint8,
        ``depth_tgt`` (H, W) metres, ``K`` (3, 3), ``T_src_tgt`` (4, 4), ``flow`` (2, H, W) and
        ``valid`` (1, H, W) from ``data.synthetic.gt_flow`` (occlusion-tested), and ``kind``
        ("general" or "pure_rotation", ``data.synthetic.pair_kind``).
    """
    from pathlib import Path

    from data import synthetic

    root = Path(root)
    names = sorted(d.name for d in root.iterdir() if (d / "poses.txt").is_file())
    if split is not None:
        names = [n for n in names if n in synthetic.read_splits(root).get(split, [])]
    for name in names:
        seq = synthetic.load_sequence(root / name)
        T = seq["poses"]
        for i in range(len(T) - offset) if offset > 0 else range(-offset, len(T)):
            j = i + offset
            d_i = seq["load_depth"](i)
            flow, valid = synthetic.gt_flow(d_i, seq["load_depth"](j), seq["K"], T[i], T[j])
            yield {
                "key": f"{name}/{i:06d}-{j:06d}",
                "image_tgt": seq["load_rgb"](i),
                "image_src": seq["load_rgb"](j),
                "depth_tgt": d_i,
                "K": seq["K"],
                "T_src_tgt": np.linalg.inv(T[j]) @ T[i],
                "flow": flow,
                "valid": valid.astype(np.float32),
                "kind": synthetic.pair_kind(seq["segments"], i, j),
            }


def evaluate_epnp(items, **kwargs) -> dict:
    """Mean end-point error of :func:`epnp_flow` against true flow.

    Args:
        items: dicts with ``image_tgt``, ``image_src``, ``depth_tgt``, ``K``, ``flow``, ``valid``
            (e.g. :func:`synthetic_flow_pairs`).
        **kwargs: passed to :func:`epnp_pose`.

    Returns:
        {"pairs", "failed" (no pose), "mean_epe" (over pixels valid in both, pairs with a pose),
        "median_pair_epe", "max_pair_epe", "pixels"}.
    """
    errs, failed, n = [], 0, 0
    for it in items:
        n += 1
        flow, valid, info = epnp_flow(it["image_tgt"], it["image_src"], it["depth_tgt"], it["K"], return_info=True, **kwargs)
        if info.reason != REASON_OK:
            failed += 1
            continue
        m = (np.asarray(it["valid"])[0] > 0) & (valid[0] > 0)
        errs.append(np.hypot(*(flow - np.asarray(it["flow"])))[m])
    pair = [e.mean() for e in errs if e.size]
    e = np.concatenate(errs) if errs else np.zeros(0)
    nan = float("nan")
    return {"pairs": n, "failed": failed, "pixels": int(e.size), "mean_epe": float(e.mean()) if e.size else nan,
            "median_pair_epe": float(np.median(pair)) if pair else nan, "max_pair_epe": float(np.max(pair)) if pair else nan}


def main(argv: list[str] | None = None) -> int:
    """Print the EPnP flow's end-point error on a synthetic set, as JSON:
    ``python -m data.flow_gt --synthetic DIR``."""
    import argparse
    import json

    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("--synthetic", required=True, help="a synthetic set (python -m data.synthetic ...)")
    ap.add_argument("--offset", type=int, default=1)
    args = ap.parse_args(argv)
    print(json.dumps(evaluate_epnp(synthetic_flow_pairs(args.synthetic, args.offset)), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
