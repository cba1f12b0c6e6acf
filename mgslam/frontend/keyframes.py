"""DPVO's keyframe policy (a frame is dropped where its neighbours saw the scene move too little
for it to add parallax), and the keyframes the tracker hands on."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mgslam.backend.solvers import GraphBackend
from mgslam.frontend.patch_graph import PatchGraph
from mgslam.frontend.projection import PatchProjector


@dataclass
class Keyframe:
    """A frame that passed the keyframe test, handed to the loop closer and the mapper.

    Its pose and patch depths keep changing in the backend; ask the tracker for current values.
    """

    frame: int
    timestamp: float
    image: np.ndarray  # RGB uint8
    patches: np.ndarray  # ids of the patches it hosts
    path: str | None


@dataclass
class KeyframePolicy:
    """Chooses the frames of the graph that are no keyframes, by the patches' pixel motion."""

    graph: PatchGraph
    backend: GraphBackend
    projector: PatchProjector
    threshold: float  # mean pixel motion below which a frame is dropped
    rotation_weight: float

    def redundant(self, frames: list[int], kept: int | None) -> tuple[int, int] | None:
        """DPVO's rule on the segment's ``frames``: the fourth newest goes where its neighbours
        moved less than the threshold (``kept`` never goes). That frame and the one before it,
        or None."""
        if len(frames) < 6:
            return None
        i, k, j = frames[-5], frames[-4], frames[-3]
        if k == kept:
            return None
        motion = 0.5 * (self.motion(i, j) + self.motion(j, i))
        if motion >= self.threshold:
            return None
        return k, i

    def motion(self, a: int, b: int) -> float:
        """Mean pixel motion of frame ``a``'s patches reprojected into frame ``b``, DPVO's blend
        of the whole motion and the motion of the translation alone (``rotation_weight`` the
        share of the whole: a rotation adds no parallax, so it counts less)."""
        ids = self.graph.patches_of(a)
        if len(ids) == 0:
            return np.inf
        depth, pose_a, pose_b = self.backend.depths(ids), self.backend.pose(a), self.backend.pose(b)
        full, valid = self.projector.reproject(ids, depth, pose_b)
        # b's camera turned back to a's orientation, at the same relative translation
        turned = pose_b.copy()
        turned[:3, :3] = pose_a[:3, :3]
        turned[:3, 3] = pose_a[:3, 3] - pose_a[:3, :3] @ pose_b[:3, :3].T @ (
            pose_a[:3, 3] - pose_b[:3, 3]
        )
        shifted, valid_t = self.projector.reproject(ids, depth, turned)
        valid &= valid_t
        if not valid.any():
            return np.inf
        centres = self.graph.centre[ids][valid]
        weight = self.rotation_weight
        whole = np.linalg.norm(full[valid] - centres, axis=1)
        translation = np.linalg.norm(shifted[valid] - centres, axis=1)
        return float(np.mean(weight * whole + (1 - weight) * translation))
