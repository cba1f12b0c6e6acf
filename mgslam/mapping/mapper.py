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
import sys
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import torch
from tqdm import tqdm

from mgslam.camera import Intrinsics
from mgslam.device import torch_threads
from mgslam.mapping.gaussians import GaussianMap, MapSnapshot
from mgslam.mapping.losses import photometric_loss, psnr, scale_penalty
from mgslam.mapping.rasterizer import RenderOutput, render
from mgslam.mapping.seeding import grid_seeds, patch_gaussians, window_depth_samples

SPLATAM_LRS = ("lr_means", "lr_quats", "lr_scales", "lr_opacity", "lr_colours")


def scaled_intrinsics(intr: Intrinsics, factor: int) -> Intrinsics:
    """Intrinsics of the image downscaled by an integer ``factor`` (1: unchanged)."""
    if factor <= 1:
        return intr
    return intr.resized(intr.width // factor, intr.height // factor)


def view_matrix(pose: np.ndarray, device: torch.device | str = "cpu") -> torch.Tensor:
    """World-to-camera 4x4 of a camera-to-world pose."""
    inv = np.linalg.inv(np.asarray(pose, dtype=np.float64))
    return torch.as_tensor(inv, dtype=torch.float32, device=device)


def render_snapshot(
    snap: MapSnapshot, pose: np.ndarray, intr: Intrinsics, background: torch.Tensor | None = None
) -> RenderOutput:
    """Render a map snapshot at camera-to-world ``pose`` (no gradients), on its device."""
    dev = snap.means.device
    if background is not None:
        background = background.to(dev)
    with torch.no_grad():
        return render(
            snap.means, snap.quats, snap.scales, snap.opacities, snap.colours,
            view_matrix(pose, dev), torch.as_tensor(intr.K, dtype=torch.float32, device=dev),
            intr.width, intr.height, background,
        )  # fmt: skip


@dataclass
class _Job:
    frame: int
    timestamp: float
    image: np.ndarray  # RGB uint8
    centres: np.ndarray  # (n, 2) patch centres
    inv_depths: np.ndarray  # (n,)
    poses: dict[int, np.ndarray]  # current estimates of every keyframe so far, this one included


@dataclass
class _View:
    frame: int
    timestamp: float
    images: dict[int, torch.Tensor]  # downscale factor -> (H, W, 3) float in [0, 1]
    patch_xy: np.ndarray
    patch_depth: np.ndarray  # z-depth of its patches (camera frame)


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
    extra: dict[str, Any] = field(default_factory=dict)


class Mapper:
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
        self.views: list[_View] = []
        self.poses: dict[int, np.ndarray] = {}
        self.scene_depth: float | None = None
        self.stats = MapperStats()
        self.background = torch.zeros(3, device=self.device)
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
        out = {k: v for k, v in s.__dict__.items() if k != "extra"}
        out.update(s.extra)
        return out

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
        """RGB uint8 image at 1/``factor`` resolution as (H, W, 3) float in [0, 1]."""
        intr = scaled_intrinsics(self.intr, factor)
        img = (
            image
            if factor <= 1
            else cv2.resize(image, (intr.width, intr.height), interpolation=cv2.INTER_AREA)
        )
        return torch.as_tensor(img, dtype=torch.float32, device=self.device) / 255.0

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
        view = _View(
            job.frame,
            job.timestamp,
            self._images(job.image),
            job.centres[ok],
            1.0 / job.inv_depths[ok],
        )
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

    def _grid_seeds(self, job: _Job, view: _View, pose: np.ndarray) -> tuple:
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
            err = (out.rgb - view.images[f]).abs().mean(-1)
            bad = (out.alpha < self.cfg["seed_alpha"]) | (err > self.cfg["seed_error"])
            bad = bad.cpu().numpy()
            rows = np.minimum(np.arange(h) // f, bad.shape[0] - 1)
            cols = np.minimum(np.arange(w) // f, bad.shape[1] - 1)
            wanted = bad[rows[:, None], cols[None, :]]
        others = [(v.patch_xy, v.patch_depth, self.poses[v.frame]) for v in self.views[-window:]]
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
        window = self.views[-int(self.cfg["window"]) :]
        steps = int(self.cfg["iterations"])
        if not window or steps <= 0:
            return
        self._optimize(window, steps, int(self.cfg["train_downscale"]))
        self.stats.window_updates += 1
        self.stats.window_steps += steps

    def refine(self, iterations: int, seconds: float = 0.0, progress: bool = False) -> None:
        """Final refinement over random keyframes of the whole map, coarse to fine.

        The budget is ``seconds`` of wall time when positive, else ``iterations`` steps. The
        first ``1 - final_fine_fraction`` of it trains at 1/``final_downscale`` resolution, the
        rest at full resolution. The learning rates decay exponentially over the whole budget, from
        ``final_lr_start`` to ``final_lr_end`` times the configured ones.
        """
        if not self.views or (iterations <= 0 and seconds <= 0):
            return
        t = time.perf_counter()
        fine = float(self.cfg.get("final_fine_fraction", 1.0))
        coarse = int(self.cfg["final_downscale"])
        phases = [(coarse, 1.0 - fine), (1, fine)] if coarse > 1 else [(1, 1.0)]
        bar = tqdm(
            total=round(seconds) if seconds > 0 else iterations,
            desc="map refinement",
            unit="s" if seconds > 0 else "step",
            disable=not progress,
            file=sys.stderr,
        )
        lr_start = float(self.cfg.get("final_lr_start", 1.0))
        ratio = float(self.cfg.get("final_lr_end", 1.0)) / lr_start
        done, spent = 0, 0.0
        with torch_threads(self._threads("final_threads")):  # tracking has ended
            for factor, share in phases:
                if share <= 0:
                    continue
                # this phase's share of the whole budget's exponential decay
                decay = (lr_start * ratio**spent, lr_start * ratio ** (spent + share))
                spent += share
                if seconds > 0:
                    done += self._optimize(self.views, None, factor, bar, seconds * share, decay)
                else:
                    steps = round(iterations * share)
                    done += self._optimize(self.views, steps, factor, bar, decay=decay)
            bar.close()
            self.stats.final_s += time.perf_counter() - t
            self.stats.final_steps += done
            self.stats.keyframe_psnr = self.keyframe_psnr()

    def _optimize(
        self,
        views: list[_View],
        steps: int | None,
        downscale: int,
        bar: Any = None,
        seconds: float | None = None,
        decay: tuple[float, float] = (1.0, 1.0),
    ) -> int:
        """Train on random ``views`` for ``steps`` steps or ``seconds`` of wall time, the learning
        rates times a factor going exponentially from ``decay[0]`` to ``decay[1]`` over them;
        returns the number of steps taken."""
        intr = scaled_intrinsics(self.intr, downscale)
        K = torch.as_tensor(intr.K, dtype=torch.float32, device=self.device)  # noqa: N806
        c = self.cfg
        unit = self.scene_depth or 1.0
        order: list[int] = []
        start = time.perf_counter()
        last = start
        done = 0
        while len(self.map) and (steps is None or done < steps) and not self.halt.is_set():
            if seconds is not None and time.perf_counter() - start >= seconds:
                break
            if not order:
                order = list(self.rng.permutation(len(views)))
            view = views[order.pop()]
            params = self.map.leaves()
            act = self.map.activated(params)
            out = render(
                **act,
                viewmat=view_matrix(self.poses[view.frame], self.device),
                K=K,
                width=intr.width,
                height=intr.height,
                background=self.background,
            )
            loss = photometric_loss(out.rgb, view.images[downscale], c["ssim_weight"])
            loss = loss + c["scale_weight"] * scale_penalty(
                act["scales"], c["scale_threshold"] * unit, unit
            )
            loss.backward()
            progress = (time.perf_counter() - start) / seconds if seconds else done / (steps or 1)
            with self._lock:
                self.map.step(decay[0] * (decay[1] / decay[0]) ** min(progress, 1.0))
            done += 1
            if bar is not None:
                now = time.perf_counter()
                bar.update(now - last if seconds is not None else 1)
                last = now
        with self._lock:
            self.stats.pruned += self.map.prune(c["prune_opacity"])
        return done

    def keyframe_psnr(self, downscale: int = 4, most: int = 8) -> float | None:
        """Mean PSNR of the map rendered at (at most ``most``, evenly spread) keyframes it was
        trained on, at 1/``downscale`` resolution."""
        if not self.views or len(self.map) == 0:
            return None
        snap = self.snapshot()
        intr = scaled_intrinsics(self.intr, downscale)
        pick = np.unique(np.linspace(0, len(self.views) - 1, min(most, len(self.views))).round())
        values = []
        for i in pick.astype(int):
            view = self.views[i]
            image = view.images.get(downscale)
            if image is None:
                image = self._images_at(view, downscale)
            out = render_snapshot(snap, self.poses[view.frame], intr, self.background)
            values.append(psnr(out.rgb.clamp(0, 1), image))
        return float(np.mean(values))

    def _images_at(self, view: _View, factor: int) -> torch.Tensor:
        full = (view.images[1].cpu().numpy() * 255).round().astype(np.uint8)
        return self._resize(full, factor)


MAP_NAME = "map.ply"


def finish_map(
    mapper: Mapper, tracker: Any, out_dir: Any, refine: bool = True, progress: bool = False
) -> dict[str, Any]:
    """End of tracking: final poses, final refinement, ``map.ply``; returns the mapping stats.

    Call after ``tracker.finish()`` (and the loop closer's last optimization).
    """
    from pathlib import Path

    t = time.perf_counter()
    poses = tracker.keyframe_poses(sorted(set(mapper._submitted) & set(tracker.graph.frames)))
    if not refine:
        mapper.cfg["final_iterations"] = 0
        mapper.cfg["final_seconds"] = 0.0
    mapper.finish(poses if tracker.initialized else None, progress=progress)
    stats = mapper.summary()
    stats["finish_s"] = time.perf_counter() - t
    if len(mapper.map):
        mapper.save(str(Path(out_dir) / MAP_NAME))
        stats["map"] = MAP_NAME
    return stats
