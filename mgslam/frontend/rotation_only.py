"""Orientations while tracking waits for parallax: frame-to-frame homographies give the camera's
rotation, which needs none; its translation is unobservable then and stays zero.

A sequence whose camera never moves enough to initialize (a still or panning camera) is posed by
these rotations alone instead of not at all; where tracking initializes later, the frames before
its first keyframe are posed by them at that keyframe's position.
"""

from __future__ import annotations

import cv2
import numpy as np

from mgslam.frontend.lk import lk_align
from mgslam.geometry import nearest_rotation
from mgslam.trajectory import Trajectory

MIN_MATCHES = 30  # tracked corners (and homography inliers) a frame pair needs
RANSAC_PX = 2.0


def homography_rotation(H: np.ndarray, K: np.ndarray) -> np.ndarray:
    """The rotation nearest to ``K^-1 H K``, where ``H`` maps pixels of frame 0 to frame 1: the
    ``R_10`` that takes camera-0 coordinates to camera-1 coordinates."""
    m = np.linalg.inv(K) @ H @ K
    return nearest_rotation(m / np.cbrt(np.linalg.det(m)))


class RotationOnlyTracker:
    """Camera-to-world orientations of the frames it is given, the first at the identity."""

    def __init__(self, K: np.ndarray):
        self.K = np.asarray(K, dtype=np.float64)
        self.stamps: list[float] = []
        self.frames: list[int] = []
        self.rotations: list[np.ndarray] = []
        self.unmatched: list[int] = []  # frames posed by the previous rotation (too few matches)
        self._previous: np.ndarray | None = None

    def add(self, frame: int, timestamp: float, grey: np.ndarray) -> None:
        """Pose ``frame`` by its rotation from the previous frame given (once: again is a no-op)."""
        if self.frames and self.frames[-1] == frame:
            return
        rotation = np.eye(3) if not self.rotations else self.rotations[-1]
        if self._previous is not None:
            relative = self._relative(self._previous, grey)
            if relative is None:
                self.unmatched.append(frame)
            else:
                rotation = rotation @ relative.T
        self._previous = grey
        self.frames.append(frame)
        self.stamps.append(float(timestamp))
        self.rotations.append(rotation)

    def _relative(self, src: np.ndarray, dst: np.ndarray) -> np.ndarray | None:
        corners = cv2.goodFeaturesToTrack(src, 400, 0.01, 8)
        if corners is None or len(corners) < MIN_MATCHES:
            return None
        corners = corners.reshape(-1, 2)
        moved, ok, _ = lk_align(src, dst, corners, corners, (21, 21), 3)
        if ok.sum() < MIN_MATCHES:
            return None
        H, inliers = cv2.findHomography(corners[ok], moved[ok], cv2.RANSAC, RANSAC_PX)
        if H is None or inliers is None or int(inliers.sum()) < MIN_MATCHES:
            return None
        return homography_rotation(H, self.K)

    def anchored(self, frame: int, pose: np.ndarray) -> Trajectory:
        """The poses of the frames before ``frame`` (one given to ``add``) with ``frame`` at
        ``pose``: each turned by its rotation relative to it, all at its position."""
        anchor = self.frames.index(frame)
        relative = np.einsum("ji,njk->nik", self.rotations[anchor], np.stack(self.rotations))
        poses = np.tile(np.asarray(pose, dtype=np.float64), (anchor, 1, 1))
        poses[:, :3, :3] = np.einsum("ij,njk->nik", pose[:3, :3], relative[:anchor])
        return Trajectory(np.asarray(self.stamps[:anchor]), poses)

    def trajectory(self) -> Trajectory:
        """The poses: the rotations, every position at the origin."""
        poses = np.tile(np.eye(4), (len(self.rotations), 1, 1))
        if self.rotations:
            poses[:, :3, :3] = np.stack(self.rotations)
        return Trajectory(np.asarray(self.stamps), poses)
