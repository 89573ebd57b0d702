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
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import logging
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import cv2
import numpy as np
import torch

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

# Bumped whenever the cached content or its meaning changes, so old caches are never read.
CACHE_FORMAT = 1
DETECTORS = ("sift", "surf", "orb", "akaze", "auto")
REASON_OK = "ok"
REASON_FEW_KEYPOINTS = "too few keypoints"
REASON_FEW_MATCHES = "too few matches"


@dataclass(frozen=True)
class SeedSettings:
    """Everything that changes the seeds; the seed cache is keyed on all of it.

    Attributes:
        detector: "sift", "surf", "orb", "akaze", or "auto" (SURF when OpenCV has it, else SIFT).
        ratio: Lowe's ratio test, keep a match when d1 < ratio * d2.
        mutual: keep only mutual nearest neighbours (target->source best == source->target best).
        ransac: drop matches that are outliers of a fundamental-matrix RANSAC.
        ransac_px: RANSAC threshold (distance to the epipolar line) in pixels of the input images.
        ransac_confidence: RANSAC confidence.
        refine: refine each match's source position by Lucas-Kanade (a ``refine_win`` square
            window at the input resolution, starting from the match), which halves the median
            error of SIFT's positions on the synthetic set (0.29 -> 0.14 px at 96x128). A
            refinement that fails, moves by more than 2 px or does not track back to within 0.3 px
            of the target keypoint is discarded (the match keeps its SIFT position).
        refine_win: LK window side in pixels of the input images (odd).
        consistency: drop matches whose flow disagrees with the median flow of their neighbours
            (F-RANSAC cannot see a mismatch that slides along its epipolar line, e.g. one period
            of a repeated texture): with m the median flow of the ``consistency_k`` nearest matches
            within ``consistency_radius * max(H, W)``, a match is dropped when
            ||flow - m|| > consistency_px + consistency_rel * ||m||. Matches with fewer than two
            such neighbours are kept (nothing to compare with).
        consistency_k, consistency_radius, consistency_px, consistency_rel: see ``consistency``
            (``consistency_px`` in pixels of the input images).
        min_matches: fewer surviving matches than this give an empty seed map ("too few matches").
            The fundamental-matrix RANSAC needs at least 8.
        upsample: matching resolution relative to the input images (2.0 matches at twice the size;
            SIFT finds few keypoints at 96x128). Coordinates are mapped back exactly.
        max_features: cap on keypoints per image, the strongest kept (0 = the detector's
            default: all for SIFT/AKAZE/SURF, 5000 for ORB).
        sift_contrast: SIFT contrastThreshold. OpenCV's default 0.04 finds little on the weak
            textures of indoor walls and floors; 0.01 gives three times the seeds on the synthetic
            ``quick`` set at the same accuracy (the filters remove the weak ones that are wrong),
            and leaves 17 instead of 60 of its 312 pairs without seeds.
    """

    detector: str = "sift"
    ratio: float = 0.8
    mutual: bool = True
    ransac: bool = True
    ransac_px: float = 1.0
    ransac_confidence: float = 0.999
    refine: bool = True
    refine_win: int = 9
    consistency: bool = True
    consistency_k: int = 8
    consistency_radius: float = 0.3
    consistency_px: float = 1.5
    consistency_rel: float = 0.25
    min_matches: int = 8
    upsample: float = 1.0
    max_features: int = 0
    sift_contrast: float = 0.01

    def __post_init__(self):
        if self.detector not in DETECTORS:
            raise ValueError(f"detector must be one of {DETECTORS}, got {self.detector!r}")
        if self.detector == "surf" and not has_surf():
            raise ValueError("detector='surf' but this OpenCV build has no SURF (use 'auto' to fall back to SIFT)")
        if not 0 < self.ratio <= 1:
            raise ValueError(f"ratio must be in (0, 1], got {self.ratio}")
        if self.upsample <= 0:
            raise ValueError(f"upsample must be > 0, got {self.upsample}")
        if self.refine_win < 3 or self.refine_win % 2 == 0:
            raise ValueError(f"refine_win must be odd and >= 3, got {self.refine_win}")
        if self.ransac_px <= 0:
            raise ValueError(f"ransac_px must be > 0, got {self.ransac_px}")
        if self.min_matches < (8 if self.ransac else 1):
            raise ValueError(f"min_matches must be >= {8 if self.ransac else 1} (ransac={self.ransac}), "
                             f"got {self.min_matches}")

    @property
    def resolved_detector(self) -> str:
        """The detector actually used ("auto" resolved against this OpenCV build)."""
        if self.detector == "auto":
            return "surf" if has_surf() else "sift"
        return self.detector

    def digest(self) -> str:
        """A short hash of the settings, the resolved detector, OpenCV's version and the cache format."""
        d = dataclasses.asdict(self)
        d.update(resolved_detector=self.resolved_detector, opencv=cv2.__version__, format=CACHE_FORMAT)
        return hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


@dataclass
class SeedInfo:
    """What happened at each stage of matching one pair.

    Attributes:
        keypoints_tgt, keypoints_src: keypoints detected in each image.
        ratio: matches passing the ratio test.
        mutual: of those, mutual nearest neighbours (equals ``ratio`` when the check is off).
        ransac: of those, fundamental-matrix RANSAC inliers (equals ``mutual`` when off).
        consistent: of those, matches passing the neighbour-consistency check (equals ``ransac``
            when off).
        seeds: pixels set in the seed map (matches sharing a pixel count once).
        reason: "ok", "too few keypoints" or "too few matches".
        detector: the detector used.
        pts_tgt, pts_src: (N, 2) float64 matched positions (x, y) at the input resolution, after
            all filters; ``score`` (N,) their ratio d1 / d2 (lower is better).
    """

    keypoints_tgt: int = 0
    keypoints_src: int = 0
    ratio: int = 0
    mutual: int = 0
    ransac: int = 0
    consistent: int = 0
    seeds: int = 0
    reason: str = REASON_OK
    detector: str = ""
    pts_tgt: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)), repr=False)
    pts_src: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)), repr=False)
    score: np.ndarray = field(default_factory=lambda: np.zeros((0,)), repr=False)

    def counts(self) -> dict[str, Any]:
        """The stage counts and the reason, JSON-friendly."""
        keys = ("keypoints_tgt", "keypoints_src", "ratio", "mutual", "ransac", "consistent", "seeds", "reason", "detector")
        return {k: getattr(self, k) for k in keys}


@functools.lru_cache(maxsize=None)
def has_surf() -> bool:
    """True when this OpenCV build provides SURF (non-free contrib modules)."""
    try:
        cv2.xfeatures2d.SURF_create()
        return True
    except (AttributeError, cv2.error):
        return False


# ----------------------------------------------------------------------------------------------
# inputs


def to_gray_u8(image, name: str = "image") -> np.ndarray:
    """An RGB image as (H, W) uint8 grey.

    Args:
        image: numpy array or torch tensor, (3, H, W) float in [0, 1], (H, W, 3) uint8 (or float
            in [0, 1]), or already grey (H, W).
        name: the argument's name, for errors.
    """
    if isinstance(image, torch.Tensor):
        image = image.detach().cpu().numpy()
    if not isinstance(image, np.ndarray):
        raise TypeError(f"{name} must be a numpy array or torch tensor, got {type(image).__name__}")
    a = image
    if a.ndim == 3 and a.shape[0] == 3 and a.shape[-1] != 3:
        a = np.moveaxis(a, 0, -1)
    if not (a.ndim == 2 or (a.ndim == 3 and a.shape[-1] == 3)) or min(a.shape[:2]) < 1:
        raise ValueError(f"{name} must be (3, H, W), (H, W, 3) or (H, W); "
                         f"got shape {tuple(image.shape)}, dtype {image.dtype}")
    if a.dtype != np.uint8:
        if not np.issubdtype(a.dtype, np.floating):
            raise TypeError(f"{name} must be uint8 or float in [0, 1]; got dtype {image.dtype}, shape {tuple(image.shape)}")
        a = np.clip(np.nan_to_num(a) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    a = np.ascontiguousarray(a)
    return a if a.ndim == 2 else cv2.cvtColor(a, cv2.COLOR_RGB2GRAY)


def _resize_points(pts: np.ndarray, size_from: tuple[int, int], size_to: tuple[int, int]) -> np.ndarray:
    """Map (N, 2) pixel positions (x, y) between resolutions (H, W) by the half-pixel rule."""
    sy = size_to[0] / size_from[0]
    sx = size_to[1] / size_from[1]
    return (pts + 0.5) * np.array([sx, sy]) - 0.5


# ----------------------------------------------------------------------------------------------
# matching


def _detector(settings: SeedSettings):
    name = settings.resolved_detector
    n = settings.max_features
    if name == "sift":
        return cv2.SIFT_create(nfeatures=n, contrastThreshold=settings.sift_contrast), cv2.NORM_L2
    if name == "surf":
        return cv2.xfeatures2d.SURF_create(), cv2.NORM_L2
    if name == "orb":
        return cv2.ORB_create(nfeatures=n or 5000), cv2.NORM_HAMMING
    # OpenCV 5 moved AKAZE into the contrib module xfeatures2d; 4.x has it in the main module.
    create = getattr(cv2, "AKAZE_create", None) or cv2.xfeatures2d.AKAZE_create
    return create(), cv2.NORM_HAMMING


def _detect(det, gray: np.ndarray, n_max: int):
    kps, desc = det.detectAndCompute(gray, None)
    if desc is None or len(kps) == 0:
        return np.zeros((0, 2)), None
    if n_max and len(kps) > n_max:  # AKAZE and SURF have no cap of their own: keep the strongest
        keep = np.argsort([-k.response for k in kps])[:n_max]
        kps = [kps[i] for i in keep]
        desc = desc[keep]
    return np.array([k.pt for k in kps], dtype=np.float64), desc


def _knn(matcher, query: np.ndarray, train: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices (Nq, k) and distances (Nq, k) of the k nearest train descriptors; -1 / inf where absent."""
    idx = np.full((len(query), k), -1, dtype=np.int64)
    dist = np.full((len(query), k), np.inf)
    for i, ms in enumerate(matcher.knnMatch(query, train, k=k)):
        for j, m in enumerate(ms[:k]):
            idx[i, j] = m.trainIdx
            dist[i, j] = m.distance
    return idx, dist


def match_points(image_tgt, image_src, settings: SeedSettings | None = None) -> SeedInfo:
    """Filtered feature matches between two images, with the count at each stage.

    Args:
        image_tgt, image_src: RGB images of one size, see :func:`to_gray_u8`.
        settings: matching settings (defaults: :class:`SeedSettings`).

    Returns:
        A :class:`SeedInfo`; ``pts_tgt``, ``pts_src`` (N, 2) are at the input resolution and empty
        (with ``reason`` set) when fewer than ``settings.min_matches`` survive. Never raises for
        degenerate content (blank images, identical frames).
    """
    s = settings or SeedSettings()
    g_t = to_gray_u8(image_tgt, "image_tgt")
    g_s = to_gray_u8(image_src, "image_src")
    if g_t.shape != g_s.shape:
        raise ValueError(f"image_tgt and image_src must have one size, got {g_t.shape} and {g_s.shape}")
    size = g_t.shape
    g_t0, g_s0 = g_t, g_s
    info = SeedInfo(detector=s.resolved_detector)
    msize = size
    if s.upsample != 1.0:
        msize = (max(1, round(size[0] * s.upsample)), max(1, round(size[1] * s.upsample)))
        g_t = cv2.resize(g_t, msize[::-1], interpolation=cv2.INTER_CUBIC)
        g_s = cv2.resize(g_s, msize[::-1], interpolation=cv2.INTER_CUBIC)
    det, norm = _detector(s)
    kp_t, d_t = _detect(det, g_t, s.max_features)
    kp_s, d_s = _detect(det, g_s, s.max_features)
    info.keypoints_tgt, info.keypoints_src = len(kp_t), len(kp_s)
    if len(kp_t) < s.min_matches or len(kp_s) < max(2, s.min_matches):
        info.reason = REASON_FEW_KEYPOINTS
        return info

    matcher = cv2.BFMatcher(norm)
    fwd, fdist = _knn(matcher, d_t, d_s, 2)
    # A tie at the top (d1 == d2, e.g. two identical descriptors) fails d1 < ratio * d2: ambiguous.
    keep = (fwd[:, 0] >= 0) & (fdist[:, 0] < s.ratio * fdist[:, 1])
    info.ratio = int(keep.sum())
    if s.mutual:
        bwd, _ = _knn(matcher, d_s, d_t, 1)
        keep &= bwd[np.clip(fwd[:, 0], 0, None), 0] == np.arange(len(fwd))
    info.mutual = int(keep.sum())
    i_t = np.nonzero(keep)[0]
    p_t, p_s = kp_t[i_t], kp_s[fwd[i_t, 0]]
    if msize != size:  # from here on, positions are at the input resolution
        p_t, p_s = _resize_points(p_t, msize, size), _resize_points(p_s, msize, size)
    score = fdist[i_t, 0] / np.maximum(fdist[i_t, 1], 1e-12)
    if s.refine and len(p_t):
        p_s = _refine_lk(g_t0, g_s0, p_t, p_s, s.refine_win)
    if s.ransac and len(i_t) >= s.min_matches:
        inl = _fundamental_inliers(p_t, p_s, s.ransac_px, s.ransac_confidence)
        p_t, p_s, score = p_t[inl], p_s[inl], score[inl]
    info.ransac = len(p_t)
    if s.consistency and len(p_t) >= 3:
        keep = _neighbour_consistent(p_t, p_s - p_t, s.consistency_k, s.consistency_radius * max(size),
                                     s.consistency_px, s.consistency_rel)
        p_t, p_s, score = p_t[keep], p_s[keep], score[keep]
    info.consistent = len(p_t)
    if len(p_t) < s.min_matches:
        info.reason = REASON_FEW_MATCHES
        return info
    info.pts_tgt, info.pts_src, info.score = p_t, p_s, score
    return info


def _refine_lk(g_t: np.ndarray, g_s: np.ndarray, p_t: np.ndarray, p_s: np.ndarray, win: int,
               max_move: float = 2.0, max_back: float = 0.3) -> np.ndarray:
    """Source positions refined by single-level Lucas-Kanade from ``p_s``; unrefined where the
    forward-backward check fails (see ``SeedSettings.refine``)."""
    a = p_t.astype(np.float32).reshape(-1, 1, 2)
    b = p_s.astype(np.float32).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-3)
    lk = dict(winSize=(win, win), maxLevel=0, criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    try:
        fwd, st_f, _ = cv2.calcOpticalFlowPyrLK(g_t, g_s, a, b.copy(), **lk)
        back, st_b, _ = cv2.calcOpticalFlowPyrLK(g_s, g_t, fwd, a.copy(), **lk)
    except cv2.error as e:  # e.g. an image smaller than the window
        log.debug("LK refinement skipped: %s", e)
        return p_s
    fwd = fwd.reshape(-1, 2).astype(np.float64)
    ok = (st_f.ravel() == 1) & (st_b.ravel() == 1) & np.isfinite(fwd).all(1)
    ok &= (np.linalg.norm(back.reshape(-1, 2) - p_t, axis=1) < max_back) & (np.linalg.norm(fwd - p_s, axis=1) < max_move)
    return np.where(ok[:, None], fwd, p_s)


def _fundamental_inliers(p_t: np.ndarray, p_s: np.ndarray, px: float, confidence: float) -> np.ndarray:
    """Boolean inlier mask of a fundamental-matrix RANSAC.

    With (almost) no motion every skew-symmetric F fits exactly and the estimate is meaningless, so
    such matches are judged by a homography RANSAC instead (identity-like, well posed); the same
    happens when the F estimate fails.
    """
    a = p_t.astype(np.float32).reshape(-1, 1, 2)
    b = p_s.astype(np.float32).reshape(-1, 1, 2)
    if np.median(np.linalg.norm(p_s - p_t, axis=1)) >= px:
        try:
            F, inl = cv2.findFundamentalMat(a, b, cv2.FM_RANSAC, px, confidence)
        except cv2.error:
            F, inl = None, None
        if F is not None and inl is not None and F.shape == (3, 3):
            return inl.ravel().astype(bool)
    try:
        Hm, inl = cv2.findHomography(a, b, cv2.RANSAC, px, confidence=confidence)
    except cv2.error:
        Hm, inl = None, None
    if Hm is None or inl is None:
        return np.zeros(len(p_t), dtype=bool)
    return inl.ravel().astype(bool)


def _neighbour_consistent(p: np.ndarray, d: np.ndarray, k: int, radius: float, px: float, rel: float) -> np.ndarray:
    """Boolean mask: ||d_i - m_i|| <= px + rel ||m_i||, m_i the median d of i's k nearest
    neighbours within ``radius`` (True where fewer than two neighbours)."""
    P = torch.from_numpy(p)
    D = torch.from_numpy(d)
    k = min(k, len(p) - 1)
    keep = np.ones(len(p), dtype=bool)
    for a in range(0, len(p), 2048):  # chunked, so N x N distances never sit in memory at once
        dist = torch.cdist(P[a : a + 2048], P)
        dist[torch.arange(dist.shape[0]), torch.arange(a, a + dist.shape[0])] = float("inf")
        nd, ni = dist.topk(k, dim=1, largest=False)
        nb = D[ni].clone()  # (n, k, 2)
        nb[nd > radius] = float("nan")
        m = nb.nanmedian(dim=1).values
        enough = (nd <= radius).sum(1) >= 2
        dev = (D[a : a + 2048] - m).norm(dim=1)
        ok = ~enough | (dev <= px + rel * m.norm(dim=1))
        keep[a : a + 2048] = ok.numpy()
    return keep


def seeds_from_matches(
    pts_tgt: np.ndarray,
    pts_src: np.ndarray,
    score: np.ndarray,
    size_in: tuple[int, int],
    size_out: tuple[int, int] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Rasterise matches into a sparse flow map.

    Each match sets the pixel of the output map nearest to its target position to
    ``p_src - p_tgt`` (both mapped to the output resolution); where several fall in one pixel the
    lowest ``score`` wins.

    Args:
        pts_tgt, pts_src: (N, 2) positions (x, y) at resolution ``size_in`` (H, W).
        score: (N,) lower is better.
        size_out: (H, W) of the map (default ``size_in``).

    Returns:
        flow (2, H, W) float32 and mask (1, H, W) float32 (1 at seeds).
    """
    H, W = size_out or size_in
    flow = np.zeros((2, H, W), np.float32)
    mask = np.zeros((1, H, W), np.float32)
    if len(pts_tgt) == 0:
        return flow, mask
    if (H, W) != tuple(size_in):
        pts_tgt, pts_src = _resize_points(pts_tgt, size_in, (H, W)), _resize_points(pts_src, size_in, (H, W))
    xi = np.rint(pts_tgt[:, 0]).astype(np.int64)
    yi = np.rint(pts_tgt[:, 1]).astype(np.int64)
    inside = (xi >= 0) & (xi < W) & (yi >= 0) & (yi < H)
    order = np.argsort(-np.asarray(score)[inside], kind="stable")  # worst first, so the best writes last
    sel = np.nonzero(inside)[0][order]
    d = (pts_src - pts_tgt)[sel].astype(np.float32)
    flow[0, yi[sel], xi[sel]] = d[:, 0]
    flow[1, yi[sel], xi[sel]] = d[:, 1]
    mask[0, yi[sel], xi[sel]] = 1.0
    return flow, mask


def match_seeds(
    image_tgt,
    image_src,
    detector: str = "sift",
    *,
    settings: SeedSettings | None = None,
    out_size: tuple[int, int] | None = None,
    return_info: bool = False,
    **overrides,
):
    """Sparse flow seeds for one pair.

    Args:
        image_tgt, image_src: RGB images of one size, (3, H, W) float in [0, 1] or (H, W, 3) uint8,
            numpy or torch.
        detector: see :class:`SeedSettings` (ignored when ``settings`` is given).
        settings: full settings; ``overrides`` (any :class:`SeedSettings` field) replace its fields.
        out_size: (H_out, W_out) of the seed map when it differs from the images' (e.g. match at
            640x480, train at 192x256); coordinates and flow are rescaled.
        return_info: also return the :class:`SeedInfo` (stage counts, reason).

    Returns:
        flow (2, H, W) float32, ``flow_tgt_src = p_src - p_tgt`` at seed pixels, 0 elsewhere, and
        mask (1, H, W) float32; torch tensors when ``image_tgt`` is a tensor, else numpy. When too
        few matches survive both are all zero and ``info.reason`` says why. With ``return_info``:
        ``(flow, mask, info)``.
    """
    s = settings or SeedSettings(detector=detector)
    if overrides:
        s = dataclasses.replace(s, **overrides)
    info = match_points(image_tgt, image_src, s)
    size_in = _image_size(image_tgt)
    flow, mask = seeds_from_matches(info.pts_tgt, info.pts_src, info.score, size_in, out_size)
    info.seeds = int(mask.sum())
    if info.reason != REASON_OK:
        log.debug("seeds: %s (%s)", info.reason, info.counts())
    if isinstance(image_tgt, torch.Tensor):
        flow, mask = torch.from_numpy(flow), torch.from_numpy(mask)
    return (flow, mask, info) if return_info else (flow, mask)


def _image_size(image) -> tuple[int, int]:
    shp = tuple(image.shape)
    if len(shp) == 3 and shp[0] == 3 and shp[-1] != 3:
        return shp[1], shp[2]
    return shp[0], shp[1]


# ----------------------------------------------------------------------------------------------
# cache


def _progress(iterable, total=None, desc=""):
    try:
        from data.progress import progress
    except ImportError:
        return iterable
    return progress(iterable, total=total, desc=desc)


class SeedCache:
    """Seeds computed once per pair and setting, stored on disk as compact ``.npz`` files.

    Layout: ``root/<settings digest>/settings.json`` and one file per (pair key, input size,
    output size) under it. The digest covers every :class:`SeedSettings` field, the resolved
    detector, OpenCV's version and the cache format, and each file also records its settings and
    sizes and is checked on load, so a change of detector, resolution or any setting never returns
    stale seeds. Files are written to a temporary name and renamed (safe with DataLoader workers).

    The pair key must identify the images (e.g. "scene/000120-000130"); the cache does not look at
    their content.
    """

    def __init__(self, root: str | os.PathLike, settings: SeedSettings | None = None,
                 out_size: tuple[int, int] | None = None):
        self.settings = settings or SeedSettings()
        self.out_size = tuple(out_size) if out_size is not None else None
        self.dir = Path(root) / self.settings.digest()
        self.dir.mkdir(parents=True, exist_ok=True)
        meta = self.dir / "settings.json"
        if not meta.exists():
            _atomic_write_text(meta, json.dumps(self._meta(), indent=1, sort_keys=True))
        self.hits = 0
        self.misses = 0

    def _meta(self) -> dict:
        return {**dataclasses.asdict(self.settings), "resolved_detector": self.settings.resolved_detector,
                "opencv": cv2.__version__, "format": CACHE_FORMAT}

    def path(self, key, size_in: tuple[int, int]) -> Path:
        """The file of one pair at one input size."""
        size_out = self.out_size or tuple(size_in)
        ident = json.dumps([str(key), list(size_in), list(size_out)])
        return self.dir / f"{hashlib.sha1(ident.encode()).hexdigest()[:24]}.npz"

    def get(self, key, image_tgt, image_src) -> tuple[np.ndarray, np.ndarray, dict]:
        """Seeds of one pair: flow (2, H, W), mask (1, H, W) float32 numpy, and the stage counts."""
        size_in = _image_size(image_tgt)
        size_out = self.out_size or size_in
        p = self.path(key, size_in)
        if p.exists():
            try:
                with np.load(p, allow_pickle=False) as z:
                    meta = json.loads(str(z["meta"]))
                    if meta["key"] == str(key) and meta["size_in"] == list(size_in) and meta["size_out"] == list(size_out) \
                            and meta["settings"] == self._meta():
                        self.hits += 1
                        return self._dense(z["yx"], z["flow"], size_out) + (meta["counts"],)
                log.warning("seed cache: %s does not match its key or settings; recomputing", p)
            except (OSError, ValueError, KeyError) as e:
                log.warning("seed cache: unreadable %s (%s); recomputing", p, e)
        self.misses += 1
        flow, mask, info = match_seeds(
            np.asarray(_as_numpy(image_tgt)), np.asarray(_as_numpy(image_src)), settings=self.settings,
            out_size=self.out_size, return_info=True)
        yy, xx = np.nonzero(mask[0])
        meta = {"key": str(key), "size_in": list(size_in), "size_out": list(size_out), "settings": self._meta(),
                "counts": info.counts()}
        _atomic_save_npz(p, yx=np.stack([yy, xx], 1).astype(np.int32), flow=flow[:, yy, xx].T.copy(),
                         meta=np.array(json.dumps(meta)))
        return flow, mask, info.counts()

    @staticmethod
    def _dense(yx: np.ndarray, f: np.ndarray, size) -> tuple[np.ndarray, np.ndarray]:
        H, W = size
        flow = np.zeros((2, H, W), np.float32)
        mask = np.zeros((1, H, W), np.float32)
        flow[:, yx[:, 0], yx[:, 1]] = f.T
        mask[0, yx[:, 0], yx[:, 1]] = 1.0
        return flow, mask

    def get_batch(self, keys: Sequence, images_tgt, images_src) -> tuple[torch.Tensor, torch.Tensor]:
        """Seeds of a batch.

        Args:
            keys: B pair keys.
            images_tgt, images_src: (B, 3, H, W) float in [0, 1] (torch or numpy) or sequences of images.

        Returns:
            flow (B, 2, H, W) and mask (B, 1, H, W) float32 torch tensors on the images' device (CPU
            for numpy input), at ``out_size`` when set.
        """
        if len(keys) != len(images_tgt) or len(keys) != len(images_src):
            raise ValueError(f"keys, images_tgt, images_src must have one length, "
                             f"got {len(keys)}, {len(images_tgt)}, {len(images_src)}")
        out = [self.get(k, a, b)[:2] for k, a, b in zip(keys, images_tgt, images_src)]
        device = images_tgt.device if isinstance(images_tgt, torch.Tensor) else "cpu"
        flow = torch.from_numpy(np.stack([o[0] for o in out])).to(device)
        mask = torch.from_numpy(np.stack([o[1] for o in out])).to(device)
        return flow, mask

    def precompute(self, pairs: Iterable, total: int | None = None) -> dict:
        """Fill the cache from ``(key, image_tgt, image_src)`` triples, with a progress bar.

        Returns:
            {"pairs", "computed", "cached", "seconds", "pairs_per_s", "too_few"} (``too_few``: pairs
            whose seed map is empty).
        """
        t0 = time.perf_counter()
        h0, m0, n, few = self.hits, self.misses, 0, 0
        for key, a, b in _progress(pairs, total=total, desc="seeds"):
            few += self.get(key, a, b)[2]["reason"] != REASON_OK
            n += 1
        dt = time.perf_counter() - t0
        stats = {"pairs": n, "computed": self.misses - m0, "cached": self.hits - h0, "seconds": dt,
                 "pairs_per_s": n / dt if dt > 0 else float("inf"), "too_few": few}
        log.info("seeds: %d pairs (%d computed, %d cached) in %.1f s, %.1f pairs/s, %d with too few matches",
                 n, stats["computed"], stats["cached"], dt, stats["pairs_per_s"], few)
        return stats


def _as_numpy(image):
    return image.detach().cpu().numpy() if isinstance(image, torch.Tensor) else image


def _atomic_write_text(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def _atomic_save_npz(path: Path, **arrays) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp.npz")
    with os.fdopen(fd, "wb") as f:
        np.savez(f, **arrays)
    os.replace(tmp, path)


# ----------------------------------------------------------------------------------------------
# evaluation


def texture_regions(image, window: int = 7, threshold: float = 0.02) -> dict[str, np.ndarray]:
    """Textured / textureless pixels by the local standard deviation of the grey image.

    textured(p) = std of grey / 255 over the ``window`` x ``window`` box around p > ``threshold``
    (0.02, about 2.5 times the synthetic set's sensor noise of 2/255).

    Returns:
        {"textured": (H, W) bool, "textureless": its complement}.
    """
    g = to_gray_u8(image).astype(np.float64) / 255.0
    m = cv2.blur(g, (window, window))
    sd = np.sqrt(np.maximum(cv2.blur(g * g, (window, window)) - m * m, 0.0))
    tex = sd > threshold
    return {"textured": tex, "textureless": ~tex}



def evaluate_seeds(pairs: Iterable, settings: SeedSettings | None = None, total: int | None = None) -> dict:
    """Accuracy and density of seeds against ground-truth flow.

    Args:
        pairs: ``(image_tgt, image_src, flow_gt, valid_gt)`` or
            ``(image_tgt, image_src, flow_gt, valid_gt, regions)`` tuples; flow_gt (2, H, W) and
            valid_gt (1, H, W) at the seed resolution, ``regions`` a dict name -> (H, W) bool mask
            (e.g. {"textured": ..., "textureless": ...}). When flow_gt is smaller than the images
            the images are matched at their own size and the seeds made at flow_gt's (see
            ``out_size`` of :func:`match_seeds`); :func:`data.flow_gt.dataset_flow_pairs` makes
            such tuples from a dataset with depth and poses.
        settings: seed settings.

    Returns:
        {"pairs", "seconds", "pairs_per_s", "too_few", "all": stats, <region>: stats}, with stats
        {"seeds", "pixels", "density_per_1000px", "within_1px", "within_2px", "median_epe"} over seeds
        at pixels with valid ground truth (fractions are nan when there are no seeds).
    """
    s = settings or SeedSettings()
    acc: dict[str, list] = {}
    n, few, t0 = 0, 0, time.perf_counter()
    for item in _progress(pairs, total=total, desc="evaluate seeds"):
        img_t, img_s, flow_gt, valid_gt = (_as_numpy(x) for x in item[:4])
        regions = {"all": None, **(item[4] if len(item) > 4 else {})}
        size_gt = tuple(np.shape(flow_gt)[-2:])
        out_size = None if size_gt == _image_size(img_t) else size_gt
        flow, mask, info = match_seeds(img_t, img_s, settings=s, out_size=out_size, return_info=True)
        few += info.reason != REASON_OK
        n += 1
        valid = np.asarray(valid_gt).reshape(flow.shape[1:]) > 0.5
        err = np.linalg.norm(flow - np.asarray(flow_gt, np.float32).reshape(flow.shape), axis=0)
        seeded = (mask[0] > 0.5) & valid
        for name, region in regions.items():
            r = valid if region is None else valid & (_as_numpy(region).reshape(valid.shape) > 0.5)
            a = acc.setdefault(name, [0, []])
            a[0] += int(r.sum())
            a[1].append(err[seeded & r])
    dt = time.perf_counter() - t0
    out = {"pairs": n, "seconds": dt, "pairs_per_s": n / dt if dt > 0 else float("inf"), "too_few": few,
           "settings": dataclasses.asdict(s)}
    for name, (pixels, errs) in acc.items():
        e = np.concatenate(errs) if errs else np.zeros(0)
        out[name] = {
            "seeds": int(e.size),
            "pixels": pixels,
            "density_per_1000px": 1000.0 * e.size / max(pixels, 1),
            "within_1px": float((e < 1).mean()) if e.size else float("nan"),
            "within_2px": float((e < 2).mean()) if e.size else float("nan"),
            "median_epe": float(np.median(e)) if e.size else float("nan"),
        }
    return out


# The baseline the pipeline is measured against: OpenCV's SIFT with its defaults and Lowe's ratio
# test alone.
PLAIN_SIFT = SeedSettings(mutual=False, ransac=False, refine=False, consistency=False, sift_contrast=0.04)


def evaluate_synthetic(root, settings: SeedSettings | None = None, offset: int = 1) -> dict:
    """:func:`evaluate_seeds` on a synthetic set (``data.synthetic``), split into textured and
    textureless pixels (:func:`texture_regions`)."""
    from data.flow_gt import synthetic_flow_pairs

    pairs = ((it["image_tgt"], it["image_src"], it["flow"], it["valid"], texture_regions(it["image_tgt"]))
             for it in synthetic_flow_pairs(root, offset))
    return evaluate_seeds(pairs, settings)


def evaluate_tum(root, settings: SeedSettings | None = None, offset: int = 1, size=None,
                 out_size: tuple[int, int] | None = (192, 256), step: int = 1) -> dict:
    """:func:`evaluate_seeds` on a TUM RGB-D sequence (``data.tum``), the truth being the rigid flow
    of the ground-truth depth and pose (good to 1-2 px at 640x480: the mocap pose and the images
    disagree by 0.1-0.8 degrees between frames).

    Args:
        root: a TUM sequence folder.
        offset: source frame = target + offset.
        size: resolution the images are loaded (and matched) at; None for 480x640.
        out_size: resolution of the seeds and the truth; None for ``size``.
        step: use every ``step``-th pair.
    """
    from data.flow_gt import dataset_flow_pairs
    from data.tum import TUMDataset

    ds = TUMDataset(root, size=size, offsets=(offset,))
    return evaluate_seeds(dataset_flow_pairs(ds, out_size=out_size, step=step), settings,
                          total=len(range(0, len(ds), step)))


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
