"""Feature matching for flow seeds: detection, matching, the filters, and the sparse seed map.

:func:`match_points` detects and describes features (SIFT, SURF, ORB or AKAZE), matches target to
source with Lowe's ratio test and mutual nearest neighbours, and runs the checks of
:mod:`data.match_filters`; :func:`seeds_from_matches` rasterises the surviving matches into a sparse
flow map and :func:`match_seeds` does both for one pair. Conventions are those of :mod:`data.seeds`.
"""
from __future__ import annotations

import dataclasses
import logging

import cv2
import numpy as np
import torch

from data.match_filters import fundamental_inliers, neighbour_consistent, refine_lk
from data.seed_settings import REASON_FEW_KEYPOINTS, REASON_FEW_MATCHES, REASON_OK, SeedInfo, SeedSettings

log = logging.getLogger(__name__)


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


def image_size(image) -> tuple[int, int]:
    """(H, W) of an image laid out (3, H, W), (H, W, 3) or (H, W)."""
    shp = tuple(image.shape)
    if len(shp) == 3 and shp[0] == 3 and shp[-1] != 3:
        return shp[1], shp[2]
    return shp[0], shp[1]


def as_numpy(image):
    """A torch tensor as a numpy array on the CPU; anything else unchanged."""
    return image.detach().cpu().numpy() if isinstance(image, torch.Tensor) else image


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
        p_s = refine_lk(g_t0, g_s0, p_t, p_s, s.refine_win)
    if s.ransac and len(i_t) >= s.min_matches:
        inl = fundamental_inliers(p_t, p_s, s.ransac_px, s.ransac_confidence)
        p_t, p_s, score = p_t[inl], p_s[inl], score[inl]
    info.ransac = len(p_t)
    if s.consistency and len(p_t) >= 3:
        keep = neighbour_consistent(p_t, p_s - p_t, s.consistency_k, s.consistency_radius * max(size),
                                     s.consistency_px, s.consistency_rel)
        p_t, p_s, score = p_t[keep], p_s[keep], score[keep]
    info.consistent = len(p_t)
    if len(p_t) < s.min_matches:
        info.reason = REASON_FEW_MATCHES
        return info
    info.pts_tgt, info.pts_src, info.score = p_t, p_s, score
    return info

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
    size_in = image_size(image_tgt)
    flow, mask = seeds_from_matches(info.pts_tgt, info.pts_src, info.score, size_in, out_size)
    info.seeds = int(mask.sum())
    if info.reason != REASON_OK:
        log.debug("seeds: %s (%s)", info.reason, info.counts())
    if isinstance(image_tgt, torch.Tensor):
        flow, mask = torch.from_numpy(flow), torch.from_numpy(mask)
    return (flow, mask, info) if return_info else (flow, mask)
