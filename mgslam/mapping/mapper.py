"""The mapper: Gaussians from each confirmed keyframe, sliding-window training, final refinement.

It runs beside tracking in a worker thread: the tracker's keyframe listener only copies what the
mapper needs (image, patch centres and inverse depths, the backend's current keyframe poses)
into a queue, so tracking never waits for training. When the worker falls behind it adds every
queued keyframe and trains once on the newest window; the keyframes still queued when tracking
ends are only added (the final refinement trains them). Poses always come from the backend; a
keyframe whose estimate changed (a loop closure) carries its Gaussians along.

``mode`` ``paper`` makes Gaussians from the keyframes' patches only (the paper: no
densification); ``dense`` adds grid seeds where the map renders badly. Every tensor lives on
``device`` (``run.device``; the rasterizer takes gsplat's CUDA path for CUDA tensors).

Time on a CPU is the limit (each step renders once), so window training renders at
1/``train_downscale`` resolution and the final refinement has a budget in seconds: random
keyframes at 1/``final_downscale`` resolution first, full resolution for its last
``final_fine_fraction`` (coarse to fine), its learning rates decaying exponentially from
``final_lr_start`` to ``final_lr_end`` times the configured ones (additions to the paper, which
only says "several iterations").
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import torch

from mgslam.camera import Intrinsics
from mgslam.device import torch_threads
from mgslam.mapping.budget import Budget
from mgslam.mapping.cameras import CameraParams
from mgslam.mapping.density import DensityConfig, DensityControl
from mgslam.mapping.gaussians import GaussianMap, MapSnapshot
from mgslam.mapping.rasterizer import RenderOutput
from mgslam.mapping.seeding import grid_seeds, patch_gaussians, window_depth_samples
from mgslam.mapping.training import MapTraining
from mgslam.mapping.views import View, covisible_share, render_snapshot, scaled_intrinsics

SPLATAM_LRS = ("lr_means", "lr_quats", "lr_scales", "lr_opacity", "lr_colours")


@dataclass
class _Job:
    frame: int
    timestamp: float
    image: np.ndarray  # RGB uint8
    centres: np.ndarray  # (n, 2) patch centres
    inv_depths: np.ndarray  # (n,)
    poses: dict[int, np.ndarray]  # current estimates of every keyframe so far, this one included


@dataclass
class MapperStats:
    keyframes: int = 0
    gaussians: int = 0
    patch_gaussians: int = 0
    seed_gaussians: int = 0
    pruned: int = 0
    window_updates: int = 0
    window_steps: int = 0
    merged_jobs: int = 0
    moved_by_pose_updates: int = 0
    max_queue: int = 0
    busy_s: float = 0.0
    final_s: float = 0.0
    final_steps: int = 0
    keyframe_psnr: float | None = None
    mapping_keyframes: int = 0
    extra: dict[str, Any] = field(default_factory=dict)


class Mapper(MapTraining):
    """Builds and trains the Gaussian map from confirmed keyframes (see module docstring)."""

    def __init__(
        self,
        config: Mapping[str, Any],
        intrinsics: Intrinsics,
        threaded: bool = True,
        seed: int = 0,
        device: torch.device | str = "cpu",
    ):
        self.cfg = dict(config)
        self.intr = intrinsics
        self.rng = np.random.default_rng(seed)
        self.device = torch.device(device)
        self.map = GaussianMap({}, device=self.device)
        self.views: list[View] = []
        self.poses: dict[int, np.ndarray] = {}
        self.scene_depth: float | None = None
        self.stats = MapperStats()
        self.background = torch.zeros(3, device=self.device)
        c = self.cfg
        self.cameras = CameraParams(
            exposure=str(c["exposure"]),
            refine_poses=bool(c["refine_poses"]),
            lr_exposure=float(c["lr_exposure"]),
            lr_rotation=float(c["lr_rotation"]),
            lr_translation=float(c["lr_translation"]),
            device=self.device,
        )
        self.density = DensityControl(
            DensityConfig(
                grad_threshold=float(c["densify_grad"]),
                clone_scale=float(c["clone_scale"]),
                max_scale=float(c["prune_scale"]),
                max_anisotropy=float(c["max_anisotropy"]),
                min_opacity=float(c["prune_opacity"]),
                cap=int(c["max_gaussians"]),
            ),
            torch.Generator().manual_seed(seed),
        )
        self._lock = threading.Lock()
        self._queue: queue.Queue[_Job | None] = queue.Queue()
        self._error: BaseException | None = None
        self._submitted: list[int] = []  # keyframes handed over (touched by the caller only)
        self._thread: threading.Thread | None = None
        self.halt = threading.Event()  # set on an interrupt: training stops, the map as it is
        if threaded:
            self._thread = threading.Thread(target=self._worker, name="mapper", daemon=True)
            self._thread.start()

    # input ------------------------------------------------------------------------------------
    def listener(self, tracker: Any, keyframe: Any) -> None:
        """A tracker keyframe listener: copy what the mapper needs and return at once."""
        ids = np.asarray(keyframe.patches, dtype=np.int64)
        self._submitted.append(keyframe.frame)
        frames = sorted(set(self._submitted) & set(tracker.graph.frames))
        self.submit(
            keyframe.frame,
            keyframe.timestamp,
            keyframe.image,
            tracker.graph.centre[ids].copy(),
            tracker.backend.depths(ids),
            tracker.keyframe_poses(frames),
        )

    def submit(
        self,
        frame: int,
        timestamp: float,
        image: np.ndarray,
        centres: np.ndarray,
        inv_depths: np.ndarray,
        poses: Mapping[int, np.ndarray],
    ) -> None:
        """Queue a keyframe (``poses``: current camera-to-world estimates, this one included)."""
        self._raise_worker_error()
        job = _Job(
            frame,
            timestamp,
            np.asarray(image),
            np.asarray(centres, dtype=np.float64),
            np.asarray(inv_depths, dtype=np.float64),
            {k: np.asarray(v) for k, v in poses.items()},
        )
        if self._thread is None:
            self._process([job])
        else:
            self._queue.put(job)
            self.stats.max_queue = max(self.stats.max_queue, self._queue.qsize())

    def add_view(
        self,
        frame: int,
        timestamp: float,
        image: np.ndarray,
        centres: np.ndarray,
        inv_depths: np.ndarray,
        pose: np.ndarray,
        seed: bool = True,
    ) -> None:
        """Add a keyframe directly (no worker, no training): with ``seed`` its Gaussians as a
        tracked keyframe would make them, else only the view to train on."""
        job = _Job(frame, timestamp, np.asarray(image), centres, inv_depths, {frame: pose})
        if seed:
            self._update_poses(job.poses)
            self._add_keyframe(job)
            return
        self.poses[frame] = np.asarray(pose, dtype=np.float64)
        ok = np.isfinite(inv_depths) & (inv_depths > 1e-6)
        if self.scene_depth is None and ok.any():
            self.set_scene_depth(float(np.median(1.0 / inv_depths[ok])))
        self.views.append(
            View(frame, timestamp, self._images(job.image), centres[ok], 1.0 / inv_depths[ok])
        )
        self.cameras.add(frame, timestamp)

    def set_scene_depth(self, depth: float) -> None:
        """The median scene depth that scales learning rates and thresholds."""
        self.scene_depth = float(depth)
        self.cameras.unit = self.scene_depth
        self._set_learning_rates()

    def finish(self, poses: Mapping[int, np.ndarray] | None = None, progress: bool = False) -> None:
        """Wait for the queue, take the final poses, refine over all keyframes, prune."""
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join()
            self._thread = None
        self._raise_worker_error()
        if poses:
            self._update_poses(poses)
        self.refine(
            int(self.cfg["final_iterations"]),
            float(self.cfg.get("final_seconds", 0.0)),
            progress=progress,
        )

    # rendering --------------------------------------------------------------------------------
    def snapshot(self) -> MapSnapshot:
        with self._lock:
            return self.map.snapshot()

    def render(self, pose: np.ndarray, downscale: int = 1) -> RenderOutput | None:
        """Render the current map at ``pose`` (thread-safe); None while the map is empty."""
        snap = self.snapshot()
        if len(snap) == 0:
            return None
        intr = scaled_intrinsics(self.intr, downscale)
        with torch_threads(self._threads()):  # the tracker's thread (render-guided sampler)
            return render_snapshot(snap, pose, intr, self.background)

    def render_rgb(self, pose: np.ndarray, downscale: int = 1) -> np.ndarray | None:
        """The rendered RGB (H, W, 3) float in [0, 1] as numpy, for the render-guided sampler."""
        out = self.render(pose, downscale)
        return None if out is None else out.rgb.clamp(0, 1).cpu().numpy()

    def save(self, path: str) -> None:
        with self._lock:
            self.map.save_ply(path)

    def summary(self) -> dict[str, Any]:
        s = self.stats
        s.gaussians = len(self.map)
        s.keyframes = len(self.views)
        s.mapping_keyframes = sum(v.mapping for v in self.views)
        out = {k: v for k, v in s.__dict__.items() if k != "extra"}
        out["density"] = dict(self.density.stats.__dict__)
        out["exposure"] = self.cameras.exposure_mode
        out["refine_poses"] = self.cameras.refine_poses
        out.update(s.extra)
        return out

    def refined_poses(self) -> dict[int, np.ndarray]:
        """Each keyframe's camera-to-world pose with the map's correction applied."""
        return {
            v.frame: self.cameras.refined_pose(v.frame, self.poses[v.frame]) for v in self.views
        }

    # worker -----------------------------------------------------------------------------------
    def _raise_worker_error(self) -> None:
        if self._error is not None:
            error, self._error = self._error, None
            raise RuntimeError(f"mapping failed: {error!r}") from error

    def _worker(self) -> None:
        while True:
            job = self._queue.get()
            jobs = [job]
            while not self._queue.empty() and jobs[-1] is not None:
                jobs.append(self._queue.get())
            stop = jobs[-1] is None
            jobs = [j for j in jobs if j is not None]
            try:
                if jobs:  # the last keyframes: added, trained by the final refinement
                    self._process(jobs, train=not stop)
            except BaseException as exc:  # reported by submit/finish in the caller's thread
                self._error = exc
                return
            if stop:
                return

    def _threads(self, key: str = "threads") -> int:
        """``threads`` (or ``key``) for training on a CPU (0: torch's default; CUDA: not set)."""
        return int(self.cfg.get(key, 0)) if self.device.type == "cpu" else 0

    def _process(self, jobs: list[_Job], train: bool = True) -> None:
        t = time.perf_counter()
        self.stats.merged_jobs += len(jobs) - 1
        with torch_threads(self._threads()):
            for job in jobs:
                self._update_poses(job.poses)
                self._add_keyframe(job)
            if train:
                self._train_window()
        self.stats.busy_s += time.perf_counter() - t

    def _update_poses(self, poses: Mapping[int, np.ndarray]) -> None:
        with self._lock:
            self.stats.moved_by_pose_updates += self.map.follow_poses(self.poses, poses)
        self.poses.update({k: np.asarray(v, dtype=np.float64) for k, v in poses.items()})

    def _resize(self, image: np.ndarray, factor: int) -> torch.Tensor:
        """RGB uint8 image at 1/``factor`` resolution as an (H, W, 3) uint8 tensor."""
        intr = scaled_intrinsics(self.intr, factor)
        img = (
            image
            if factor <= 1
            else cv2.resize(image, (intr.width, intr.height), interpolation=cv2.INTER_AREA)
        )
        return torch.as_tensor(np.ascontiguousarray(img), dtype=torch.uint8, device=self.device)

    def _images(self, image: np.ndarray) -> dict[int, torch.Tensor]:
        c = self.cfg
        factors = {1, int(c["train_downscale"]), int(c["final_downscale"]), self._seed_factor()}
        return {f: self._resize(image, f) for f in factors}

    def _add_keyframe(self, job: _Job) -> None:
        pose = self.poses[job.frame]
        ok = np.isfinite(job.inv_depths) & (job.inv_depths > 1e-6)
        if self.scene_depth is None and ok.any():
            self.scene_depth = float(np.median(1.0 / job.inv_depths[ok]))
            self._set_learning_rates()
        view = View(
            job.frame,
            job.timestamp,
            self._images(job.image),
            job.centres[ok],
            1.0 / job.inv_depths[ok],
        )
        view.mapping = self._is_mapping_keyframe(view, pose)
        self.cameras.add(job.frame, job.timestamp)
        self.cameras.unit = self.scene_depth or 1.0
        if view.mapping:
            means, scales, colours = patch_gaussians(
                job.centres, job.inv_depths, pose, self.intr, job.image
            )
            seeds = self._grid_seeds(job, view, pose)
            with self._lock:
                self.map.add(means, scales, colours, job.frame)
                self.map.add(*seeds, job.frame)
            self.stats.patch_gaussians += len(means)
            self.stats.seed_gaussians += len(seeds[0])
        self.views.append(view)

    def _mapping_views(self) -> list[View]:
        return [v for v in self.views if v.mapping]

    def _is_mapping_keyframe(self, view: View, pose: np.ndarray) -> bool:
        """A keyframe the map learns from in its window: one that sees enough the last mapping
        keyframe did not (its patches' share inside this view below ``keyframe_overlap``), or
        moved more than ``keyframe_translation`` x the scene depth from it."""
        overlap_max = float(self.cfg["keyframe_overlap"])
        mapping = self._mapping_views()
        if not mapping or overlap_max >= 1.0:
            return True
        last = mapping[-1]
        last_pose = self.poses[last.frame]
        moved = np.linalg.norm(pose[:3, 3] - last_pose[:3, 3])
        if moved > float(self.cfg["keyframe_translation"]) * (self.scene_depth or 1.0):
            return True
        share = covisible_share(last.patch_xy, last.patch_depth, last_pose, pose, self.intr)
        return share < overlap_max

    def _grid_seeds(self, job: _Job, view: View, pose: np.ndarray) -> tuple:
        stride, window = int(self.cfg["seed_stride"]), int(self.cfg["window"])
        empty = (torch.zeros(0, 3),) * 3
        if stride <= 0 or self.cfg.get("mode", "dense") == "paper":
            return empty
        h, w = self.intr.height, self.intr.width
        wanted = np.ones((h, w), dtype=bool)
        if len(self.map):
            # where the map renders badly, judged at a coarse resolution (one render a keyframe)
            f = self._seed_factor()
            intr = scaled_intrinsics(self.intr, f)
            out = render_snapshot(self.snapshot(), pose, intr, self.background)
            err = (self.cameras.expose(out.rgb, view.frame) - view.image(f)).abs().mean(-1)
            bad = (out.alpha < self.cfg["seed_alpha"]) | (err > self.cfg["seed_error"])
            bad = bad.cpu().numpy()
            rows = np.minimum(np.arange(h) // f, bad.shape[0] - 1)
            cols = np.minimum(np.arange(w) // f, bad.shape[1] - 1)
            wanted = bad[rows[:, None], cols[None, :]]
        others = [
            (v.patch_xy, v.patch_depth, self.poses[v.frame])
            for v in self._mapping_views()[-window:]
        ]
        xy, depth = window_depth_samples(view.patch_xy, view.patch_depth, pose, others, self.intr)
        ratio = float(self.cfg.get("seed_depth_ratio", 0.0))
        return grid_seeds(job.image, pose, self.intr, xy, depth, wanted, stride, ratio)

    def _seed_factor(self) -> int:
        return int(self.cfg.get("seed_downscale", self.cfg["train_downscale"]))

    def _set_learning_rates(self) -> None:
        c = self.cfg
        self.map.lrs = {
            "means": c["lr_means"] * (self.scene_depth or 1.0),  # relative to the scene depth
            "quats": c["lr_quats"],
            "log_scales": c["lr_scales"],
            "opacity_logits": c["lr_opacity"],
            "colours": c["lr_colours"],
        }

    # training ---------------------------------------------------------------------------------
    def _train_window(self) -> None:
        window = self._mapping_views()[-int(self.cfg["window"]) :]
        steps = int(self.cfg["iterations"])
        if not window or steps <= 0:
            return
        self._optimize(window, int(self.cfg["train_downscale"]), Budget(steps).phase(1.0))
        self.stats.window_updates += 1
        self.stats.window_steps += steps
