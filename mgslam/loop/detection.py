"""Loop candidates and their verification.

A keyframe's candidates are the older keyframes (more than ``r_recent`` keyframes back) whose
embedding has a cosine similarity above ``tau_sim``. A candidate is verified when the patch
centres of the new keyframe, aligned into it by pyramidal Lucas-Kanade from identity, move by
a median below ``tau_flow`` px and pycolmap's essential-matrix RANSAC on those correspondences
keeps at least ``min_inliers`` inliers. Pixel thresholds are given for 640 px wide images and
scale with the image width.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pycolmap

from mgslam.camera import Intrinsics
from mgslam.frontend.flow import LKFlow
from mgslam.geometry import sampson_error

REFERENCE_WIDTH = 640.0


def find_candidates(
    embeddings: np.ndarray, query: np.ndarray, r_recent: int, tau_sim: float, limit: int = 3
) -> list[tuple[int, float]]:
    """``(row, similarity)`` of the best rows of ``embeddings`` older than ``r_recent`` rows.

    ``embeddings`` (n, d) holds the keyframes before the query, oldest first; only rows
    ``0 .. n - r_recent - 1`` are searched, best first, above ``tau_sim``, at most ``limit``.
    """
    searchable = max(len(embeddings) - max(r_recent, 0), 0)
    if searchable == 0:
        return []
    sims = np.asarray(embeddings[:searchable], dtype=np.float64) @ np.asarray(query, np.float64)
    order = np.argsort(-sims, kind="stable")[:limit]
    return [(int(r), float(sims[r])) for r in order if sims[r] > tau_sim]


@dataclass
class Verification:
    """Outcome of checking one (new keyframe, candidate) pair."""

    accepted: bool
    stage: str  # the check that rejected it: "alignment", "flow" or "geometry" ("" if accepted)
    detail: str  # the measured value that failed, in words
    flow_px: float  # median flow of the confidently aligned patches (working resolution)
    inliers: int
    targets: np.ndarray  # (n, 2) new keyframe's patch centres aligned into the candidate
    confidences: np.ndarray  # (n,) LK confidence, zero for essential-matrix outliers
    essential: np.ndarray | None  # E with x_candidate^T E x_new = 0 (normalized coordinates)


class LoopVerifier:
    """Flow-magnitude and two-view-geometry checks of loop candidates (grey uint8 images)."""

    def __init__(
        self,
        intrinsics: Intrinsics,
        tau_flow: float = 40.0,
        min_inliers: int = 30,
        max_error: float = 2.0,
        min_confidence: float = 0.3,
        window: int = 21,
        max_levels: int = 5,
        seed: int = 0,
    ):
        self.intrinsics = intrinsics
        scale = intrinsics.width / REFERENCE_WIDTH
        self.tau_flow = tau_flow * scale
        self.max_error = max(max_error * scale, 0.5)
        self.min_inliers = min_inliers
        self.min_confidence = min_confidence
        # as many levels as keep the coarsest image at least 24 px on its short side
        short = min(intrinsics.width, intrinsics.height)
        levels = max(1, min(max_levels, int(math.floor(math.log2(max(short / 24.0, 1.0))))))
        self.lk = LKFlow(window=window, levels=levels)
        self.camera = pycolmap.Camera(
            model="PINHOLE",
            width=intrinsics.width,
            height=intrinsics.height,
            params=[intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy],
        )
        self.ransac = pycolmap.RANSACOptions()
        self.ransac.max_error = self.max_error
        self.ransac.random_seed = seed

    def align(
        self, src: np.ndarray, dst: np.ndarray, points: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """``points`` of ``src`` aligned into ``dst`` from identity: targets, confidences."""
        result = self.lk.track(src, dst, points, points)
        return result.targets, result.confidence

    def verify(self, new: np.ndarray, candidate: np.ndarray, centres: np.ndarray) -> Verification:
        """Check the new keyframe (patch ``centres``) against a candidate keyframe image."""
        centres = np.asarray(centres, dtype=np.float64).reshape(-1, 2)
        targets, conf = self.align(new, candidate, centres)
        good = conf > self.min_confidence
        flow = np.linalg.norm(targets - centres, axis=1)
        median = float(np.median(flow[good])) if good.any() else math.inf
        zero = np.zeros(len(centres))
        if good.sum() < self.min_inliers:
            detail = f"{int(good.sum())} aligned patches"
            return Verification(False, "alignment", detail, median, 0, targets, zero, None)
        if median >= self.tau_flow:
            detail = f"median flow {median:.1f} px"
            return Verification(False, "flow", detail, median, 0, targets, zero, None)
        est = pycolmap.estimate_essential_matrix(
            centres[good], targets[good], self.camera, self.camera, self.ransac
        )
        if est is None:
            detail = "no essential matrix"
            return Verification(False, "geometry", detail, median, 0, targets, zero, None)
        mask = np.zeros(len(centres), dtype=bool)
        mask[np.nonzero(good)[0][np.asarray(est["inlier_mask"], dtype=bool)]] = True
        inliers = int(mask.sum())
        confidences = np.where(mask, conf, 0.0)
        if inliers < self.min_inliers:
            detail = f"{inliers} inliers"
            return Verification(
                False, "geometry", detail, median, inliers, targets, confidences, None
            )
        essential = np.asarray(est["E"])
        return Verification(True, "", "", median, inliers, targets, confidences, essential)

    def reverse(
        self, candidate: np.ndarray, new: np.ndarray, centres: np.ndarray, essential: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The candidate's patch ``centres`` aligned into the new keyframe, outliers of E zeroed."""
        centres = np.asarray(centres, dtype=np.float64).reshape(-1, 2)
        targets, conf = self.align(candidate, new, centres)
        err = sampson_error(self.intrinsics.K, essential, targets, centres)
        conf = np.where((conf > self.min_confidence) & (err < self.max_error), conf, 0.0)
        return targets, conf
