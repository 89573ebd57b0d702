"""The seed pipeline's settings (:class:`SeedSettings`, the cache key) and per-pair report (:class:`SeedInfo`).

Also the failure reasons a :class:`SeedInfo` carries, the cache format version, and
:data:`PLAIN_SIFT`, the baseline the pipeline is measured against. The pipeline itself is
:mod:`data.feature_matching`; the front of the family is :mod:`data.seeds`.
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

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


# The baseline the pipeline is measured against: OpenCV's SIFT with its defaults and Lowe's ratio
# test alone.
PLAIN_SIFT = SeedSettings(mutual=False, ransac=False, refine=False, consistency=False, sift_contrast=0.04)
