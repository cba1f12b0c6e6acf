"""ORB visual odometry, the classical floor among the peers (see ``mgslam.bench.peers``).

ORB features matched against the last keyframe; the first pose pair from the essential matrix
(unit baseline), later poses by PnP against points triangulated between keyframes, so the chain
keeps one (drifting) scale.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass

import cv2
import numpy as np

from mgslam.bench.peers import PeerResult, materialize
from mgslam.camera import Intrinsics
from mgslam.data.frame import Frame
from mgslam.geometry import invert_pose, make_pose
from mgslam.trajectory import Trajectory

__all__ = ["orb_vo"]


def _gray(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image


@dataclass
class _View:
    """Keypoints of one frame: pixel positions (N, 2), ORB descriptors and map point ids."""

    index: int
    pts: np.ndarray
    desc: np.ndarray | None
    pids: np.ndarray
    pose: np.ndarray | None = None  # camera-to-world


class _OrbOdometry:
    """Frame-to-keyframe monocular VO with a small map of triangulated points."""

    def __init__(self, intrinsics: Intrinsics, features: int, ratio: float):
        self.k = intrinsics.K
        self.px = max(intrinsics.width, intrinsics.height) / 640.0  # pixel thresholds scale
        self.orb = cv2.ORB_create(nfeatures=features)
        self.matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        self.ratio = ratio
        self.min_angle_deg = 1.0
        self.points = np.zeros((0, 3))
        self.first_proj = np.zeros((0, 3, 4))  # per point: projection, pixel and centre of the
        self.first_px = np.zeros((0, 2))  # keyframe that first saw it, and the widest ray
        self.first_centre = np.zeros((0, 3))  # angle it was triangulated with
        self.angle = np.zeros(0)
        self.kf: _View | None = None
        self.recent: list[_View] = []  # the last keyframes, oldest first
        self.window = 5
        self._matches: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        self.pending: list[_View] = []  # frames before initialization
        self.poses: dict[int, np.ndarray] = {}
        self.stats = {"keyframes": 0, "pnp_failures": 0, "points": 0}

    # -- features
    def view(self, frame: Frame) -> _View:
        kps, desc = self.orb.detectAndCompute(_gray(frame.image), None)
        pts = np.array([k.pt for k in kps], dtype=np.float64).reshape(-1, 2)
        return _View(frame.index, pts, desc, np.full(len(pts), -1, dtype=np.int64))

    def match(self, a: _View, b: _View) -> tuple[np.ndarray, np.ndarray]:
        """Indices into ``a`` and ``b`` of ratio-test matches, one per keypoint of ``b``."""
        key = (a.index, b.index)
        if key not in self._matches:
            self._matches[key] = self._match(a, b)
        return self._matches[key]

    def _match(self, a: _View, b: _View) -> tuple[np.ndarray, np.ndarray]:
        if a.desc is None or b.desc is None or len(a.pts) < 2 or len(b.pts) < 2:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        ia, ib = [], []
        for pair in self.matcher.knnMatch(a.desc, b.desc, k=2):
            if len(pair) == 2 and pair[0].distance < self.ratio * pair[1].distance:
                ia.append(pair[0].queryIdx)
                ib.append(pair[0].trainIdx)
        ia_arr, ib_arr = np.asarray(ia, dtype=np.int64), np.asarray(ib, dtype=np.int64)
        _, first = np.unique(ib_arr, return_index=True)  # a keypoint of b matched once
        first = np.sort(first)
        return ia_arr[first], ib_arr[first]

    # -- geometry
    def projection(self, pose_wc: np.ndarray) -> np.ndarray:
        return self.k @ invert_pose(pose_wc)[:3]

    def triangulate(
        self, a: _View, b: _View, ia: np.ndarray, ib: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World points of matches ``ia``/``ib``, which pass the checks, and their ray angles."""
        assert a.pose is not None and b.pose is not None
        n = len(ia)
        return self._triangulate(
            np.broadcast_to(self.projection(a.pose), (n, 3, 4)),
            a.pts[ia],
            np.broadcast_to(a.pose[:3, 3], (n, 3)),
            np.broadcast_to(self.projection(b.pose), (n, 3, 4)),
            b.pts[ib],
            np.broadcast_to(b.pose[:3, 3], (n, 3)),
        )

    def _triangulate(
        self,
        pa: np.ndarray,
        xa: np.ndarray,
        ca: np.ndarray,
        pb: np.ndarray,
        xb: np.ndarray,
        cb: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Two-view DLT per point (projections (N, 3, 4), pixels (N, 2), centres (N, 3))."""
        n = len(xa)
        if n == 0:
            return np.zeros((0, 3)), np.zeros(0, dtype=bool), np.zeros(0)
        rows = np.stack(
            [
                xa[:, :1] * pa[:, 2] - pa[:, 0],
                xa[:, 1:] * pa[:, 2] - pa[:, 1],
                xb[:, :1] * pb[:, 2] - pb[:, 0],
                xb[:, 1:] * pb[:, 2] - pb[:, 1],
            ],
            axis=1,
        )
        x4 = np.linalg.svd(rows)[2][:, -1]
        w = x4[:, 3]
        ok = np.abs(w) > 1e-12
        xyz = x4[:, :3] / np.where(ok, w, 1.0)[:, None]
        homog = np.c_[xyz, np.ones(n)]
        for proj, pts in ((pa, xa), (pb, xb)):
            cam = np.einsum("nij,nj->ni", proj, homog)
            depth = cam[:, 2]
            ok &= depth > 1e-9
            uv = cam[:, :2] / np.where(depth > 1e-9, depth, 1.0)[:, None]
            ok &= np.linalg.norm(uv - pts, axis=1) < 2.0 * self.px
        ra, rb = xyz - ca, xyz - cb
        cos = np.sum(ra * rb, axis=1) / np.maximum(
            np.linalg.norm(ra, axis=1) * np.linalg.norm(rb, axis=1), 1e-12
        )
        angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        ok &= angle > self.min_angle_deg  # enough parallax to trust the depth
        return xyz, ok, angle

    def add_points(
        self, xyz: np.ndarray, first: _View, pixels: np.ndarray, angle: np.ndarray
    ) -> np.ndarray:
        """Append map points first seen by ``first`` at ``pixels``; their ids."""
        assert first.pose is not None
        ids = np.arange(len(self.points), len(self.points) + len(xyz))
        self.points = np.concatenate([self.points, xyz])
        self.first_proj = np.concatenate(
            [self.first_proj, np.broadcast_to(self.projection(first.pose), (len(xyz), 3, 4))]
        )
        self.first_px = np.concatenate([self.first_px, pixels])
        self.first_centre = np.concatenate(
            [self.first_centre, np.broadcast_to(first.pose[:3, 3], (len(xyz), 3))]
        )
        self.angle = np.concatenate([self.angle, angle])
        return ids

    def refine_points(self, view: _View) -> None:
        """Triangulate again the points ``view`` sees, from their first view, where the rays
        of the two views meet at a wider angle than before."""
        assert view.pose is not None
        where = np.nonzero(view.pids >= 0)[0]
        if len(where) == 0:
            return
        ids = view.pids[where]
        n = len(ids)
        xyz, ok, angle = self._triangulate(
            self.first_proj[ids],
            self.first_px[ids],
            self.first_centre[ids],
            np.broadcast_to(self.projection(view.pose), (n, 3, 4)),
            view.pts[where],
            np.broadcast_to(view.pose[:3, 3], (n, 3)),
        )
        better = ok & (angle > self.angle[ids])
        self.points[ids[better]] = xyz[better]
        self.angle[ids[better]] = angle[better]

    def pnp(self, view: _View, guess: np.ndarray | None) -> tuple[np.ndarray | None, int]:
        """Pose of ``view`` from its matches with the keyframe's map points, and the inliers."""
        assert self.kf is not None
        ia, ib = self.match(self.kf, view)
        keep = self.kf.pids[ia] >= 0
        ia, ib = ia[keep], ib[keep]
        if len(ia) < 12:
            return None, 0
        obj = self.points[self.kf.pids[ia]]
        img = view.pts[ib]
        use_guess = guess is not None
        rvec = tvec = None
        if use_guess:
            t_cw = invert_pose(guess)
            rvec = cv2.Rodrigues(t_cw[:3, :3])[0]
            tvec = t_cw[:3, 3:].copy()
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            obj,
            img,
            self.k,
            None,
            rvec=rvec,
            tvec=tvec,
            useExtrinsicGuess=use_guess,
            iterationsCount=200,
            reprojectionError=2.0 * self.px,
            confidence=0.999,
            flags=cv2.SOLVEPNP_ITERATIVE,
        )
        if not ok or inliers is None or len(inliers) < 12:
            return None, 0
        inl = inliers.reshape(-1)
        rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], self.k, None, rvec, tvec)
        t_cw = make_pose(cv2.Rodrigues(rvec)[0], tvec.reshape(3))
        view.pids[ib[inl]] = self.kf.pids[ia[inl]]
        return invert_pose(t_cw), len(inl)

    # -- the pipeline
    def initialize(self, view: _View) -> bool:
        """Two-view start from the first keyframe (pose identity, unit baseline)."""
        assert self.kf is not None
        ia, ib = self.match(self.kf, view)
        if len(ia) < 40:
            return False
        pa, pb = self.kf.pts[ia], view.pts[ib]
        if np.median(np.linalg.norm(pa - pb, axis=1)) < 12.0 * self.px:
            return False
        e, mask = cv2.findEssentialMat(pa, pb, self.k, cv2.RANSAC, 0.999, 1.0 * self.px)
        if e is None or e.shape != (3, 3):
            return False
        count, r, t, mask = cv2.recoverPose(e, pa, pb, self.k, mask=mask)
        if count < 30:
            return False
        self.kf.pose = np.eye(4)
        view.pose = invert_pose(make_pose(r, t.reshape(3)))  # |t| = 1
        inl = mask.reshape(-1) > 0
        xyz, ok, angle = self.triangulate(self.kf, view, ia[inl], ib[inl])
        if ok.sum() < 30:
            return False
        ids = self.add_points(xyz[ok], self.kf, self.kf.pts[ia[inl][ok]], angle[ok])
        self.kf.pids[ia[inl][ok]] = ids
        view.pids[ib[inl][ok]] = ids
        return True

    def new_keyframe(self, view: _View) -> None:
        """Make ``view`` the keyframe, adding points triangulated with the recent keyframes.

        Older keyframes come first: their wider baselines give better depths; each keypoint of
        ``view`` gets at most one point.
        """
        assert self.kf is not None
        self.refine_points(view)
        for old in self.recent[:-1] + [self.kf]:
            ia, ib = self.match(old, view)
            fresh = (old.pids[ia] < 0) & (view.pids[ib] < 0)
            ia, ib = ia[fresh], ib[fresh]
            xyz, ok, angle = self.triangulate(old, view, ia, ib)
            ids = self.add_points(xyz[ok], old, old.pts[ia[ok]], angle[ok])
            view.pids[ib[ok]] = ids
            old.pids[ia[ok]] = ids
        self.kf = view
        self.recent = (self.recent + [view])[-self.window :]
        self.stats["keyframes"] += 1

    def process(self, frame: Frame) -> None:
        """Pose one frame (or hold it until the two-view start)."""
        self._matches = {}  # matches are reused within one frame only
        view = self.view(frame)
        if self.kf is None:
            view.pose = np.eye(4)
            self.kf = view
            self.recent = [view]
            self.poses[view.index] = view.pose
            self.stats["keyframes"] += 1
            return
        if not self.points.size:
            first = self.kf
            if not self.initialize(view):
                self.pending.append(view)
                return
            self.poses[view.index] = view.pose  # type: ignore[assignment]
            for old in self.pending:  # localize the frames seen before the start
                pose, _ = self.pnp(old, None)
                if pose is not None:
                    self.poses[old.index] = pose
            self.pending = []
            self.kf = first
            self.stats["keyframes"] -= 1  # the first keyframe is counted already
            self.new_keyframe(view)
            return
        previous = self.poses.get(max(self.poses))
        pose, inliers = self.pnp(view, previous)
        if pose is None:
            self.stats["pnp_failures"] += 1
            return
        view.pose = pose
        self.poses[view.index] = pose
        if inliers < 60 or self.flow(view) > 20.0 * self.px:
            self.new_keyframe(view)

    def flow(self, view: _View) -> float:
        """Median pixel displacement of ``view``'s matches with the keyframe."""
        assert self.kf is not None
        ia, ib = self.match(self.kf, view)
        if len(ia) == 0:
            return 0.0
        return float(np.median(np.linalg.norm(self.kf.pts[ia] - view.pts[ib], axis=1)))


def orb_vo(
    frames: Iterable[Frame],
    intrinsics: Intrinsics | None = None,
    *,
    features: int = 2000,
    ratio: float = 0.7,
    seed: int = 0,
    threads: int = 1,
) -> PeerResult:
    """Classical monocular VO (ORB matching, essential-matrix start, PnP chaining) on ``frames``.

    Frames before the two-view start are localized once it succeeds; frames where PnP fails
    get no pose. The trajectory's scale is that of the first baseline (unit length).
    """
    frames = materialize(frames)
    k = intrinsics or frames[0].intrinsics
    cv2.setNumThreads(max(int(threads), 1))
    cv2.setRNGSeed(int(seed))
    vo = _OrbOdometry(k, features, ratio)
    started = time.perf_counter()
    for frame in frames:
        vo.process(frame)
    seconds = time.perf_counter() - started
    if not vo.points.size:
        vo.poses = {}  # never initialized: no metric-consistent poses
    order = {f.index: f.timestamp for f in frames}
    ids = sorted(vo.poses)
    traj = Trajectory(
        np.array([order[i] for i in ids]),
        np.array([vo.poses[i] for i in ids]).reshape(-1, 4, 4),
    )
    stats = dict(vo.stats, points=len(vo.points))
    return PeerResult("orb-vo", traj, seconds, len(frames), stats)
