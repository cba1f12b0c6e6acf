"""Monocular patch tracking: initialization, per-frame edges, keyframe management.

Per frame: predict the pose (damped linear motion), align the live patches coarsely from the
previous frame, refine the pose with PnP, measure every patch-to-frame edge with the patch flow,
and hand the weighted reprojection factors to the backend as one batch per (host, target) pair.

A frame PnP cannot locate is lost: it stays out of the graph and keeps the motion model's pose.
After ``relocalize_after`` lost frames in a row the tracker also collects frames for a new
two-view initialization. Whichever succeeds first wins: a frame located against the old segment
resumes it; a new initialization freezes the old segment and starts a new one, placed where the
motion model left the camera and scaled to the old segment's scene depth, under a gauge prior of
its own. Segments are not joined: the loop closer leaves loops between segments out.
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field

import cv2
import gtsam
import numpy as np

from mgslam.backend.solvers import D, GraphBackend, X
from mgslam.camera import Intrinsics
from mgslam.data.frame import Frame
from mgslam.factors.batches import BatchKind
from mgslam.factors.gauge import make_distance_factor
from mgslam.factors.reprojection import PairEdges, bearings
from mgslam.frontend.flow import LKFlow, to_grey
from mgslam.frontend.flow_types import FlowResult, PatchFlow
from mgslam.frontend.homography import homography_guess
from mgslam.frontend.patch_graph import EdgeSet, PatchGraph
from mgslam.frontend.projection import reproject
from mgslam.frontend.sampler import PatchSampler
from mgslam.geometry import invert_pose
from mgslam.trajectory import Trajectory

MIN_CONFIDENCE = 0.05
MIN_EDGES = 3
RELOCATE_POOL = 8  # recent keyframes a lost frame may be aligned to ...
RELOCATE_CANDIDATES = 3  # ... the sharpest of them
MAX_STEP = 0.5  # scene depths a camera may move in one frame (for each lost frame before it)


@dataclass
class FrameRecord:
    """How an input frame's pose is obtained: from the graph, or relative to a keyframe."""

    timestamp: float
    frame: int
    reference: int | None = None
    relative: np.ndarray | None = None
    path: str | None = None


class PatchPositions:
    """Pixel positions of patches in one frame, looked up by patch id (sorted id arrays)."""

    def __init__(self) -> None:
        self.ids = np.zeros(0, dtype=np.int64)
        self.xy = np.zeros((0, 2))

    def update(self, ids: np.ndarray, xy: np.ndarray) -> None:
        """Set the positions of patches ``ids`` (replacing any they had)."""
        ids = np.concatenate([ids, self.ids])  # new first: np.unique keeps first occurrences
        self.ids, first = np.unique(ids, return_index=True)
        self.xy = np.concatenate([xy, self.xy])[first]

    def find(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Which of ``ids`` have a position, and the positions (rows of the others are junk)."""
        if len(self.ids) == 0:
            return np.zeros(len(ids), dtype=bool), np.zeros((len(ids), 2))
        rows = np.minimum(np.searchsorted(self.ids, ids), len(self.ids) - 1)
        return self.ids[rows] == ids, self.xy[rows]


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


KeyframeListener = Callable[["Tracker", Keyframe], None]


@dataclass
class TrackerStats:
    timings: dict[str, float] = field(default_factory=lambda: defaultdict(float))
    lost: list[int] = field(default_factory=list)
    segments: list[int] = field(default_factory=list)  # the first frame of each segment
    relocated: list[int] = field(default_factory=list)  # frames located by _relocate
    joins: list[list[int]] = field(default_factory=list)  # [first frames] of joined segments
    # per segment: its first frame, the median scene depth (map units) it started at and, for a
    # later segment, the depth of the segment it continues (the two agree by construction)
    segment_depths: list[dict[str, float | int | None]] = field(default_factory=list)


class Tracker:
    """DPVO-style visual odometry whose bundle adjustment is the GTSAM backend."""

    def __init__(
        self,
        config: Mapping,
        intrinsics: Intrinsics,
        backend: GraphBackend,
        flow: PatchFlow,
        sampler: PatchSampler,
        huber: float = 1.5,
        depth_prior_rel: float = 1.0,
        pose_prior_sigma: float = 1e-4,
        scale_prior_sigma: float = 1e-3,
    ):
        self.cfg = config
        self.intrinsics = intrinsics
        self.calib = intrinsics.vector
        self.backend = backend
        self.flow = flow
        self.init_flow = LKFlow(window=21, levels=3)  # frame-to-frame tracks of the initialization
        # frame-to-frame alignment that locates a new frame: PnP RANSAC rejects its outliers, so
        # it skips the forward-backward check (half the cost)
        self.locate = LKFlow(window=21, levels=3, backward=False)
        self.relocate_flow = LKFlow(window=21, levels=5)  # from no guess: large motions
        self.sampler = sampler
        self.huber = huber
        self.depth_prior_rel = depth_prior_rel
        self.pose_prior_sigma = pose_prior_sigma
        self.scale_prior_sigma = scale_prior_sigma
        self.graph = PatchGraph()
        self.records: list[FrameRecord] = []
        self.images: dict[int, np.ndarray] = {}
        self.stats = TrackerStats()
        self._init_buffer: list[tuple[Frame, np.ndarray]] = []
        self._init_tracks: list[np.ndarray] = []
        self._init_conf: np.ndarray | None = None
        self._last_flow = PatchPositions()  # measured positions in the newest frame
        self._rgb: dict[int, np.ndarray] = {}  # candidate keyframes' images until confirmed
        self._confirmed: set[int] = set()
        self._window_edges: dict[str, None] = {}  # names of the window batches, in order
        self.keyframe_listeners: list[KeyframeListener] = []
        # called once a tracked frame's patch flow is done: the work left is single-threaded
        self.on_flow_done: Callable[[], None] | None = None
        self.initialized = False  # once tracking has started; it stays True after a loss
        self.relocalizing = False  # lost: initializing a new segment
        self._segment_start = 0  # index in graph.frames of the current segment's first frame
        self._segment_head: int | None = None  # the current segment's second frame (kept)
        self._lost_run = 0  # consecutive lost frames
        self._anchor: tuple[int, np.ndarray] | None = None  # (frame, relative) lost frames follow
        self._anchor_depth = 1.0  # median scene depth of the segment that was lost
        self._scene_inverse_depth = 1.0  # the last median inverse depth (see its method)
        self._joined: dict[int, int] = {}  # segment -> the older segment a loop joined it to
        self._sharpness_of: dict[int, float] = {}  # frame -> image sharpness (relocalization)

    # public -----------------------------------------------------------------------------------
    def process(self, frame: Frame) -> None:
        """Track one frame."""
        grey = to_grey(frame.image)
        if not self.initialized:
            self._initialize_step(frame, grey)
        elif self._track(frame, grey):
            if self.relocalizing:  # located against the old segment: it goes on
                self._mark_lost([f.index for f, _ in self._init_buffer])
                self._init_buffer, self._init_tracks = [], []
                self.relocalizing = False
        else:
            self._lose(frame, grey)

    def finish(self) -> None:
        """End of the sequence: every frame still in the graph becomes a keyframe."""
        if self.relocalizing:  # the frames waiting for a new segment keep the motion model's pose
            self._mark_lost([f.index for f, _ in self._init_buffer])
        self._confirm_keyframes(everything=True)

    def segment_of(self, frame: int) -> int:
        """Which segment (0, 1, ...) tracked graph frame ``frame``."""
        return int(np.searchsorted(self.stats.segments, frame, side="right")) - 1

    def map_of(self, frame: int) -> int:
        """The map of graph frame ``frame``: the oldest of the segments loops joined to its own."""
        segment = self.segment_of(frame)
        while segment in self._joined:
            segment = self._joined[segment]
        return segment

    def join_maps(self, frame_a: int, frame_b: int) -> None:
        """Join the maps of two frames whose loop batches (both directions) were just added: the
        younger map loses its gauge prior, and the loop holds it to the older one."""
        a, b = self.map_of(frame_a), self.map_of(frame_b)
        young, old = max(a, b), min(a, b)
        self.backend.remove(f"gauge{self.stats.segments[young]}")
        self._joined[young] = old
        self.stats.joins.append([self.stats.segments[young], self.stats.segments[old]])

    def remove_loop_edges(self, name: str) -> None:
        self.backend.remove(name)
        self.graph.drop_edges(name)

    @property
    def segment_frames(self) -> list[int]:
        """The keyframes of the segment being tracked."""
        return self.graph.frames[self._segment_start :]

    def keyframe_poses(self, frames: list[int] | None = None) -> dict[int, np.ndarray]:
        """Current camera-to-world estimates of ``frames`` (default: every graph frame)."""
        frames = list(self.graph.frames) if frames is None else frames
        return dict(zip(frames, self.backend.poses(frames), strict=True))

    def add_loop_edges(
        self,
        host: int,
        target: int,
        patch_ids: np.ndarray,
        flow_targets: np.ndarray,
        confidences: np.ndarray,
    ) -> str:
        """Add the loop batch of edges from ``host``'s patches into ``target``; returns its name.

        The flow targets come from the loop verification (the frames are far apart in the graph,
        so reprojections are no starting point). Call ``optimize_global`` once all are added.
        """
        patch_ids = np.asarray(patch_ids, dtype=np.int64)
        keep = np.asarray(confidences) > MIN_CONFIDENCE
        if keep.sum() < MIN_EDGES:
            raise ValueError(f"a loop batch needs at least {MIN_EDGES} confident edges")
        name = f"l{host}-{target}"
        ids, flow, conf = (
            patch_ids[keep],
            np.asarray(flow_targets)[keep],
            np.asarray(confidences)[keep],
        )
        self.graph.put_edges(EdgeSet(host, target, ids, flow, flow, conf, name=name))
        edges = self._pair_edges(ids, flow, conf)
        self.backend.set_edges(BatchKind.LOOP, target, [(name, host, edges)])
        return name

    def optimize_global(self, iterations: int = 3) -> None:
        """Global optimization of the whole graph (after loop batches were added): solve, then
        relinearize every batch the correction moved (frozen ones too) and solve again."""
        t = time.perf_counter()
        self.backend.update()
        for _ in range(iterations):
            if not self.backend.relinearize(rigid=True):
                break
            self.backend.update()
        self.stats.timings["loop_optimization"] += time.perf_counter() - t

    def _confirm_keyframes(self, everything: bool = False) -> None:
        """Hand frames that can no longer be dropped to the keyframe listeners, oldest first."""
        frames = self.graph.frames
        settled = frames if everything else frames[: max(len(frames) - 4, 0)]
        for f in settled:
            if f in self._confirmed:
                continue
            self._confirmed.add(f)
            record = next(r for r in reversed(self.records) if r.frame == f)
            keyframe = Keyframe(
                f, record.timestamp, self._rgb.pop(f), self.graph.patches_of(f), record.path
            )
            for listener in self.keyframe_listeners:
                listener(self, keyframe)

    def trajectory(self) -> Trajectory:
        """Every processed frame's pose (keyframes from the backend, others relative to them)."""
        stamps, poses = [], []
        for record in self.records:
            if record.reference is None:
                pose = self.backend.pose(record.frame)
            else:
                pose = self.backend.pose(record.reference) @ record.relative
            stamps.append(record.timestamp)
            poses.append(pose)
        return Trajectory(np.asarray(stamps), np.asarray(poses).reshape(-1, 4, 4))

    def keyframe_trajectory(self) -> Trajectory:
        keep = [r for r in self.records if r.reference is None]
        poses = self.backend.poses([r.frame for r in keep])
        return Trajectory(np.asarray([r.timestamp for r in keep]), poses)

    @property
    def keyframes(self) -> list[int]:
        return list(self.graph.frames)

    # initialization ---------------------------------------------------------------------------
    def _initialize_step(self, frame: Frame, grey: np.ndarray) -> None:
        cfg = self.cfg
        reference, relative = self._anchor if self.relocalizing else (None, None)
        self.records.append(
            FrameRecord(frame.timestamp, frame.index, reference, relative, path=frame.path)
        )
        if not self._init_buffer:
            points = self.sampler.sample(frame.image, 4 * cfg["patches_per_frame"])
            self._init_buffer = [(frame, grey)]
            self._init_tracks = [points]
            self._init_conf = np.ones(len(points))
            return
        prev_grey = self._init_buffer[-1][1]
        last = self._init_tracks[-1]
        tracked = self.init_flow.track(prev_grey, grey, last, last)
        self._init_buffer.append((frame, grey))
        self._init_tracks.append(tracked.targets)
        self._init_conf = np.minimum(self._init_conf, tracked.confidence)
        good = self._init_conf > 0.2
        if good.sum() < 30:
            self._restart_initialization(frame, grey)
            return
        parallax = np.median(
            np.linalg.norm(tracked.targets[good] - self._init_tracks[0][good], axis=1)
        )
        if parallax < cfg["init_min_parallax"]:
            if len(self._init_buffer) > 4 * cfg["init_frames"]:
                self._restart_initialization(frame, grey)  # still camera: slide the buffer
            return
        if not self._two_view_init(good) and len(self._init_buffer) > 4 * cfg["init_frames"]:
            self._restart_initialization(frame, grey)  # no geometry yet: keep waiting

    def _restart_initialization(self, frame: Frame, grey: np.ndarray) -> None:
        """Start over from ``frame``; the buffered frames before it are lost (before the first
        segment they get no pose; later ones keep the motion model's)."""
        lost = {f.index for f, _ in self._init_buffer if f.index != frame.index}
        self._mark_lost(lost)
        drop = {frame.index} if self.relocalizing else lost | {frame.index}
        self.records = [r for r in self.records if r.frame not in drop]
        self._init_buffer = []
        self._initialize_step(frame, grey)

    def _mark_lost(self, frames: Iterable[int]) -> None:
        known = set(self.stats.lost)
        self.stats.lost.extend(f for f in sorted(frames) if f not in known)

    def _close_segment(self) -> None:
        """A new segment starts: freeze the old one and hand its keyframes on."""
        self.backend.freeze(self._window_edges)
        self._window_edges.clear()
        self.backend.update()
        self._confirm_keyframes(everything=True)
        self._last_flow = PatchPositions()
        self.images.clear()

    def _two_view_init(self, good: np.ndarray) -> bool:
        """Relative pose and patch depths of the first and last buffered frames."""
        p0 = self._init_tracks[0][good]
        p1 = self._init_tracks[-1][good]
        K = self.intrinsics.K
        E, mask = cv2.findEssentialMat(p0, p1, K, method=cv2.RANSAC, prob=0.999, threshold=1.0)
        if E is None or E.shape != (3, 3):
            return False
        inliers, R, t, mask = cv2.recoverPose(E, p0, p1, K, mask=mask)
        if inliers < 30:
            return False
        t = t.reshape(3) / np.linalg.norm(t)
        scale = 1.0
        t_10 = np.eye(4)  # camera 0 to camera 1
        t_10[:3, :3] = R
        t_10[:3, 3] = t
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
        ok &= err < 2.0
        if ok.sum() < 30:
            return False
        first_frame, _ = self._init_buffer[0]
        last_frame, last_grey = self._init_buffer[-1]
        i0, i1 = first_frame.index, last_frame.index
        # patches of frame 0: the best-conditioned inliers, with triangulated depths
        idx = np.nonzero(good)[0][ok]
        order = np.argsort(-self._init_conf[idx], kind="stable")[: self.cfg["patches_per_frame"]]
        sel, kept = idx[order], np.nonzero(ok)[0][order]  # into the tracks and into pts
        pose0, gauge = np.eye(4), "gauge"
        if self.relocalizing:  # continue where the motion model left the camera, at the depth of
            # the old segment's patches, which the new segment's patches take on
            reference, relative = self._anchor
            pose0 = self.backend.pose(reference) @ relative
            scale = self._anchor_depth / float(np.median(depth0[kept]))
            t_10[:3, 3] *= scale
            pts = pts * scale  # a new array: depth0 was a view of the unscaled points
            depth0 = pts[:, 2]
            gauge = f"gauge{i0}"
            self._close_segment()
        pose1 = pose0 @ invert_pose(t_10)
        # intermediate frames: PnP on the triangulated points, kept relative to frame 0
        for (frame, _), track in zip(self._init_buffer[1:-1], self._init_tracks[1:-1], strict=True):
            rel = self._pnp(pts[ok], track[idx], None)[0]
            record = next(r for r in self.records if r.frame == frame.index)
            record.reference = i0
            record.relative = rel if rel is not None else np.eye(4)
        for record in self.records[-len(self._init_buffer) :]:
            if record.frame in (i0, i1):
                record.reference = record.relative = None
        centres0 = self._init_tracks[0][sel]
        inv0 = 1.0 / depth0[kept]
        first_grey = self._init_buffer[0][1]
        self.images[i0] = first_grey
        self.images[i1] = last_grey
        self._rgb[i0] = first_frame.image
        self._rgb[i1] = last_frame.image
        self._segment_start = len(self.graph.frames)
        self.graph.frames.extend([i0, i1])
        ids0 = self.graph.add_patches(i0, centres0, self._colours(first_frame.image, centres0))
        self.backend.add_pose(i0, pose0)
        self.backend.add_pose(i1, pose1)
        self.backend.add_depths(i0, ids0, inv0)
        self._add_depth_priors(i0, ids0, inv0)
        self.stats.segment_depths.append(
            {
                "frame": i0,
                "depth": 1.0 / float(np.median(inv0)),
                "previous_depth": self._anchor_depth if gauge != "gauge" else None,
            }
        )
        prior = gtsam.PriorFactorPose3(
            X(i0), gtsam.Pose3(pose0), gtsam.noiseModel.Isotropic.Sigma(6, self.pose_prior_sigma)
        )
        distance = make_distance_factor(X(i0), X(i1), scale, self.scale_prior_sigma * scale)
        self.backend.set_batch(gauge, BatchKind.PRIOR, [prior, distance])
        guesses = self._init_tracks[-1][sel]
        self._measure_edges([(i0, i1, ids0, guesses)])
        self._add_frame_patches(last_frame, i1)
        self.backend.update(extra_iterations=2)
        self.initialized, self.relocalizing = True, False
        self.stats.segments.append(i0)
        self._segment_head = i1
        self._lost_run = 0
        self._init_buffer = []
        self._init_tracks = []
        return True

    def _pnp(
        self, points: np.ndarray, pixels: np.ndarray, guess: np.ndarray | None
    ) -> tuple[np.ndarray | None, int]:
        """Camera-to-world pose of a frame observing world ``points`` at ``pixels``, and the
        number of RANSAC inliers."""
        if len(points) < 6:
            return None, 0
        K = self.intrinsics.K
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

    # tracking ---------------------------------------------------------------------------------
    def _track(self, frame: Frame, grey: np.ndarray) -> bool:
        """Locate ``frame`` and add it to the graph; False (and nothing added) if it is lost."""
        cfg = self.cfg
        timings = self.stats.timings
        n = frame.index
        frames = self.segment_frames
        t0 = time.perf_counter()
        prev = frames[-1]
        pose_prev = self.backend.pose(prev)
        if len(frames) >= 2:  # lost frames since ``prev`` extend the step
            delta = gtsam.Pose3(invert_pose(self.backend.pose(frames[-2])) @ pose_prev)
            damping = cfg["motion_damping"] * (1 + self._lost_run)
            step = gtsam.Pose3.Expmap(damping * gtsam.Pose3.Logmap(delta))
            predicted = pose_prev @ step.matrix()
        else:
            predicted = pose_prev
        hosts = frames[-cfg["patch_lifetime"] :]
        live = self._coarse_subset(hosts, prev)
        depth = self.backend.depths(live)
        # positions of the tracked patches in the previous frame: measured flow where known
        pos_prev = self._reproject(live, depth, pose_prev)[0]
        measured, positions = self._last_flow.find(live)
        pos_prev[measured] = positions[measured]
        guess, front = self._reproject(live, depth, predicted)
        coarse = self.locate.track(self.images[prev], grey, pos_prev, guess)
        timings["flow"] += time.perf_counter() - t0
        # PnP on the coarse tracks refines the predicted pose
        t1 = time.perf_counter()
        # patches of the previous frame have no measured depth yet: they cannot locate the camera
        good = (coarse.confidence > 0.3) & front & (self.graph.host[live] != prev)
        points = self._world_points(live[good], depth[good])
        pose, inliers = self._pnp(points, coarse.targets[good], predicted)
        if not self._located(pose, inliers, pose_prev):
            pose, inliers, live, coarse = self._retrack(grey, hosts, prev)
            if self._located(pose, inliers, pose_prev):
                self.stats.relocated.append(n)
        if not self._located(pose, inliers, pose_prev):
            pose, inliers = self._relocate(grey, frames, predicted)
            coarse = FlowResult(coarse.targets, np.zeros(len(live)))  # no track to start from
            if self._located(pose, inliers, pose_prev):
                self.stats.relocated.append(n)
        timings["pose"] += time.perf_counter() - t1
        if not self._located(pose, inliers, pose_prev):
            self._anchor = (prev, invert_pose(pose_prev) @ predicted)
            return False
        self._lost_run = 0
        self.images[n] = grey
        self._rgb[n] = frame.image
        self.records.append(FrameRecord(frame.timestamp, n, path=frame.path))
        self.graph.frames.append(n)
        self.backend.add_pose(n, pose)
        t2 = time.perf_counter()
        self._last_flow = PatchPositions()
        # every live patch into the new frame: the coarse track where it has one, else its
        # reprojection
        ids = np.concatenate([self.graph.patches_of(h) for h in hosts]).astype(np.int64)
        guesses, valid = self._reproject(ids, self.backend.depths(ids), pose)
        tracked = coarse.confidence > 0
        order = np.argsort(ids)
        guesses[order[np.searchsorted(ids, live[tracked], sorter=order)]] = coarse.targets[tracked]
        keep = valid & self._inside(guesses)
        owner = self.graph.host[ids]
        requests = []
        for h in hosts:
            sel = keep & (owner == h)
            if sel.sum() >= MIN_EDGES:
                requests.append((h, n, ids[sel], guesses[sel]))
        self._measure_edges(requests)
        timings["flow"] += time.perf_counter() - t2
        if self.on_flow_done is not None:
            self.on_flow_done()
        self._add_frame_patches(frame, n)
        t2 = time.perf_counter()
        self._measure_edges(self._backward_requests(n))
        timings["flow"] += time.perf_counter() - t2
        t3 = time.perf_counter()
        self.backend.update()
        timings["backend"] += time.perf_counter() - t3
        for _ in range(cfg["iterations"] - 1):
            # one Gauss-Newton round: re-measure moved edges, relinearize what moved, solve
            changed = self._repredict(n)
            t3 = time.perf_counter()
            if self.backend.relinearize([BatchKind.WINDOW]) or changed:
                self.backend.update()
            timings["backend"] += time.perf_counter() - t3
        self._manage_keyframes()
        self._freeze_old_batches()
        self._confirm_keyframes()
        return True

    def _located(self, pose: np.ndarray | None, inliers: int, previous: np.ndarray) -> bool:
        """Whether PnP located the frame: enough inliers, and a camera that moved less than
        ``MAX_STEP`` scene depths a frame since the ``previous`` keyframe (PnP on the barely
        measured depths of a rotation returned a camera 8000 scene units away on fr1/rpy)."""
        if pose is None or inliers < self.cfg["min_pnp_inliers"] or not np.isfinite(pose).all():
            return False
        step = float(np.linalg.norm(pose[:3, 3] - previous[:3, 3]))
        return step * self._scene_inverse_depth <= MAX_STEP * (1 + self._lost_run)

    def _retrack(
        self, grey: np.ndarray, hosts: list[int], prev: int
    ) -> tuple[np.ndarray | None, int, np.ndarray, FlowResult]:
        """Locate a frame after a turn beyond the motion model: every live patch with a measured
        position in the previous frame, aligned from where an ORB homography between the two
        frames puts it, then PnP RANSAC without a guess. Also the patches and their tracks."""
        ids = np.concatenate([self.graph.patches_of(h) for h in hosts if h != prev] or [[]])
        ids = ids[self._last_flow.find(ids.astype(np.int64))[0]].astype(np.int64)
        positions = self._last_flow.find(ids)[1]
        start = homography_guess(self.images[prev], grey, positions)
        aligned = self.relocate_flow.track(self.images[prev], grey, positions, start)
        good = aligned.confidence > 0.3
        points = self._world_points(ids[good], self.backend.depths(ids[good]))
        pose, inliers = self._pnp(points, aligned.targets[good], None)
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
            reprojected, front = self._reproject(ids, depth, predicted)
            starts = [np.where(front[:, None], reprojected, centres)]
            starts.append(homography_guess(self.images[keyframe], grey, centres))
            for start in starts:
                aligned = self.relocate_flow.track(self.images[keyframe], grey, centres, start)
                good = aligned.confidence > 0.3
                if good.sum() < self.cfg["min_pnp_inliers"]:
                    continue
                points = self._world_points(ids[good], depth[good])
                pose, inliers = self._pnp(points, aligned.targets[good], None)
                if pose is not None and inliers > best[1]:
                    best = (pose, inliers)
        return best

    def _sharpness(self, frame: int) -> float:
        """Variance of the Laplacian of the frame's image at half resolution (cached)."""
        if frame not in self._sharpness_of:
            small = cv2.pyrDown(self.images[frame])
            self._sharpness_of[frame] = float(cv2.Laplacian(small, cv2.CV_32F).var())
        return self._sharpness_of[frame]

    def _lose(self, frame: Frame, grey: np.ndarray) -> None:
        """Frame ``frame`` could not be located: it follows the motion model, out of the graph;
        too many in a row also feed a new initialization."""
        self._lost_run += 1
        if self._lost_run >= self.cfg["relocalize_after"]:
            if not self.relocalizing:
                self._anchor_depth = 1.0 / self._median_inverse_depth(self.segment_frames[-4:])
                self.relocalizing = True
            self._initialize_step(frame, grey)
            return
        self._mark_lost([frame.index])
        self.records.append(
            FrameRecord(frame.timestamp, frame.index, *self._anchor, path=frame.path)
        )

    def _median_inverse_depth(self, frames: list[int]) -> float:
        """Median of the positive inverse depths of the patches of ``frames``; the last such
        median where none is positive. Under rotation, depths are barely observed and many
        inverse depths drift through zero (on fr1/rpy a segment's median went negative, and its
        successor started at depth 1 instead of 26)."""
        ids = np.concatenate([self.graph.patches_of(h) for h in frames] or [[]]).astype(np.int64)
        inv = self.backend.depths(ids) if len(ids) else np.zeros(0)
        inv = inv[np.isfinite(inv) & (inv > 0)]
        if len(inv):
            self._scene_inverse_depth = float(np.median(inv))
        return self._scene_inverse_depth

    def _coarse_subset(self, hosts: list[int], prev: int) -> np.ndarray:
        """Patches aligned from the previous frame to locate the new one: all of the previous
        frame's (their flow starts the new edges) and an even share of the others."""
        budget = self.cfg["coarse_patches"]
        own = self.graph.patches_of(prev)
        others = np.concatenate([self.graph.patches_of(h) for h in hosts if h != prev] or [[]])
        others = others.astype(np.int64)
        tracked = others[self._last_flow.find(others)[0]]
        pool = tracked if len(tracked) >= budget - len(own) else others
        room = max(budget - len(own), 0)
        if len(pool) > room:
            pool = pool[np.linspace(0, len(pool) - 1, room).astype(np.int64)]
        return np.concatenate([pool, own]).astype(np.int64)

    def _add_frame_patches(self, frame: Frame, n: int) -> None:
        """Sample the patches of frame ``n``; inverse depth starts at the recent median."""
        t = time.perf_counter()
        centres = self.sampler.sample(
            frame.image, self.cfg["patches_per_frame"], pose=self.backend.pose(n)
        )
        ids = self.graph.add_patches(n, centres, self._colours(frame.image, centres))
        values = np.full(len(ids), self._median_inverse_depth(self.segment_frames[-4:-1]))
        self.backend.add_depths(n, ids, values)
        self._add_depth_priors(n, ids, values)
        self.stats.timings["factors"] += time.perf_counter() - t

    def _add_depth_priors(self, frame: int, ids: np.ndarray, values: np.ndarray) -> None:
        noise = gtsam.noiseModel.Diagonal.Sigmas(self.depth_prior_rel * np.asarray(values))
        prior = gtsam.PriorFactorVector(D(frame), np.asarray(values, dtype=np.float64), noise)
        self.backend.set_batch(f"p{frame}", BatchKind.PRIOR, [prior], {"frame": frame})

    def _measure_edges(self, requests: list[tuple[int, int, np.ndarray, np.ndarray]]) -> None:
        """Run the patch flow once on the edges of every (host, target, patch ids, guesses)
        request and (re)place their batches."""
        if not requests:
            return
        ids = np.concatenate([r[2] for r in requests])
        result = self.flow.predict(
            self.images,
            np.concatenate([np.full(len(r[2]), r[0]) for r in requests]),
            np.concatenate([np.full(len(r[2]), r[1]) for r in requests]),
            self.graph.centre[ids],
            np.concatenate([r[3] for r in requests]),
        )
        t = time.perf_counter()
        start, placed, newest = 0, defaultdict(list), []
        for host, target, host_ids, guesses in requests:
            part = slice(start, start + len(host_ids))
            start = part.stop
            flow, confidence = result.targets[part], result.confidence[part]
            # per-axis factor weights where the flow has them, else the confidence
            weights = confidence if result.weights is None else result.weights[part]
            keep = confidence > MIN_CONFIDENCE
            if target == self.graph.frames[-1] and host != target:
                newest.append((host_ids[keep], flow[keep]))
            name = f"e{host}-{target}"
            if keep.sum() < MIN_EDGES:
                if name in self.backend.registry:
                    self.backend.remove(name)
                    self.graph.drop_edges(name)
                    self._window_edges.pop(name, None)
                continue
            edges = EdgeSet(
                host, target, host_ids[keep], guesses[keep], flow[keep], confidence[keep]
            )
            self.graph.put_edges(edges)
            self._window_edges[name] = None
            placed[target].append(
                (name, host, self._pair_edges(edges.patches, edges.targets, weights[keep]))
            )
        if newest:  # positions in the newest frame start the next one
            patch_ids, positions = zip(*newest, strict=True)
            self._last_flow.update(np.concatenate(patch_ids), np.concatenate(positions))
        for target, batches in placed.items():
            self.backend.set_edges(BatchKind.WINDOW, target, batches)
        self.stats.timings["factors"] += time.perf_counter() - t

    def _backward_requests(self, n: int) -> list[tuple[int, int, np.ndarray, np.ndarray]]:
        """DPVO's backward edges: the new patches of frame ``n`` into the previous
        ``backward_frames`` frames of the window, starting at their reprojection."""
        count = min(self.cfg["backward_frames"], self.cfg["optimization_window"] - 1)
        if count <= 0:
            return []
        ids = self.graph.patches_of(n)
        depth = self.backend.depths(ids)
        requests = []
        for target in self.segment_frames[-count - 1 : -1]:
            if target not in self.images:
                continue
            guesses, valid = self._reproject(ids, depth, self.backend.pose(target))
            keep = valid & self._inside(guesses)
            if keep.sum() >= MIN_EDGES:
                requests.append((n, target, ids[keep], guesses[keep]))
        return requests

    def _repredict(self, n: int, threshold: float = 1.5) -> bool:
        """Re-measure the newest frame's edge sets whose reprojection moved; True if any did."""
        requests = []
        pose = self.backend.pose(n)
        for edge_set in [e for e in self.graph.edges.values() if e.target == n]:
            ids = edge_set.patches
            reproj, valid = self._reproject(ids, self.backend.depths(ids), pose)
            moved = np.linalg.norm(reproj - edge_set.guesses, axis=1)
            if np.max(moved) > threshold:
                guesses = np.where(
                    (valid & self._inside(reproj))[:, None], reproj, edge_set.guesses
                )
                requests.append((edge_set.host, n, ids, guesses))
        t = time.perf_counter()
        self._measure_edges(requests)
        self.stats.timings["flow"] += time.perf_counter() - t
        return bool(requests)

    def _manage_keyframes(self) -> None:
        """DPVO's rule: drop the frame whose neighbours moved less than the threshold."""
        frames = self.segment_frames
        if len(frames) < 6:
            return
        i, k, j = frames[-5], frames[-4], frames[-3]
        if k == self._segment_head:
            return
        motion = 0.5 * (self._motion(i, j) + self._motion(j, i))
        if motion >= self.cfg["keyframe_threshold"]:
            return
        relative = invert_pose(self.backend.pose(i)) @ self.backend.pose(k)
        for edge_set in self.graph.remove_frame(k):
            self.backend.remove(edge_set.name)
            self._window_edges.pop(edge_set.name, None)
        self.images.pop(k, None)
        self._sharpness_of.pop(k, None)
        self._rgb.pop(k, None)
        anchor = gtsam.PriorFactorPose3(
            X(k), gtsam.Pose3(self.backend.pose(k)), gtsam.noiseModel.Isotropic.Sigma(6, 1.0)
        )
        self.backend.set_batch(f"anchor{k}", BatchKind.PRIOR, [anchor])
        for record in reversed(self.records):  # k and the lost frames that followed it
            if record.frame == k:
                record.reference, record.relative = i, relative
                break
            if record.reference == k:
                record.reference, record.relative = i, relative @ record.relative

    def _motion(self, a: int, b: int) -> float:
        """Mean pixel motion of frame ``a``'s patches reprojected into frame ``b``, DPVO's blend
        of the whole motion and the motion of the translation alone (``keyframe_rotation_weight``
        the share of the whole: a rotation adds no parallax, so it counts less)."""
        ids = self.graph.patches_of(a)
        if len(ids) == 0:
            return np.inf
        depth, pose_a, pose_b = self.backend.depths(ids), self.backend.pose(a), self.backend.pose(b)
        full, valid = self._reproject(ids, depth, pose_b)
        # b's camera turned back to a's orientation, at the same relative translation
        turned = pose_b.copy()
        turned[:3, :3] = pose_a[:3, :3]
        turned[:3, 3] = pose_a[:3, 3] - pose_a[:3, :3] @ pose_b[:3, :3].T @ (
            pose_a[:3, 3] - pose_b[:3, 3]
        )
        shifted, valid_t = self._reproject(ids, depth, turned)
        valid &= valid_t
        if not valid.any():
            return np.inf
        centres = self.graph.centre[ids][valid]
        weight = self.cfg["keyframe_rotation_weight"]
        whole = np.linalg.norm(full[valid] - centres, axis=1)
        translation = np.linalg.norm(shifted[valid] - centres, axis=1)
        return float(np.mean(weight * whole + (1 - weight) * translation))

    def _freeze_old_batches(self) -> None:
        window = set(self.graph.frames[-self.cfg["optimization_window"] :])
        leaving = [n for n in self._window_edges if self.graph.edges[n].target not in window]
        self.backend.freeze(leaving)
        for name in leaving:
            del self._window_edges[name]
        keep = set(self.graph.frames[-self.cfg["patch_lifetime"] - 1 :])
        for frame in [f for f in self.images if f not in keep]:
            del self.images[frame]
            self._sharpness_of.pop(frame, None)

    # helpers ----------------------------------------------------------------------------------
    def _pair_edges(self, ids: np.ndarray, targets: np.ndarray, weights: np.ndarray) -> PairEdges:
        """The measurements of edges from patches ``ids`` (one host) to their flow targets."""
        return PairEdges(
            self.calib,
            self.backend.slots(ids),
            self.graph.centre[ids],
            targets,
            weights,
            self.huber,
        )

    def _host_poses(self, ids: np.ndarray) -> np.ndarray:
        """Camera-to-world poses (n, 4, 4) of the host frames of patches ``ids``."""
        hosts, index = np.unique(self.graph.host[ids], return_inverse=True)
        if len(hosts) == 0:
            return np.zeros((0, 4, 4))
        return self.backend.poses(hosts)[index.reshape(-1)]

    def _reproject(self, ids: np.ndarray, depth: np.ndarray, target_pose: np.ndarray):
        host_poses = self._host_poses(ids)
        targets = np.broadcast_to(target_pose, host_poses.shape)
        return reproject(host_poses, targets, self.graph.centre[ids], depth, self.calib)

    def _world_points(self, ids: np.ndarray, depth: np.ndarray) -> np.ndarray:
        cam = bearings(self.calib, self.graph.centre[ids]) / np.maximum(depth, 1e-6)[:, None]
        poses = self._host_poses(ids)
        return np.einsum("nij,nj->ni", poses[:, :3, :3], cam) + poses[:, :3, 3]

    def _inside(self, pixels: np.ndarray, margin: float = 4.0) -> np.ndarray:
        w, h = self.intrinsics.width, self.intrinsics.height
        return (
            (pixels[:, 0] >= margin)
            & (pixels[:, 0] <= w - 1 - margin)
            & (pixels[:, 1] >= margin)
            & (pixels[:, 1] <= h - 1 - margin)
        )

    @staticmethod
    def _colours(image: np.ndarray, centres: np.ndarray) -> np.ndarray:
        xy = np.round(centres).astype(int)
        xy[:, 0] = np.clip(xy[:, 0], 0, image.shape[1] - 1)
        xy[:, 1] = np.clip(xy[:, 1], 0, image.shape[0] - 1)
        return (
            image[xy[:, 1], xy[:, 0]]
            if image.ndim == 3
            else np.repeat(image[xy[:, 1], xy[:, 0], None], 3, 1)
        )
