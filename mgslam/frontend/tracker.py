"""Monocular patch tracking: the orchestrator of initialization, location, edges and keyframes.

Per frame: predict the pose (damped linear motion), align the live patches coarsely from the
previous frame, refine the pose with PnP (``locator``), measure every patch-to-frame edge with the
patch flow, and hand the weighted reprojection factors to the backend as one batch per (host,
target) pair (``edges``); then drop the frames the keyframe policy finds redundant
(``keyframes``).

A frame PnP cannot locate is lost: it stays out of the graph and keeps the motion model's pose.
After ``relocalize_after`` lost frames in a row the tracker also collects frames for a new
two-view initialization (``initializer``). Whichever succeeds first wins: a frame located against
the old segment resumes it; a new initialization freezes the old segment and starts a new one,
placed where the motion model left the camera and scaled to the old segment's scene depth, under
a gauge prior of its own, until a loop joins it to the older map (``segments``).
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field

import gtsam
import numpy as np

from mgslam.backend.solvers import D, GraphBackend, X
from mgslam.camera import Intrinsics
from mgslam.config import FrontendConfig
from mgslam.data.frame import Frame
from mgslam.factors.batches import BatchKind
from mgslam.factors.gauge import make_distance_factor
from mgslam.frontend.edges import WindowEdges
from mgslam.frontend.flow import to_grey
from mgslam.frontend.flow_types import PatchFlow
from mgslam.frontend.initializer import MIN_POINTS, Initializer, TwoView
from mgslam.frontend.keyframes import Keyframe, KeyframePolicy
from mgslam.frontend.locator import Locator, MotionState, predict_pose
from mgslam.frontend.nonkeyframes import NonKeyframes
from mgslam.frontend.patch_graph import PatchGraph, pixel_colours
from mgslam.frontend.projection import PatchProjector
from mgslam.frontend.records import FrameRecord, frame_trajectory, graph_trajectory, rebase_dropped
from mgslam.frontend.remeasure import Remeasured, remeasure
from mgslam.frontend.sampler import PatchSampler
from mgslam.frontend.segments import SegmentMaps
from mgslam.frontend.window import window_frames
from mgslam.geometry import invert_pose
from mgslam.trajectory import Trajectory

KeyframeListener = Callable[["Tracker", Keyframe], None]


@dataclass
class TrackerStats:
    timings: dict[str, float] = field(default_factory=lambda: defaultdict(float))
    lost: list[int] = field(default_factory=list)
    segments: list[int] = field(default_factory=list)  # the first frame of each segment
    relocated: list[int] = field(default_factory=list)  # frames located by a fallback
    joins: list[list[int]] = field(default_factory=list)  # [first frames] of joined segments
    # per segment: its first frame, the median scene depth (map units) it started at and, for a
    # later segment, the depth of the segment it continues (the two agree by construction)
    segment_depths: list[dict[str, float | int | None]] = field(default_factory=list)


class Tracker:
    """DPVO-style visual odometry whose bundle adjustment is the GTSAM backend; ``frame_rate``
    (Hz) sizes its window and patch lifetime (``mgslam.frontend.window``)."""

    def __init__(
        self,
        config: FrontendConfig,
        intrinsics: Intrinsics,
        backend: GraphBackend,
        flow: PatchFlow,
        sampler: PatchSampler,
        huber: float = 1.5,
        depth_prior_rel: float = 1.0,
        pose_prior_sigma: float = 1e-4,
        scale_prior_sigma: float = 1e-3,
        frame_rate: float | None = None,
    ):
        self.cfg = config
        self.window, self.lifetime = window_frames(config, frame_rate)
        self.intrinsics = intrinsics
        self.calib = intrinsics.vector
        self.backend = backend
        self.sampler = sampler
        self.huber = huber
        self.depth_prior_rel = depth_prior_rel
        self.pose_prior_sigma = pose_prior_sigma
        self.scale_prior_sigma = scale_prior_sigma
        self.graph = PatchGraph()
        self.records: list[FrameRecord] = []
        self.images: dict[int, np.ndarray] = {}
        self.stats = TrackerStats()
        projector = PatchProjector(self.graph, backend, intrinsics)
        self.initializer = Initializer()
        self.locator = Locator(
            self.graph,
            backend,
            projector,
            self.images,
            self.stats.timings,
            intrinsics.K,
            config.coarse_patches,
            config.min_pnp_inliers,
        )
        self.edges = WindowEdges(
            self.graph,
            backend,
            projector,
            flow,
            self.images,
            self.stats.timings,
            huber,
            config.max_edge_rotation,
        )
        thresholds = (config.keyframe_threshold, config.keyframe_rotation_weight)
        self.keyframe_policy = KeyframePolicy(self.graph, backend, projector, *thresholds)
        self.nonkeyframes = NonKeyframes(backend, config.nonkeyframe_iterations)
        self._rgb: dict[int, np.ndarray] = {}  # candidate keyframes' images until confirmed
        self._confirmed: set[int] = set()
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
        self.maps = SegmentMaps(self.stats.segments, self.stats.joins)

    # public -----------------------------------------------------------------------------------
    def process(self, frame: Frame) -> None:
        """Track one frame."""
        grey = to_grey(frame.image)
        if not self.initialized:
            self._initialize_step(frame, grey)
        elif self._track(frame, grey):
            if self.relocalizing:  # located against the old segment: it goes on
                self._mark_lost(self.initializer.frame_indices)
                self.initializer.clear()
                self.relocalizing = False
        else:
            self._lose(frame, grey)

    def finish(self) -> None:
        """End of the sequence: every frame still in the graph becomes a keyframe."""
        if self.relocalizing:  # the frames waiting for a new segment keep the motion model's pose
            self._mark_lost(self.initializer.frame_indices)
        self._confirm_keyframes(everything=True)

    def map_of(self, frame: int) -> int:
        """The map of graph frame ``frame``: the oldest of the segments loops joined to its own."""
        return self.maps.map_of(frame)

    def join_maps(self, frame_a: int, frame_b: int) -> None:
        """Join the maps of two frames whose loop batches (both directions) were just added: the
        younger map loses its gauge prior, and the loop holds it to the older one."""
        self.backend.remove(f"gauge{self.maps.join(frame_a, frame_b)}")

    def remove_loop_edges(self, name: str) -> None:
        self.edges.remove_loop(name)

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
        return self.edges.add_loop(host, target, patch_ids, flow_targets, confidences)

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

    def remeasure_graph(
        self,
        images: Mapping[int, np.ndarray],
        always: Iterable[str] = (),
        budget: int = 6000,
        threshold: float = 1.5,
    ) -> Remeasured:
        """The back-end graph measured anew at the corrected estimate after a loop closure
        (``mgslam.frontend.remeasure``) from grey keyframe ``images``; optimize after it."""
        done = remeasure(self.edges, {**images, **self.images}, always, budget, threshold)
        self.stats.timings["loop_remeasure"] += done.seconds
        return done

    def refine_nonkeyframes(self) -> None:
        """The final pass over the dropped frames' poses (``mgslam.frontend.nonkeyframes``)."""
        seconds = self.nonkeyframes.refine(self.records, self.graph.frames)
        self.stats.timings["final_pass"] += seconds

    def trajectory(self) -> Trajectory:
        """Every processed frame's pose (keyframes from the backend, others relative to them)."""
        return frame_trajectory(self.records, self.backend)

    def keyframe_trajectory(self) -> Trajectory:
        return graph_trajectory(self.records, self.backend)

    @property
    def keyframes(self) -> list[int]:
        return list(self.graph.frames)

    # initialization ---------------------------------------------------------------------------
    def _initialize_step(self, frame: Frame, grey: np.ndarray) -> None:
        """Buffer ``frame`` for the two-view initialization; try it once there is parallax."""
        cfg, init = self.cfg, self.initializer
        reference, relative = self._anchor if self.relocalizing else (None, None)
        self.records.append(
            FrameRecord(frame.timestamp, frame.index, reference, relative, path=frame.path)
        )
        if not init.frames:
            init.start(frame, grey, self.sampler.sample(frame.image, 4 * cfg.patches_per_frame))
            return
        good = init.add(frame, grey)
        waited = len(init.frames) > 4 * cfg.init_frames
        if good.sum() < MIN_POINTS:
            self._restart_initialization(frame, grey)
        elif init.parallax(good) < cfg.init_min_parallax:
            if waited:
                self._restart_initialization(frame, grey)  # still camera: slide the buffer
        elif not self._two_view_init(good) and waited:
            self._restart_initialization(frame, grey)  # no geometry yet: keep waiting

    def _restart_initialization(self, frame: Frame, grey: np.ndarray) -> None:
        """Start over from ``frame``; the buffered frames before it are lost (before the first
        segment they get no pose; later ones keep the motion model's)."""
        lost = {index for index in self.initializer.frame_indices if index != frame.index}
        self._mark_lost(lost)
        drop = {frame.index} if self.relocalizing else lost | {frame.index}
        self.records = [r for r in self.records if r.frame not in drop]
        self.initializer.clear()
        self._initialize_step(frame, grey)

    def _mark_lost(self, frames: Iterable[int]) -> None:
        known = set(self.stats.lost)
        self.stats.lost.extend(f for f in sorted(frames) if f not in known)

    def _close_segment(self) -> None:
        """A new segment starts: freeze the old one and hand its keyframes on."""
        self.edges.freeze_all()
        self.backend.update()
        self._confirm_keyframes(everything=True)
        self.edges.clear_newest()
        self.images.clear()

    def _two_view_init(self, good: np.ndarray) -> bool:
        """Relative pose and patch depths of the first and last buffered frames, from tracks
        ``good``; a new segment starts with them."""
        init, K = self.initializer, self.intrinsics.K
        view = init.geometry(good, K)
        if view is None:
            return False
        first = init.frames[0][0].index
        # patches of the first frame: the best-conditioned inliers, with triangulated depths
        rows, kept = init.choose_patches(good, view, self.cfg.patches_per_frame)
        pose0, gauge, scale = np.eye(4), "gauge", 1.0
        if self.relocalizing:  # continue where the motion model left the camera, at the depth of
            # the old segment's patches, which the new segment's patches take on
            reference, relative = self._anchor
            pose0 = self.backend.pose(reference) @ relative
            scale = self._anchor_depth / float(np.median(view.points[kept, 2]))
            view = view.scaled(scale)
            gauge = f"gauge{first}"
            self._close_segment()
        # intermediate frames: PnP on the triangulated points, kept relative to the first
        for index, pose in init.intermediate_poses(good, view, K):
            record = next(r for r in self.records if r.frame == index)
            record.reference = first
            record.relative = pose if pose is not None else np.eye(4)
        self._start_segment(view, rows, kept, pose0, gauge, scale)
        return True

    def _start_segment(
        self,
        view: TwoView,
        rows: np.ndarray,
        kept: np.ndarray,
        pose0: np.ndarray,
        gauge: str,
        scale: float,
    ) -> None:
        """The first and last buffered frames enter the graph, the first at ``pose0``, with the
        tracks ``rows`` (points ``kept`` of ``view``) as its patches, held by prior ``gauge``."""
        init = self.initializer
        (first_frame, first_grey), (last_frame, last_grey) = init.frames[0], init.frames[-1]
        i0, i1 = first_frame.index, last_frame.index
        for record in self.records[-len(init.frames) :]:
            if record.frame in (i0, i1):
                record.reference = record.relative = None
        centres0 = init.tracks[0][rows]
        inv0 = 1.0 / view.points[kept, 2]
        self.images[i0] = first_grey
        self.images[i1] = last_grey
        self._rgb[i0] = first_frame.image
        self._rgb[i1] = last_frame.image
        self._segment_start = len(self.graph.frames)
        self.graph.frames.extend([i0, i1])
        ids0 = self.graph.add_patches(i0, centres0, pixel_colours(first_frame.image, centres0))
        self.backend.add_pose(i0, pose0)
        self.backend.add_pose(i1, pose0 @ invert_pose(view.relative))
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
        self.edges.measure([(i0, i1, ids0, init.tracks[-1][rows])])
        self._add_frame_patches(last_frame, i1)
        self.backend.update(extra_iterations=2)
        self.initialized, self.relocalizing = True, False
        self.stats.segments.append(i0)
        self._segment_head = i1
        self._lost_run = 0
        init.clear()

    # tracking ---------------------------------------------------------------------------------
    def _track(self, frame: Frame, grey: np.ndarray) -> bool:
        """Locate ``frame`` and add it to the graph; False (and nothing added) if it is lost."""
        cfg, timings = self.cfg, self.stats.timings
        n, frames = frame.index, self.segment_frames
        prev = frames[-1]
        pose_prev = self.backend.pose(prev)
        before = self.backend.pose(frames[-2]) if len(frames) >= 2 else None
        # lost frames since ``prev`` extend the step
        predicted = predict_pose(pose_prev, before, cfg.motion_damping * (1 + self._lost_run))
        hosts = frames[-self.lifetime :]
        motion = MotionState(pose_prev, self._scene_inverse_depth, self._lost_run)
        located = self.locator.locate(grey, frames, hosts, predicted, self.edges.newest, motion)
        if located is None:
            self._anchor = (prev, invert_pose(pose_prev) @ predicted)
            return False
        if located.relocated:
            self.stats.relocated.append(n)
        self._lost_run = 0
        self.images[n] = grey
        self._rgb[n] = frame.image
        self.records.append(FrameRecord(frame.timestamp, n, path=frame.path))
        self.graph.frames.append(n)
        self.backend.add_pose(n, located.pose)
        t = time.perf_counter()
        self.edges.clear_newest()
        self.edges.measure(
            self.edges.forward_requests(n, hosts, located.patches, located.tracks, located.pose)
        )
        timings["flow"] += time.perf_counter() - t
        if self.on_flow_done is not None:
            self.on_flow_done()
        self._add_frame_patches(frame, n)
        t = time.perf_counter()
        self.edges.measure(self.edges.backward_requests(n, self._backward_targets()))
        timings["flow"] += time.perf_counter() - t
        self._optimize(n)
        self._manage_keyframes()
        self._freeze_old_batches()
        self._confirm_keyframes()
        return True

    def _backward_targets(self) -> list[int]:
        """The previous ``backward_frames`` frames of the window (DPVO's backward edges)."""
        count = min(self.cfg.backward_frames, self.window - 1)
        return self.segment_frames[-count - 1 : -1] if count > 0 else []

    def _optimize(self, n: int) -> None:
        """Solve with the new frame ``n``, then Gauss-Newton rounds: re-measure moved edges,
        relinearize what moved, solve."""
        timings = self.stats.timings
        t = time.perf_counter()
        self.backend.update()
        timings["backend"] += time.perf_counter() - t
        for _ in range(self.cfg.iterations - 1):
            changed = self.edges.repredict(n)
            t = time.perf_counter()
            if self.backend.relinearize([BatchKind.WINDOW]) or changed:
                self.backend.update()
            timings["backend"] += time.perf_counter() - t

    def _lose(self, frame: Frame, grey: np.ndarray) -> None:
        """Frame ``frame`` could not be located: it follows the motion model, out of the graph;
        too many in a row also feed a new initialization."""
        self._lost_run += 1
        if self._lost_run >= self.cfg.relocalize_after:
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

    def _add_frame_patches(self, frame: Frame, n: int) -> None:
        """Sample the patches of frame ``n``; inverse depth starts at the recent median."""
        t = time.perf_counter()
        centres = self.sampler.sample(
            frame.image, self.cfg.patches_per_frame, pose=self.backend.pose(n)
        )
        ids = self.graph.add_patches(n, centres, pixel_colours(frame.image, centres))
        values = np.full(len(ids), self._median_inverse_depth(self.segment_frames[-4:-1]))
        self.backend.add_depths(n, ids, values)
        self._add_depth_priors(n, ids, values)
        self.stats.timings["factors"] += time.perf_counter() - t

    def _add_depth_priors(self, frame: int, ids: np.ndarray, values: np.ndarray) -> None:
        noise = gtsam.noiseModel.Diagonal.Sigmas(self.depth_prior_rel * np.asarray(values))
        prior = gtsam.PriorFactorVector(D(frame), np.asarray(values, dtype=np.float64), noise)
        self.backend.set_batch(f"p{frame}", BatchKind.PRIOR, [prior], {"frame": frame})

    # keyframes --------------------------------------------------------------------------------
    def _manage_keyframes(self) -> None:
        """Drop the frame the keyframe policy finds redundant; its pose follows the frame before
        it, held by a weak anchor."""
        redundant = self.keyframe_policy.redundant(self.segment_frames, self._segment_head)
        if redundant is None:
            return
        k, i = redundant
        relative = invert_pose(self.backend.pose(i)) @ self.backend.pose(k)
        self.nonkeyframes.keep(k, self.edges.remove_frame(k))
        self.images.pop(k, None)
        self.locator.forget(k)
        self._rgb.pop(k, None)
        anchor = gtsam.PriorFactorPose3(
            X(k), gtsam.Pose3(self.backend.pose(k)), gtsam.noiseModel.Isotropic.Sigma(6, 1.0)
        )
        self.backend.set_batch(f"anchor{k}", BatchKind.PRIOR, [anchor])
        rebase_dropped(self.records, k, i, relative)

    def _freeze_old_batches(self) -> None:
        self.edges.freeze_outside(set(self.graph.frames[-self.window :]))
        keep = set(self.graph.frames[-self.lifetime - 1 :])
        for frame in [f for f in self.images if f not in keep]:
            del self.images[frame]
            self.locator.forget(frame)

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
