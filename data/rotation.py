"""The pure-rotation filter (paper, Sec. 3.4): drop training pairs whose flow a homography explains.

Under a pure rotation R every correspondence obeys ``p_src ~ H p_tgt`` with ``H = K R K^-1``, so the
pair carries no depth information. For a pair and its dense flow (SF-Net's during training, ground
truth in tests) we fit a homography with RANSAC to pixel correspondences ``p -> p + flow(p)``
sampled on a regular grid, and call the pair a pure rotation when the fraction of outliers,

    outlier_ratio = mean_p [ ||H p - (p + flow(p))|| > tau ],

is below ``threshold`` (paper: 0.2, i.e. more than 80% of the pixels fit one homography).

The inlier threshold tau (pixels) is::

    tau = inlier_px + rel_tol * median_p ||flow(p)||,   inlier_px default max(H, W) / 128

* ``inlier_px`` is 1 px at 96x128 and 2 px at the paper's 192x256: it scales with the resolution
  because flow errors are measured in pixels of the flow's own resolution, and it must sit above
  the error of the flow being tested, or true rotations get outliers. With ground-truth flow any
  value from 0.03 px up gives the same decisions (with K, below); with noisy flow a larger tau
  helps (measured below). Without K a larger tau also calls more translating pairs rotations,
  since their parallax must exceed tau on 20% of the pixels to count.
* ``rel_tol`` widens tau for fast motion, where flow errors grow with the displacement. The
  parallax of a translation against its best-fitting plane Z0 is a sizeable fraction |Z0/Z - 1| of
  its flow (0.3 or more over an indoor scene's depth range), so a few percent does not absorb it.
* Pairs with almost no motion (median flow below tau) are fitted by the identity homography and
  come out as "pure rotation": they carry no depth information either (driving pipelines drop
  static frames for the same reason), so they are dropped too; :func:`rotation_stats` reports
  ``static`` so the two cases can be told apart.
* Fewer than ``min_samples`` valid pixels give no decision: the ratio is nan and the pair is kept.

**The parallax test** (``filter.method: parallax``, the default in training, beyond the paper). At
the training resolution of the CPU main job (96x128) a translation between adjacent frames moves
points by about a pixel against each other, SF-Net's flow errs by about half a pixel, and neither
the homography test nor one on SF-Net's flow separates pure rotations from translations there
(RESULTS.md). The parallax test looks at a sample's widest pair of frames (its two outermost
frames: twice the baseline of a target-source pair at offsets -1, +1), matches them with the
project's refined SIFT matches (:mod:`data.seeds`, about 0.15 px of error), fits the best rotation
to the matches (:func:`fit_rotation`) and calls the sample a pure rotation when the median
residual (:func:`parallax_px`) is under ``filter.parallax_px``. With ``filter.pairs: sources`` it tests
each target-source pair instead, and a sample is a rotation when every pair is: at offsets -2, +2 the
outermost frames are four apart (too few matches, or residuals above the threshold under 9 deg of
rotation) while each target-source pair is two apart, as the widest pair is at -1, +1.

A plane seen under a translation also maps by one homography, ``H = K (R + t n^T / d) K^-1``, so a
view filled by one wall or floor passes the paper's test although it does carry depth (on the
synthetic ``quick`` set 38% of the translating pairs do, even at tau = 0.03 px). When the intrinsics ``K`` are given, a pair
must also have a rotation-like homography to be dropped::

    rotation_dev = s_max / s_min - 1 < rotation_tol,   s the singular values of K^-1 H K,

which is 0 for a rotation and about |t| / d for the plane-induced homography (default tolerance
0.005: translations under half a percent of the scene distance count as none). Without ``K`` the
test is the paper's alone.

Measured on the synthetic ``quick`` set (96x128, 312 adjacent pairs, 104 of them pure rotations)
with ground-truth flow: the paper's test alone has recall 1 but precision 0.57 at tau = 0.03 px and
0.33 (every pair dropped) at the default 1 px, because adjacent frames there have parallax under a
pixel; with K, precision and recall are both 1.0 for tau from 0.03 to 1 px. With smooth noise added
to the flow (std 0.13 / 0.26 / 0.52 px) and the default tau: precision 1.0 / 0.99 / 1.0, recall
1.0 / 0.94 / 0.06; at tau = 2 px recall is 1.0 / 1.0 / 0.60. The decision is only as good as the
flow: at 0.5 px of error per pixel it misses most rotations of this set (raise ``inlier_px`` and
``rotation_tol``, e.g. 2 px and 0.01 gives precision 0.87, recall 0.94).
"""
from __future__ import annotations

import json
import logging
import math
import os
import tempfile
from pathlib import Path
from typing import Callable, Iterable

import cv2
import numpy as np
import torch

log = logging.getLogger(__name__)

__all__ = ["rotation_stats", "is_pure_rotation", "filter_pure_rotation", "evaluate_rotation", "fit_rotation",
           "parallax_px"]

REFERENCE_SIZE = 128  # inlier_px defaults to 1 px per REFERENCE_SIZE pixels of the longer side


def _np(x, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    if not isinstance(x, np.ndarray):
        raise TypeError(f"{name} must be a numpy array or torch tensor, got {type(x).__name__}")
    return x


def rotation_stats(
    flow,
    valid=None,
    *,
    inlier_px: float | None = None,
    rel_tol: float = 0.02,
    samples: int = 4096,
    max_iters: int = 2000,
    confidence: float = 0.999,
    min_samples: int = 16,
    K=None,
) -> dict:
    """Homography fit of a dense flow.

    Args:
        flow: (2, H, W) flow_tgt_src (channel 0 = x), numpy or torch.
        valid: optional (1, H, W) or (H, W) mask of pixels whose flow is defined (> 0.5).
        inlier_px: the constant part of tau in pixels (default max(H, W) / 128).
        rel_tol: the part of tau proportional to the median flow magnitude.
        samples: about this many pixels, on a regular grid, enter the fit.
        max_iters, confidence: RANSAC settings.
        min_samples: fewer valid samples give ratio nan (no decision).
        K: optional (3, 3) intrinsics of the flow's resolution; with it ``rotation_dev`` is
            computed.

    Returns:
        {"outlier_ratio", "tau", "median_flow", "static" (median flow below tau), "samples",
        "H" (3, 3) or None, "rotation_dev"}: ``rotation_dev`` = s_max / s_min - 1 of the singular
        values of K^-1 H K (0 for a rotation; |t| / d for a plane at distance d seen under a
        translation t), nan without K or H.
    """
    f = _np(flow, "flow")
    if f.ndim != 3 or f.shape[0] != 2:
        raise ValueError(f"flow must be (2, H, W), got shape {tuple(f.shape)}, dtype {f.dtype}")
    _, H, W = f.shape
    ok = np.isfinite(f).all(0)
    if valid is not None:
        v = _np(valid, "valid")
        if v.size != H * W:
            raise ValueError(f"valid must be (1, H, W) or (H, W) with H, W = {H}, {W}; got shape {tuple(v.shape)}")
        ok &= v.reshape(H, W) > 0.5
    stride = max(1, int(math.sqrt(max(ok.sum(), 1) / samples)))
    grid = np.zeros_like(ok)
    grid[stride // 2 :: stride, stride // 2 :: stride] = True
    ys, xs = np.nonzero(ok & grid)
    p = np.stack([xs, ys], 1).astype(np.float64)
    q = p + f[:, ys, xs].T.astype(np.float64)
    base = max(H, W) / REFERENCE_SIZE if inlier_px is None else float(inlier_px)
    out = {"outlier_ratio": float("nan"), "tau": base, "median_flow": float("nan"), "static": False,
           "samples": len(p), "H": None, "rotation_dev": float("nan")}
    if len(p) < max(min_samples, 4):
        return out
    med = float(np.median(np.linalg.norm(q - p, axis=1)))
    tau = base + rel_tol * med
    out.update(tau=tau, median_flow=med, static=med < tau)
    try:
        Hm, _ = cv2.findHomography(p, q, cv2.RANSAC, tau, maxIters=max_iters, confidence=confidence)
    except cv2.error as e:
        log.debug("findHomography failed: %s", e)
        Hm = None
    if Hm is None:  # no model: nothing is explained by a homography
        out["outlier_ratio"] = 1.0
        return out
    ph = np.concatenate([p, np.ones((len(p), 1))], 1) @ Hm.T
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.linalg.norm(ph[:, :2] / ph[:, 2:] - q, axis=1)
    out.update(outlier_ratio=float(np.mean(~(err <= tau))), H=Hm)
    if K is not None:
        k = np.asarray(_np(K, "K"), dtype=np.float64)
        if k.shape != (3, 3):
            raise ValueError(f"K must be (3, 3), got shape {k.shape}")
        sv = np.linalg.svd(np.linalg.inv(k) @ Hm @ k, compute_uv=False)
        out["rotation_dev"] = float(sv[0] / sv[2] - 1) if sv[2] > 0 else float("inf")
    return out


def is_pure_rotation(
    flow, threshold: float = 0.2, valid=None, K=None, rotation_tol: float = 0.005, **kwargs
) -> tuple[bool, float]:
    """Whether a pair is a pure rotation (or static), by the module docstring's test.

    outlier_ratio < threshold, and, when K is given, rotation_dev < rotation_tol.

    Args:
        flow: (2, H, W) flow_tgt_src, numpy or torch.
        threshold: largest outlier ratio of a pure rotation (paper: 0.2).
        valid: optional (1, H, W) mask of defined flow.
        K: optional (3, 3) intrinsics at the flow's resolution (enables the rotation check).
        rotation_tol: largest ``rotation_dev`` of a pure rotation.
        **kwargs: see :func:`rotation_stats` (``inlier_px``, ``rel_tol``, ``samples``, ...).

    Returns:
        (decision, outlier_ratio); (False, nan) when there are too few valid pixels to decide.
    """
    st = rotation_stats(flow, valid, K=K, **kwargs)
    r = st["outlier_ratio"]
    rot = r < threshold and (K is None or st["rotation_dev"] < rotation_tol)
    return bool(rot), r


def _bearings(p: np.ndarray, K_inv: np.ndarray) -> np.ndarray:
    b = np.concatenate([p, np.ones((len(p), 1))], 1) @ K_inv.T
    return b / np.linalg.norm(b, axis=1, keepdims=True)


def _rotation_residual(R: np.ndarray, p: np.ndarray, q: np.ndarray, K: np.ndarray) -> np.ndarray:
    h = np.concatenate([p, np.ones((len(p), 1))], 1) @ (K @ R @ np.linalg.inv(K)).T
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.linalg.norm(h[:, :2] / h[:, 2:] - q, axis=1)


def fit_rotation(p, q, K, keep: float = 0.7, iters: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """The rotation R that best maps the target points ``p`` onto the source points ``q`` (both
    (N, 2) pixels, ``q ~ K R K^-1 p``), and every point's residual ||q - pi(K R K^-1 p)|| in pixels.

    Kabsch on the unit bearing vectors K^-1 [p, 1], refitted ``iters`` times on the ``keep``
    fraction of the points with the smallest residuals, so a few wrong matches do not bend R.
    """
    p, q = np.asarray(p, np.float64), np.asarray(q, np.float64)
    K = np.asarray(K, np.float64)
    K_inv = np.linalg.inv(K)
    a, b = _bearings(p, K_inv), _bearings(q, K_inv)
    sel = np.ones(len(p), bool)
    for _ in range(max(1, iters)):
        U, _, Vt = np.linalg.svd(b[sel].T @ a[sel])
        R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
        res = _rotation_residual(R, p, q, K)
        sel = res <= np.quantile(res, keep)
    return R, res


def parallax_px(p, q, K, min_points: int = 8) -> float:
    """The parallax of a pair of frames: the median residual (pixels) of matched points ``p`` ->
    ``q`` (target -> source, (N, 2)) after the best rotation (:func:`fit_rotation`). A camera that
    only rotates maps every point by ``K R K^-1`` and leaves only the matching noise (about 0.2 px
    for the project's refined SIFT matches); a translation t leaves about f |t| / z of parallax.
    NaN with fewer than ``min_points`` matches."""
    if len(p) < min_points:
        return float("nan")
    return float(np.median(fit_rotation(p, q, K)[1]))


def filter_pure_rotation(
    pairs: Iterable,
    flow_fn: Callable,
    threshold: float = 0.2,
    out_path: str | os.PathLike | None = None,
    **kwargs,
) -> tuple[list, float, dict]:
    """Run the filter over a dataset and keep the pairs that are not pure rotations.

    Args:
        pairs: ``(key, inputs)`` items; ``key`` a pair key, or a list of B keys for a batch.
        flow_fn: ``flow_fn(inputs)`` -> flow (2, H, W), or (B, 2, H, W) for a batch, optionally as a
            ``(flow, valid)`` or ``(flow, valid, K)`` tuple (valid may be None; K (3, 3) or
            (B, 3, 3)); numpy or torch (e.g. SF-Net's flow under ``torch.no_grad``).
        threshold: see :func:`is_pure_rotation`.
        out_path: where to write the result as JSON (written to a temporary file and renamed):
            {"threshold", "options", "pairs", "dropped_fraction", "kept", "dropped", "ratios"}.
        **kwargs: see :func:`is_pure_rotation` and :func:`rotation_stats` (a ``K`` here serves
            every pair whose ``flow_fn`` gives none).

    Returns:
        (kept keys in input order, fraction dropped, {key: outlier ratio}).
    """
    from data.seeds import _progress

    kept, dropped, ratios = [], [], {}
    for key, inputs in _progress(pairs, desc="pure-rotation filter"):
        out = flow_fn(inputs)
        flow, valid, K = (tuple(out) + (None, None))[:3] if isinstance(out, tuple) else (out, None, None)
        K = kwargs.get("K") if K is None else K
        keys = key if isinstance(key, list) else [key]
        if not isinstance(key, list):
            flow = flow[None]
            valid = None if valid is None else valid[None]
        if len(flow) != len(keys):
            raise ValueError(f"flow_fn returned {len(flow)} flows for {len(keys)} keys")
        opts = {k: v for k, v in kwargs.items() if k != "K"}
        for b, k in enumerate(keys):
            Kb = None if K is None else (K[b] if np.ndim(K) == 3 else K)
            rot, r = is_pure_rotation(flow[b], threshold, None if valid is None else valid[b], K=Kb, **opts)
            ratios[k] = r
            (dropped if rot else kept).append(k)
    n = len(kept) + len(dropped)
    frac = len(dropped) / n if n else 0.0
    log.info("pure-rotation filter: dropped %d of %d pairs (%.1f%%), threshold %.2f", len(dropped), n, 100 * frac, threshold)
    if out_path is not None:
        path = Path(out_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        options = {k: v for k, v in kwargs.items() if k != "K"}
        options["K_given"] = "K" in kwargs or K is not None
        doc = {"threshold": threshold, "options": options, "pairs": n, "dropped_fraction": frac,
               "kept": [str(k) for k in kept], "dropped": [str(k) for k in dropped],
               "ratios": {str(k): (None if math.isnan(v) else v) for k, v in ratios.items()}}
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
        with os.fdopen(fd, "w") as fh:
            json.dump(doc, fh, indent=1)
        os.replace(tmp, path)
    return kept, frac, ratios


def evaluate_rotation(items: Iterable, threshold: float = 0.2, use_K: bool = True, **kwargs) -> dict:
    """Precision and recall of the pure-rotation decision against labels.

    Args:
        items: dicts with ``flow`` (2, H, W), ``kind`` ("pure_rotation" or other) and optionally
            ``valid`` and ``K`` (e.g. :func:`data.flow_gt.synthetic_flow_pairs`).
        threshold, **kwargs: see :func:`is_pure_rotation`.
        use_K: pass the items' K (the rotation check); False for the paper's test alone.

    Returns:
        {"pairs", "pure_rotation" (labelled), "dropped", "dropped_fraction", "precision", "recall",
        "tp", "fp", "fn"} (precision / recall are nan when undefined).
    """
    tp = fp = fn = n = 0
    for it in items:
        rot, _ = is_pure_rotation(it["flow"], threshold, it.get("valid"), K=it.get("K") if use_K else None, **kwargs)
        label = it["kind"] == "pure_rotation"
        tp += rot and label
        fp += rot and not label
        fn += label and not rot
        n += 1
    dropped = tp + fp
    return {"pairs": n, "pure_rotation": tp + fn, "dropped": dropped, "dropped_fraction": dropped / n if n else float("nan"),
            "precision": tp / dropped if dropped else float("nan"), "recall": tp / (tp + fn) if tp + fn else float("nan"),
            "tp": tp, "fp": fp, "fn": fn}


def main(argv: list[str] | None = None) -> int:
    """Print the filter's precision / recall on a synthetic set with ground-truth flow, as JSON:
    ``python -m data.rotation --synthetic DIR``."""
    import argparse

    from data.flow_gt import synthetic_flow_pairs

    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("--synthetic", required=True, help="a synthetic set (python -m data.synthetic ...)")
    ap.add_argument("--threshold", type=float, default=0.2)
    ap.add_argument("--offset", type=int, default=1)
    args = ap.parse_args(argv)
    items = list(synthetic_flow_pairs(args.synthetic, args.offset))
    out = {"with_K": evaluate_rotation(items, args.threshold),
           "paper_test_alone": evaluate_rotation(items, args.threshold, use_K=False)}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
