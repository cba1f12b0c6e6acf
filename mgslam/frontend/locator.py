"""Where a new frame is: the motion model's guess, refined by PnP on patches aligned into it.

Per frame, the live patches are aligned coarsely from the previous frame, starting where the
predicted pose reprojects them, and PnP RANSAC refines that pose. Where it fails, two fallbacks
locate the frame from scratch: the previous frame's tracked patches aligned from an ORB
homography (a turn beyond the motion model), then the patches of the sharpest older keyframes
(motion blur). A frame none of them locates is lost.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import cv2
import gtsam
import numpy as np

from mgslam.backend.solvers import GraphBackend
from mgslam.frontend.flow import LKFlow
from mgslam.frontend.flow_types import FlowResult
from mgslam.frontend.homography import homography_guess
from mgslam.frontend.patch_graph import PatchGraph, PatchPositions
from mgslam.frontend.projection import PatchProjector
from mgslam.geometry import invert_pose

RELOCATE_POOL = 8  # recent keyframes a lost frame may be aligned to ...
RELOCATE_CANDIDATES = 3  # ... the sharpest of them
MAX_STEP = 0.5  # scene depths a camera may move in one frame (for each lost frame before it)
ALIGNED = 0.3  # confidence of an alignment PnP may use


def predict_pose(previous: np.ndarray, before: np.ndarray | None, damping: float) -> np.ndarray:
    """The damped linear motion model: the step from pose ``before`` to pose ``previous``,
    scaled by ``damping`` in the tangent space, applied once more (no step without ``before``)."""
    if before is None:
        return previous
    delta = gtsam.Pose3(invert_pose(before) @ previous)
    step = gtsam.Pose3.Expmap(damping * gtsam.Pose3.Logmap(delta))
    return previous @ step.matrix()


def solve_pnp(
    points: np.ndarray, pixels: np.ndarray, K: np.ndarray, guess: np.ndarray | None
) -> tuple[np.ndarray | None, int]:
    """Camera-to-world pose of a frame observing world ``points`` at ``pixels``, and the
    number of RANSAC inliers; ``guess`` (camera-to-world) seeds the iterative solver."""
    if len(points) < 6:
        return None, 0
    if guess is not None:
        t_cw = invert_pose(guess)
        rvec = cv2.Rodrigues(t_cw[:3, :3])[0]
        tvec = t_cw[:3, 3].reshape(3, 1).copy()
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            points,
            pixels,
            K,
            None,
            rvec,
            tvec,
            useExtrinsicGuess=True,
            iterationsCount=50,
            reprojectionError=3.0,
            flags=cv2.SOLVEPNP_ITERATIVE,
        )
    else:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            points, pixels, K, None, iterationsCount=100, reprojectionError=3.0
        )
    if not ok or inl is None or len(inl) < 6:
        return None, 0
    t_cw = np.eye(4)
    t_cw[:3, :3] = cv2.Rodrigues(rvec)[0]
    t_cw[:3, 3] = tvec.reshape(3)
    return invert_pose(t_cw), len(inl)


@dataclass
class Location:
    """A located frame: its pose, and the live patches aligned into it with their tracks (zero
    confidence where no track can start the frame's edges)."""

    pose: np.ndarray
    patches: np.ndarray
    tracks: FlowResult
    relocated: bool  # located by a fallback, not from the motion model's guess


@dataclass
class MotionState:
    """What the locator's plausibility test knows of the camera's recent motion."""

    previous: np.ndarray  # pose of the previous keyframe
    scene_inverse_depth: float  # the segment's median inverse depth
    lost_run: int  # frames lost since the previous keyframe


@dataclass
class Locator:
    """Locates new frames against the patches of the current segment.

    ``images`` (grey, by frame) and ``timings`` are the tracker's, read and added to in place.
    """

    graph: PatchGraph
    backend: GraphBackend
    projector: PatchProjector
    images: Mapping[int, np.ndarray]
    timings: dict[str, float]
    K: np.ndarray
    coarse_patches: int  # patches aligned from the previous frame
    min_inliers: int  # PnP inliers that locate a frame
    # frame-to-frame alignment that locates a new frame: PnP RANSAC rejects its outliers, so
    # it skips the forward-backward check (half the cost)
    align_flow: LKFlow = field(
        default_factory=lambda: LKFlow(window=21, levels=3, backward=False), init=False
    )
    relocate_flow: LKFlow = field(  # from no guess: large motions
        default_factory=lambda: LKFlow(window=21, levels=5), init=False
    )
    _sharpness_of: dict[int, float] = field(default_factory=dict, init=False)  # by frame

    def locate(
        self,
        grey: np.ndarray,
        frames: list[int],
        hosts: list[int],
        predicted: np.ndarray,
        newest: PatchPositions,
        motion: MotionState,
    ) -> Location | None:
        """Locate grey image ``grey`` after the segment's keyframes ``frames`` from the patches
        of ``hosts``, starting at the ``predicted`` pose; ``newest`` holds the patches' measured
        positions in the previous frame. None: the frame is lost."""
        t0 = time.perf_counter()
        prev = frames[-1]
        live = self._coarse_subset(hosts, prev, newest)
        depth = self.backend.depths(live)
        # positions of the tracked patches in the previous frame: measured flow where known
        pos_prev = self.projector.reproject(live, depth, motion.previous)[0]
        measured, positions = newest.find(live)
        pos_prev[measured] = positions[measured]
        guess, front = self.projector.reproject(live, depth, predicted)
        coarse = self.align_flow.track(self.images[prev], grey, pos_prev, guess)
        self.timings["flow"] += time.perf_counter() - t0
        # PnP on the coarse tracks refines the predicted pose
        t1 = time.perf_counter()
        # patches of the previous frame have no measured depth yet: they cannot locate the camera
        good = (coarse.confidence > ALIGNED) & front & (self.graph.host[live] != prev)
        points = self.projector.world_points(live[good], depth[good])
        pose, inliers = solve_pnp(points, coarse.targets[good], self.K, predicted)
        relocated = False
        if not self._located(pose, inliers, motion):
            pose, inliers, live, coarse = self._retrack(grey, hosts, prev, newest)
            relocated = self._located(pose, inliers, motion)
        if not self._located(pose, inliers, motion):
            pose, inliers = self._relocate(grey, frames, predicted)
            coarse = FlowResult(coarse.targets, np.zeros(len(live)))  # no track to start from
            relocated = self._located(pose, inliers, motion)
        self.timings["pose"] += time.perf_counter() - t1
        if not self._located(pose, inliers, motion):
            return None
        return Location(pose, live, coarse, relocated)

    def forget(self, frame: int) -> None:
        """Frame ``frame``'s image is gone: drop what was measured on it."""
        self._sharpness_of.pop(frame, None)

    def _located(self, pose: np.ndarray | None, inliers: int, motion: MotionState) -> bool:
        """Whether PnP located the frame: enough inliers, and a camera that moved less than
        ``MAX_STEP`` scene depths a frame since the previous keyframe (PnP on the barely
        measured depths of a rotation returned a camera 8000 scene units away on fr1/rpy)."""
        if pose is None or inliers < self.min_inliers or not np.isfinite(pose).all():
            return False
        step = float(np.linalg.norm(pose[:3, 3] - motion.previous[:3, 3]))
        return step * motion.scene_inverse_depth <= MAX_STEP * (1 + motion.lost_run)

    def _coarse_subset(self, hosts: list[int], prev: int, newest: PatchPositions) -> np.ndarray:
        """Patches aligned from the previous frame to locate the new one: all of the previous
        frame's (their flow starts the new edges) and an even share of the others."""
        budget = self.coarse_patches
        own = self.graph.patches_of(prev)
        others = np.concatenate([self.graph.patches_of(h) for h in hosts if h != prev] or [[]])
        others = others.astype(np.int64)
        tracked = others[newest.find(others)[0]]
        pool = tracked if len(tracked) >= budget - len(own) else others
        room = max(budget - len(own), 0)
        if len(pool) > room:
            pool = pool[np.linspace(0, len(pool) - 1, room).astype(np.int64)]
        return np.concatenate([pool, own]).astype(np.int64)

    def _retrack(
        self, grey: np.ndarray, hosts: list[int], prev: int, newest: PatchPositions
    ) -> tuple[np.ndarray | None, int, np.ndarray, FlowResult]:
        """Locate a frame after a turn beyond the motion model: every live patch with a measured
        position in the previous frame, aligned from where an ORB homography between the two
        frames puts it, then PnP RANSAC without a guess. Also the patches and their tracks."""
        ids = np.concatenate([self.graph.patches_of(h) for h in hosts if h != prev] or [[]])
        ids = ids[newest.find(ids.astype(np.int64))[0]].astype(np.int64)
        positions = newest.find(ids)[1]
        start = homography_guess(self.images[prev], grey, positions)
        aligned = self.relocate_flow.track(self.images[prev], grey, positions, start)
        good = aligned.confidence > ALIGNED
        points = self.projector.world_points(ids[good], self.backend.depths(ids[good]))
        pose, inliers = solve_pnp(points, aligned.targets[good], self.K, None)
        return pose, inliers, ids, aligned

    def _relocate(
        self, grey: np.ndarray, frames: list[int], predicted: np.ndarray
    ) -> tuple[np.ndarray | None, int]:
        """Locate a frame the motion model lost against older keyframes of the segment: the
        sharpest of the last ``RELOCATE_POOL`` (motion blur, the usual cause of a loss, spoils
        the keyframes just before it). Each keyframe's patches are aligned into the frame twice,
        from their reprojection at the ``predicted`` pose and from where an ORB homography puts
        them, then PnP RANSAC without a guess; the pose with most inliers. The newest keyframe is
        left out: its patches have no measured depth yet."""
        best: tuple[np.ndarray | None, int] = (None, 0)
        older = [f for f in reversed(frames[:-1]) if f in self.images][:RELOCATE_POOL]
        older.sort(key=self._sharpness, reverse=True)
        for keyframe in older[:RELOCATE_CANDIDATES]:
            ids = self.graph.patches_of(keyframe)
            centres = self.graph.centre[ids]
            depth = self.backend.depths(ids)
            reprojected, front = self.projector.reproject(ids, depth, predicted)
            starts = [np.where(front[:, None], reprojected, centres)]
            starts.append(homography_guess(self.images[keyframe], grey, centres))
            for start in starts:
                aligned = self.relocate_flow.track(self.images[keyframe], grey, centres, start)
                good = aligned.confidence > ALIGNED
                if good.sum() < self.min_inliers:
                    continue
                points = self.projector.world_points(ids[good], depth[good])
                pose, inliers = solve_pnp(points, aligned.targets[good], self.K, None)
                if pose is not None and inliers > best[1]:
                    best = (pose, inliers)
        return best

    def _sharpness(self, frame: int) -> float:
        """Variance of the Laplacian of the frame's image at half resolution (cached)."""
        if frame not in self._sharpness_of:
            small = cv2.pyrDown(self.images[frame])
            self._sharpness_of[frame] = float(cv2.Laplacian(small, cv2.CV_32F).var())
        return self._sharpness_of[frame]
