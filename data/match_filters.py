"""The checks a feature match must pass after the ratio test (see :class:`data.seed_settings.SeedSettings`).

:func:`refine_lk` refines a match's source position by Lucas-Kanade with a forward-backward check,
:func:`fundamental_inliers` keeps the inliers of a fundamental-matrix (or, without motion, a
homography) RANSAC, and :func:`neighbour_consistent` drops matches whose flow disagrees with their
neighbours'. :func:`data.feature_matching.match_points` applies them in this order.
"""
from __future__ import annotations

import logging

import cv2
import numpy as np
import torch

log = logging.getLogger(__name__)


def refine_lk(g_t: np.ndarray, g_s: np.ndarray, p_t: np.ndarray, p_s: np.ndarray, win: int,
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


def fundamental_inliers(p_t: np.ndarray, p_s: np.ndarray, px: float, confidence: float) -> np.ndarray:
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


def neighbour_consistent(p: np.ndarray, d: np.ndarray, k: int, radius: float, px: float, rel: float) -> np.ndarray:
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
