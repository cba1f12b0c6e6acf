"""Two-view initialization: patches tracked frame to frame until they show enough parallax, then
the essential matrix between the first and last frame gives their relative pose and the
patches' depths (up to scale), unless a pure rotation explains the tracks nearly as well (a pan:
its essential matrix and depths would be noise)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mgslam.data.frame import Frame
from mgslam.frontend.flow import LKFlow
from mgslam.frontend.locator import solve_pnp
from mgslam.geometry import make_pose, nearest_rotation, sampson_error

MIN_POINTS = 30  # tracks, essential-matrix inliers and triangulated points a geometry needs
TRACKED = 0.2  # confidence below which a track is dropped
MAX_ERROR_PX = 2.0  # reprojection error of a triangulated point in the last frame
# A rotation alone must fit the tracks this many times worse than the two-view geometry (median
# residuals) to initialize. A pure turn fits about 2x worse (the two-view fit absorbs the noise
# along the epipolar lines): 1.7-3.9x on pans of the synthetic room; translation in a scene with
# depth far worse: the first pair that initializes, seeds 0-8, fr1/rpy 8.2-13.7x, the KITTI clips
# 74-156x, synthetic rooms 14-116x.
MIN_TRANSLATION_EVIDENCE = 5.0
ESTIMATORS = (cv2.USAC_MAGSAC, cv2.RANSAC)  # essential-matrix estimators (see two_view_geometry)


@dataclass
class TwoView:
    """The geometry of two frames: ``relative`` takes camera 0 to camera 1, ``points`` are the
    tracks triangulated in camera 0, ``inliers`` the mask of the well-triangulated ones."""

    relative: np.ndarray
    points: np.ndarray
    inliers: np.ndarray

    def scaled(self, scale: float) -> TwoView:
        """The same geometry with every length times ``scale``."""
        relative = self.relative.copy()
        relative[:3, 3] *= scale
        return TwoView(relative, self.points * scale, self.inliers)


def two_view_geometry(
    p0: np.ndarray,
    p1: np.ndarray,
    K: np.ndarray,
) -> TwoView | None:
    """Relative pose (unit translation) of the frames seeing pixels ``p0`` at ``p1``, and the
    points triangulated in the first; None where the essential matrix fits too few of them.

    Each of ``ESTIMATORS`` proposes an essential matrix; the pose whose epipolar lines fit all
    the tracks best (truncated squared Sampson distance) wins. Neither estimator alone is safe
    (20 samplings of each first pair, tests/test_two_view_init.py): on kitti_clip2 (forward
    driving, distant points) plain RANSAC put 5 of them 5-55 degrees off the true heading,
    MAGSAC++ at most 3.3; on the held-out synthetic line41 MAGSAC++ put 3 of them 88 degrees
    off, RANSAC 8 of them 6-12 degrees. The better fit of the two: at most 3.6 on either."""
    candidates = [c for method in ESTIMATORS if (c := _essential_pose(p0, p1, K, method))]
    if not candidates:
        return None
    _, inliers, R, t, mask = min(candidates, key=lambda c: c[0])
    if inliers < MIN_POINTS:
        return None
    t_10 = make_pose(R, t)  # camera 0 to camera 1
    P0 = K @ np.eye(3, 4)
    P1 = K @ t_10[:3]
    hom = cv2.triangulatePoints(P0, P1, p0.T, p1.T)
    pts = (hom[:3] / hom[3]).T
    depth0 = pts[:, 2]
    depth1 = (pts @ R.T + t)[:, 2]
    ok = (mask.reshape(-1) > 0) & (depth0 > 0) & (depth1 > 0)
    err = np.linalg.norm(
        cv2.projectPoints(pts, cv2.Rodrigues(R)[0], t, K, None)[0].reshape(-1, 2) - p1, axis=1
    )
    ok &= err < MAX_ERROR_PX
    if ok.sum() < MIN_POINTS:
        return None
    if rotation_residual(p0, p1, K) < MIN_TRANSLATION_EVIDENCE * np.median(err[ok]):
        return None  # a turn explains the tracks nearly as well: no parallax to triangulate
    return TwoView(t_10, pts, ok)


def _essential_pose(
    p0: np.ndarray, p1: np.ndarray, K: np.ndarray, method: int
) -> tuple[float, int, np.ndarray, np.ndarray, np.ndarray] | None:
    """``(cost, points in front, R, unit t, inlier mask)`` of the essential matrix that
    ``method`` estimates, decomposed by cheirality; the cost is MSAC's over all the tracks (the
    squared Sampson distance in px, each capped at 1). None where it finds none."""
    E, mask = cv2.findEssentialMat(p0, p1, K, method=method, prob=0.999, threshold=1.0)
    if E is None or E.shape != (3, 3):
        return None
    inliers, R, t, mask = cv2.recoverPose(E, p0, p1, K, mask=mask)
    cost = float(np.minimum(sampson_error(K, E, p0, p1) ** 2, 1.0).sum())
    return cost, int(inliers), R, t.reshape(3) / np.linalg.norm(t), mask


def rotation_residual(p0: np.ndarray, p1: np.ndarray, K: np.ndarray) -> float:
    """Median distance (px) of pixels ``p1`` from ``p0`` turned by the rotation that best maps
    the bearings of ``p0`` onto those of ``p1``: the motion that no turn of the camera explains."""
    k_inv = np.linalg.inv(K)
    b0 = np.c_[p0, np.ones(len(p0))] @ k_inv.T
    b1 = np.c_[p1, np.ones(len(p1))] @ k_inv.T
    b0 /= np.linalg.norm(b0, axis=1, keepdims=True)
    b1 /= np.linalg.norm(b1, axis=1, keepdims=True)
    fit = np.ones(len(p0), dtype=bool)
    for _ in range(3):  # Kabsch (the R maximizing sum b1 . R b0), then refit without outliers
        r = nearest_rotation(b1[fit].T @ b0[fit])
        turned = (b0 @ r.T) @ K.T
        residual = np.linalg.norm(turned[:, :2] / turned[:, 2:] - p1, axis=1)
        fit = residual <= max(3.0 * float(np.median(residual)), 1.0)
    return float(np.median(residual))


class Initializer:
    """The frames buffered for a two-view initialization and the tracks of their patches."""

    def __init__(self) -> None:
        self.flow = LKFlow(window=21, levels=3)  # frame-to-frame tracks
        self.frames: list[tuple[Frame, np.ndarray]] = []  # (frame, grey image), oldest first
        self.tracks: list[np.ndarray] = []  # per buffered frame: (n, 2) track positions
        self.confidence = np.zeros(0)  # per track: the lowest confidence along it

    @property
    def frame_indices(self) -> list[int]:
        return [frame.index for frame, _ in self.frames]

    def start(self, frame: Frame, grey: np.ndarray, points: np.ndarray) -> None:
        """Start the buffer at ``frame`` with tracks from ``points``."""
        self.frames = [(frame, grey)]
        self.tracks = [points]
        self.confidence = np.ones(len(points))

    def add(self, frame: Frame, grey: np.ndarray) -> np.ndarray:
        """Track into ``frame`` and buffer it; returns the mask of the tracks still held."""
        tracked = self.flow.track(self.frames[-1][1], grey, self.tracks[-1], self.tracks[-1])
        self.frames.append((frame, grey))
        self.tracks.append(tracked.targets)
        self.confidence = np.minimum(self.confidence, tracked.confidence)
        return self.confidence > TRACKED

    def parallax(self, good: np.ndarray) -> float:
        """Median motion (px) of tracks ``good`` from the first buffered frame to the last."""
        moved = np.linalg.norm(self.tracks[-1][good] - self.tracks[0][good], axis=1)
        return float(np.median(moved))

    def geometry(self, good: np.ndarray, K: np.ndarray) -> TwoView | None:
        """The two-view geometry of the first and last buffered frames from tracks ``good``."""
        return two_view_geometry(self.tracks[0][good], self.tracks[-1][good], K)

    def choose_patches(
        self, good: np.ndarray, view: TwoView, count: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """The ``count`` best-conditioned triangulated tracks: their rows in the tracks and in
        ``view.points``."""
        rows = np.nonzero(good)[0][view.inliers]
        order = np.argsort(-self.confidence[rows], kind="stable")[:count]
        return rows[order], np.nonzero(view.inliers)[0][order]

    def intermediate_poses(
        self,
        good: np.ndarray,
        view: TwoView,
        K: np.ndarray,
    ) -> list[tuple[int, np.ndarray | None]]:
        """Per buffered frame between the first and last: its index and its pose relative to the
        first frame by PnP on the triangulated points (None where PnP fails)."""
        rows = np.nonzero(good)[0][view.inliers]
        return [
            (frame.index, solve_pnp(view.points[view.inliers], track[rows], K, None)[0])
            for (frame, _), track in zip(self.frames[1:-1], self.tracks[1:-1], strict=True)
        ]

    def clear(self) -> None:
        self.frames, self.tracks = [], []
