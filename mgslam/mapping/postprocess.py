"""Refining a finished run's map from its keyframes and optimized poses (``mgslam map``).

The paper reports its maps after post-processing; this is that step as a command. The map
starts from the run's ``map.ply`` (or, where the run had mapping off, is seeded from the
keyframes' patches in ``graph.npz``), the keyframe images are read again from the run's input,
and the mapper's final refinement runs for a budget in steps or minutes, its exposures, pose
corrections and density control included. A few frames between keyframes are held out and
rendered every so often (at 1/2 resolution) to show whether the map generalizes.
"""

from __future__ import annotations

import csv
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from mgslam.atomic import atomic_open, write_json
from mgslam.config import load_config
from mgslam.errors import MgslamError
from mgslam.mapping.cameras import nearest_index
from mgslam.mapping.evaluation import input_intrinsics, read_run_summary
from mgslam.mapping.gaussians import GaussianMap
from mgslam.mapping.losses import psnr
from mgslam.mapping.mapper import Mapper
from mgslam.mapping.outputs import (
    MAP_NAME,
    REFINED_KEYFRAMES_NAME,
    read_exposures,
    read_refined_keyframes,
    write_map_outputs,
)
from mgslam.mapping.ply import read_ply
from mgslam.mapping.views import render_snapshot, scaled_intrinsics
from mgslam.trajectory import Trajectory, read_tum

CURVE_CSV = "map_refinement.csv"
CURVE_PNG = "map_refinement.png"
HELD_OUT_DOWNSCALE = 2


@dataclass
class HeldOut:
    """Frames between keyframes, rendered to watch the map generalize."""

    timestamps: list[float]
    poses: list[np.ndarray]  # the tracker's camera-to-world poses
    images: list[torch.Tensor]  # (H, W, 3) float at 1/HELD_OUT_DOWNSCALE

    def __len__(self) -> int:
        return len(self.timestamps)


@dataclass
class Curve:
    rows: list[tuple[int, float, float, float | None]] = field(default_factory=list)

    def add(self, step: int, seconds: float, loss: float, held_out: float | None) -> None:
        self.rows.append((step, seconds, loss, held_out))


def _read_summary(root: Path) -> dict[str, Any]:
    if not root.is_dir():
        raise MgslamError("no such run folder", root)
    summary = read_run_summary(root)
    for name in ("keyframes.tum", "trajectory.tum"):
        if not (root / name).is_file():
            raise MgslamError(f"incomplete run: no {name}", root)
    return summary


def frames_by_time(source: dict[str, Any], stamps: np.ndarray) -> Iterator[tuple[float, Any]]:
    """(timestamp, Frame) of the run's input frames whose times are in ``stamps``."""
    from mgslam.data.base import select_frames
    from mgslam.data.detect import reopen_input

    reader = reopen_input(source)
    wanted = np.sort(np.asarray(stamps, dtype=np.float64))
    if len(wanted) == 0:
        return
    for frame in select_frames(
        reader, int(source.get("stride", 1)), int(source.get("max_frames", 0))
    ):
        j = nearest_index(wanted, frame.timestamp)
        if abs(wanted[j] - frame.timestamp) <= 1e-4:
            yield float(wanted[j]), frame


class MapRefinement:
    """A finished run's map made ready for more refinement (see the module docstring)."""

    def __init__(
        self,
        run_dir: str | Path,
        overrides: dict[str, Any] | None = None,
        device: str = "cpu",
        held_out: int = 8,
    ):
        self.root = Path(run_dir)
        self.summary = _read_summary(self.root)
        source = self.summary["input"]
        config = self.summary.get("config") or {}
        cfg = dict(load_config()["mapping"])  # keys newer than the run take their defaults
        cfg.update(config.get("mapping", {}))
        cfg.update(overrides or {})
        # the run's final refinement schedule, for a map whose optimizer state is gone
        cfg["final_lr_start"], cfg["final_lr_end"] = cfg["refine_lr_start"], cfg["refine_lr_end"]
        self.intr = input_intrinsics(source)
        seed = int(config.get("run", {}).get("seed", 0))
        self.mapper = Mapper(cfg, self.intr, threaded=False, seed=seed, device=device)
        self.keyframes = read_tum(self.root / "keyframes.tum")
        if len(self.keyframes) == 0:
            raise MgslamError("the run has no keyframes to refine a map from", self.root)
        self.from_scratch = not (self.root / MAP_NAME).is_file()
        trajectory = read_tum(self.root / "trajectory.tum")
        held = self._held_out_frames(trajectory, held_out)
        stamps = np.concatenate([self.keyframes.timestamps, trajectory.timestamps[held]])
        images = dict(frames_by_time(source, stamps))  # one pass over the input
        self._load_views(images, source)
        self.held_out = self._held_out(trajectory, held, images)
        self.curve = Curve()

    # set-up -----------------------------------------------------------------------------------
    def _load_views(self, images: dict[float, Any], source: dict[str, Any]) -> None:
        kf_stamps = self.keyframes.timestamps
        patches = self._patches()
        missing = [t for t in kf_stamps if float(t) not in images]
        if missing:
            raise MgslamError(
                f"{len(missing)} keyframe images missing from the input (first t={missing[0]:.6f})",
                source.get("path"),
            )
        mapper = self.mapper
        for i, (t, pose) in enumerate(zip(kf_stamps, self.keyframes.poses, strict=True)):
            frame = images[float(t)]
            centres, inv_depths = patches.get(round(float(t), 6), (np.zeros((0, 2)), np.zeros(0)))
            mapper.add_view(
                i, float(t), frame.image, centres, inv_depths, pose, seed=self.from_scratch
            )
        if not self.from_scratch:
            self._load_ply()
        if mapper.scene_depth is None:
            mapper.set_scene_depth(self._map_depth())
        self._load_cameras()
        if len(mapper.map) == 0:
            raise MgslamError("no Gaussians to refine (no map.ply, no patches)", self.root)

    def _patches(self) -> dict[float, tuple[np.ndarray, np.ndarray]]:
        """Each keyframe's patch centres and inverse depths from ``graph.npz``, by time."""
        path = self.root / "graph.npz"
        if not path.is_file():
            if self.from_scratch:
                raise MgslamError("no map.ply and no graph.npz to seed a map from", self.root)
            return {}
        try:
            g = np.load(path, allow_pickle=False)
            frames, stamps = g["frames"], g["frame_timestamp"]
            host, centre, inv = g["patch_host"], g["patch_centre"], g["patch_inv_depth"]
        except (OSError, ValueError, KeyError) as exc:
            raise MgslamError(f"unreadable factor graph: {exc}", path) from None
        out = {}
        for frame, t in zip(frames, stamps, strict=True):
            sel = host == frame
            out[round(float(t), 6)] = (centre[sel], inv[sel])
        return out

    def _load_ply(self) -> None:
        p = read_ply(self.root / MAP_NAME)
        gmap: GaussianMap = self.mapper.map
        gmap.add_raw(
            {k: torch.as_tensor(v, dtype=torch.float32) for k, v in p.items()},
            anchor=-1,
        )

    def _map_depth(self) -> float:
        """Median depth of the map's Gaussians in front of the first keyframe."""
        means = self.mapper.map.params["means"].detach().cpu().numpy().astype(np.float64)
        pose = self.keyframes.poses[0]
        z = ((means - pose[:3, 3]) @ pose[:3, :3])[:, 2]
        z = z[z > 0]
        return float(np.median(z)) if len(z) else 1.0

    def _load_cameras(self) -> None:
        """Start from an earlier refinement's exposures and pose corrections where present."""
        cams = self.mapper.cameras
        n = len(self.keyframes)
        refined = read_refined_keyframes(self.root, n) if cams.refine_poses else None
        if refined is not None:
            for i, (r, k) in enumerate(zip(refined, self.keyframes.poses, strict=True)):
                cams.set_correction(i, np.linalg.inv(r) @ k)
        exposures = read_exposures(self.root, n) if cams.exposure_mode != "none" else None
        if exposures is not None:
            for i, (gain, bias) in enumerate(zip(*exposures, strict=True)):
                cams.set_exposure(i, gain, bias)

    def _held_out_frames(self, trajectory: Trajectory, count: int) -> list[int]:
        """Up to ``count`` trajectory indices of frames between keyframes, spread evenly."""
        kf = self.keyframes.timestamps
        others = [i for i, t in enumerate(trajectory.timestamps) if np.abs(kf - t).min() > 1e-4]
        if count <= 0 or not others:
            return []
        return [others[int(j)] for j in np.unique(np.linspace(0, len(others) - 1, count).round())]

    def _held_out(
        self, trajectory: Trajectory, pick: list[int], images: dict[float, Any]
    ) -> HeldOut:
        """The picked frames at 1/HELD_OUT_DOWNSCALE (those the input still has)."""
        small = scaled_intrinsics(self.intr, HELD_OUT_DOWNSCALE)
        out = HeldOut([], [], [])
        for i in pick:
            t = float(trajectory.timestamps[i])
            if t not in images:
                continue
            image = images[t].image
            img = cv2.resize(image, (small.width, small.height), interpolation=cv2.INTER_AREA)
            out.timestamps.append(t)
            out.poses.append(trajectory.poses[i])
            out.images.append(torch.as_tensor(img, dtype=torch.float32) / 255.0)
        return out

    # refinement -------------------------------------------------------------------------------
    def held_out_psnr(self) -> float | None:
        """Mean PSNR of the held-out frames (nearest keyframe's exposure and pose correction)."""
        if not len(self.held_out):
            return None
        mapper = self.mapper
        snap = mapper.snapshot()
        small = scaled_intrinsics(self.intr, HELD_OUT_DOWNSCALE)
        refined = mapper.refined_poses()
        kf_stamps = self.keyframes.timestamps
        corrections = [refined[i] @ np.linalg.inv(p) for i, p in enumerate(self.keyframes.poses)]
        values = []
        for t, pose, image in zip(
            self.held_out.timestamps, self.held_out.poses, self.held_out.images, strict=True
        ):
            k = nearest_index(kf_stamps, t)
            out = render_snapshot(snap, corrections[k] @ pose, small, mapper.background)
            with torch.no_grad():
                rgb = mapper.cameras.expose(out.rgb, k)
            values.append(psnr(rgb.clamp(0, 1), image))
        return float(np.mean(values))

    def run(
        self, steps: int = 0, seconds: float = 0.0, progress: bool = False, checks: int = 10
    ) -> None:
        """Refine for ``steps`` steps or ``seconds`` of wall time, checking the held-out frames
        about ``checks`` times."""
        start = time.perf_counter()
        every_s = seconds / checks if seconds > 0 else 0.0
        every_steps = max(steps // checks, 1) if steps > 0 else 0
        state = {"next_s": every_s}
        self.curve.add(0, 0.0, float("nan"), self.held_out_psnr())

        def on_step(mapper: Mapper, step: int, loss: float) -> None:
            elapsed = time.perf_counter() - start
            due = (every_steps and step % every_steps == 0) or (
                every_s and elapsed >= state["next_s"]
            )
            value = None
            if due:
                state["next_s"] += every_s
                value = self.held_out_psnr()
            self.curve.add(step, elapsed, loss, value)

        self.mapper.refine(steps, seconds, progress=progress, on_step=on_step)
        last = self.curve.rows[-1]
        if last[3] is None:
            self.curve.rows[-1] = (*last[:3], self.held_out_psnr())

    # outputs ----------------------------------------------------------------------------------
    def write(self) -> dict[str, Any]:
        """map.ply, refined keyframes, exposures, the curve (CSV and plot) and the summary's
        ``map_refinement`` entry, each atomically."""
        written = write_map_outputs(self.mapper, self.root)
        with atomic_open(self.root / CURVE_CSV) as handle:
            writer = csv.writer(handle)
            writer.writerow(["step", "seconds", "loss", f"held_out_psnr_1/{HELD_OUT_DOWNSCALE}"])
            for step, secs, loss, value in self.curve.rows:
                writer.writerow(
                    [step, f"{secs:.3f}", f"{loss:.6f}", "" if value is None else f"{value:.3f}"]
                )
        plot_curve(self.curve, self.root / CURVE_PNG)
        stats = self.mapper.summary()
        checks = [r[3] for r in self.curve.rows if r[3] is not None]
        record = {
            "steps": stats["final_steps"],
            "seconds": round(stats["final_s"], 2),
            "from_scratch": self.from_scratch,
            "gaussians": stats["gaussians"],
            "density": stats["density"],
            "held_out_frames": len(self.held_out),
            "held_out_psnr_before": checks[0] if checks else None,
            "held_out_psnr_after": checks[-1] if checks else None,
            "keyframe_psnr": stats["keyframe_psnr"],
            "outputs": sorted([*written.values(), CURVE_CSV, CURVE_PNG]),
        }
        ate = refined_keyframe_ate(self.summary, self.root)
        if ate is not None:
            record["keyframe_ate"] = ate
        self.summary["map_refinement"] = record
        write_json(self.root / "summary.json", self.summary)
        return record


def refined_keyframe_ate(summary: dict[str, Any], root: Path) -> dict[str, float] | None:
    """ATE RMSE (Sim(3), metres) of the tracker's keyframes and of the map-refined ones."""
    from mgslam.data.detect import reopen_input
    from mgslam.eval.metrics import ate

    refined_path = root / REFINED_KEYFRAMES_NAME
    if not refined_path.is_file():
        return None
    try:
        gt = reopen_input(summary["input"], with_gt=True).ground_truth()
    except MgslamError:
        return None
    if gt is None:
        return None
    out = {}
    for name, path in (("tracker_m", root / "keyframes.tum"), ("refined_m", refined_path)):
        try:
            out[name] = float(ate(gt, read_tum(path), "sim3", 0.02).rmse)
        except MgslamError:
            return None
    return out


def plot_curve(curve: Curve, path: Path) -> None:
    """Held-out PSNR over the refinement's steps, as a PNG (atomically)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = [(r[0], r[3]) for r in curve.rows if r[3] is not None]
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    if pts:
        ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o")
    ax.set_xlabel("refinement step")
    ax.set_ylabel(f"held-out PSNR (dB, 1/{HELD_OUT_DOWNSCALE} resolution)")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_open(path, "wb") as handle:
        fig.savefig(handle, format="png")
    plt.close(fig)
