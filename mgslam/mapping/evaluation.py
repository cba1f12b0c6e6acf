"""A finished run's map: load it, render it at the estimated poses, score it against the input.

The run folder holds ``map.ply``, ``trajectory.tum`` (every tracked frame), ``keyframes.tum`` and
``summary.json`` whose ``input`` entry says where the frames are (path, dataset kind, size,
stride, calibration), so the input frames can be read again. Where the mapper refined the
keyframe poses (``keyframes_refined.tum``) and learned their exposures (``exposure.json``), a
frame is rendered at its tracked pose moved by its nearest keyframe's correction and with that
keyframe's exposure.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from mgslam.camera import Intrinsics
from mgslam.errors import MgslamError
from mgslam.mapping.cameras import nearest_index
from mgslam.mapping.gaussians import MapSnapshot
from mgslam.mapping.losses import psnr, ssim
from mgslam.mapping.outputs import MAP_NAME, read_exposures, read_refined_keyframes
from mgslam.mapping.ply import read_ply
from mgslam.mapping.views import render_snapshot
from mgslam.trajectory import Trajectory, read_tum

MATCH_TOLERANCE_S = 1e-4


@dataclass
class MappedRun:
    root: Path
    summary: dict[str, Any]
    snapshot: MapSnapshot
    intrinsics: Intrinsics
    trajectory: Trajectory
    keyframe_stamps: np.ndarray
    corrections: list[np.ndarray]  # per keyframe: map-frame pose correction (refined @ tracked^-1)
    gains: np.ndarray  # (K, 3) per keyframe (ones without exposure.json)
    biases: np.ndarray  # (K, 3)

    @property
    def refined(self) -> bool:
        return any(np.abs(c - np.eye(4)).max() > 0 for c in self.corrections)

    @property
    def exposed(self) -> bool:
        return bool(np.any(self.gains != 1.0) or np.any(self.biases != 0.0))

    def camera_model(self) -> dict[str, str]:
        """How frames are rendered: which pose and which exposure."""
        return {
            "poses": "tracked, moved by the nearest keyframe's map refinement"
            if self.refined
            else "tracked",
            "exposure": "the nearest keyframe's (exposure.json)" if self.exposed else "none",
        }


def read_run_summary(root: Path) -> dict[str, Any]:
    """A run folder's ``summary.json`` with its input record; MgslamError naming what is wrong."""
    summary_path = root / "summary.json"
    if not summary_path.is_file():
        raise MgslamError("not a run folder (no summary.json)", root)
    try:
        summary = json.loads(summary_path.read_text())
    except (OSError, ValueError) as exc:
        raise MgslamError(f"unreadable summary: {exc}", summary_path) from None
    source = summary.get("input") if isinstance(summary, dict) else None
    if not isinstance(source, dict) or not {"intrinsics", "width", "height"} <= set(source):
        raise MgslamError("summary has no input record (run made by an older mgslam)", summary_path)
    return summary


def input_intrinsics(source: dict[str, Any]) -> Intrinsics:
    """The intrinsics of the frames a run tracked, from its summary's input record."""
    fx, fy, cx, cy = (float(v) for v in source["intrinsics"])
    return Intrinsics(fx, fy, cx, cy, int(source["width"]), int(source["height"]))


def load_run(run_dir: str | Path) -> MappedRun:
    """The map, poses and input description of a run folder; MgslamError naming what is missing."""
    root = Path(run_dir)
    summary = read_run_summary(root)
    source = summary["input"]
    ply = root / MAP_NAME
    if not ply.is_file():
        raise MgslamError("no map.ply: the run had mapping off (--no-map) or no keyframes", root)
    p = read_ply(ply)
    quats = torch.as_tensor(p["quats"])
    snap = MapSnapshot(
        means=torch.as_tensor(p["means"]),
        quats=quats,
        scales=torch.exp(torch.as_tensor(p["log_scales"])),
        opacities=torch.sigmoid(torch.as_tensor(p["opacity_logits"])),
        colours=torch.as_tensor(p["colours"]).clamp(0, 1),
    )
    intr = input_intrinsics(source)
    trajectory = read_tum(root / "trajectory.tum")
    kf_path = root / "keyframes.tum"
    kf = read_tum(kf_path) if kf_path.is_file() else Trajectory(np.zeros(0), np.zeros((0, 4, 4)))
    refined = read_refined_keyframes(root, len(kf))
    corrections = (
        [np.eye(4)] * len(kf)
        if refined is None
        else [r @ np.linalg.inv(k) for r, k in zip(refined, kf.poses, strict=True)]
    )
    exposures = read_exposures(root, len(kf))
    gains, biases = exposures or (np.ones((len(kf), 3)), np.zeros((len(kf), 3)))
    return MappedRun(
        root, summary, snap, intr, trajectory, kf.timestamps, corrections, gains, biases
    )


def render_pose(run: MappedRun, pose: np.ndarray, timestamp: float | None = None) -> np.ndarray:
    """The map rendered at camera-to-world ``pose``: RGB float32 (H, W, 3) in [0, 1]. With the
    frame's ``timestamp`` the nearest keyframe's pose correction and exposure apply."""
    k = None
    if timestamp is not None and len(run.keyframe_stamps):
        k = nearest_index(run.keyframe_stamps, timestamp)
        pose = run.corrections[k] @ pose
    rgb = render_snapshot(run.snapshot, pose, run.intrinsics).rgb.numpy()
    if k is not None:
        rgb = rgb * run.gains[k].astype(np.float32) + run.biases[k].astype(np.float32)
    return np.clip(rgb, 0.0, 1.0)


def input_frames(run: MappedRun, every: int = 1) -> Iterator[tuple[int, Any, np.ndarray, bool]]:
    """(trajectory index, Frame, estimated pose, is keyframe) of every ``every``-th posed frame."""
    from mgslam.data.base import select_frames
    from mgslam.data.detect import reopen_input

    src = run.summary["input"]
    reader = reopen_input(src)
    stamps = run.trajectory.timestamps
    if len(stamps) == 0:
        return
    kf = np.sort(run.keyframe_stamps)
    count = 0
    for frame in select_frames(reader, int(src.get("stride", 1)), int(src.get("max_frames", 0))):
        i = int(np.clip(np.searchsorted(stamps, frame.timestamp), 1, len(stamps)) - 1)
        best = min(
            (i, i + 1) if i + 1 < len(stamps) else (i,),
            key=lambda j: abs(stamps[j] - frame.timestamp),
        )
        if abs(stamps[best] - frame.timestamp) > MATCH_TOLERANCE_S:
            continue  # frame without a pose (before initialization or lost)
        if count % max(every, 1) == 0:
            j = np.searchsorted(kf, frame.timestamp)
            near = [k for k in (j - 1, j) if 0 <= k < len(kf)]
            is_kf = any(abs(kf[k] - frame.timestamp) <= MATCH_TOLERANCE_S for k in near)
            yield best, frame, run.trajectory.poses[best], is_kf
        count += 1


def load_lpips() -> tuple[Any, str | None]:
    """The LPIPS (AlexNet) metric, or None and why it is unavailable (no weights offline)."""
    try:
        import lpips  # type: ignore[import-not-found]
    except ImportError:
        return None, "the lpips package is not installed"
    try:
        return lpips.LPIPS(net="alex", verbose=False), None
    except Exception as exc:  # its backbone weights must be downloaded
        return None, f"its weights could not be loaded ({type(exc).__name__})"


def evaluate_map(run: MappedRun, every: int = 5, use_lpips: bool = True) -> dict[str, Any]:
    """PSNR, SSIM (and LPIPS where available) of the map against every ``every``-th frame."""
    metric, why = load_lpips() if use_lpips else (None, "not requested")
    rows = []
    for index, frame, pose, is_kf in input_frames(run, every):
        rendered = torch.as_tensor(render_pose(run, pose, frame.timestamp))
        image = torch.as_tensor(frame.image, dtype=torch.float32) / 255.0
        row = {
            "timestamp": float(frame.timestamp),
            "trajectory_index": index,
            "keyframe": bool(is_kf),
            "psnr": psnr(rendered, image),
            "ssim": float(ssim(rendered, image)),
        }
        if metric is not None:
            with torch.no_grad():
                a = rendered.permute(2, 0, 1)[None] * 2 - 1
                b = image.permute(2, 0, 1)[None] * 2 - 1
                row["lpips"] = float(metric(a, b))
        rows.append(row)
    if not rows:
        raise MgslamError("no input frame matches a pose of the trajectory", run.root)

    def mean(sel: list[dict[str, Any]], key: str) -> float | None:
        vals = [r[key] for r in sel if key in r]
        return float(np.mean(vals)) if vals else None

    groups = {
        "all": rows,
        "non_keyframes": [r for r in rows if not r["keyframe"]],
        "keyframes": [r for r in rows if r["keyframe"]],
    }
    result: dict[str, Any] = {
        "every": every,
        "gaussians": len(run.snapshot),
        "lpips_unavailable": why if metric is None else None,
        **run.camera_model(),
    }
    for name, sel in groups.items():
        result[name] = {
            "frames": len(sel),
            **{k: mean(sel, k) for k in ("psnr", "ssim", "lpips")},
        }
    result["frames"] = rows
    return result


def contact_sheet(run: MappedRun, count: int = 4) -> np.ndarray:
    """Input | render | error (mean absolute difference, x4) of ``count`` frames between
    keyframes spread over the run, as one RGB uint8 image with a row per frame."""
    stamps = run.trajectory.timestamps
    kf = run.keyframe_stamps
    others = [t for t in stamps if len(kf) == 0 or np.abs(kf - t).min() > MATCH_TOLERANCE_S]
    if not others:
        raise MgslamError("no frame between keyframes to show", run.root)
    pick = {float(others[int(j)]) for j in np.linspace(0, len(others) - 1, count).round()}
    rows = []
    for _, frame, pose, _ in input_frames(run):
        if not any(abs(frame.timestamp - t) <= MATCH_TOLERANCE_S for t in pick):
            continue
        rendered = render_pose(run, pose, frame.timestamp)
        image = frame.image.astype(np.float32) / 255.0
        err = np.clip(np.abs(rendered - image).mean(-1) * 4.0, 0, 1)
        heat = cv2.applyColorMap((err * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)[..., ::-1]
        row = np.concatenate([frame.image, (rendered * 255).round().astype(np.uint8), heat], axis=1)
        value = psnr(torch.as_tensor(rendered), torch.as_tensor(image))
        label = f"t={frame.timestamp:.2f}s  PSNR {value:.1f} dB"
        cv2.putText(row, label, (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 2)
        rows.append(row)
    return np.concatenate(rows, axis=0)


def write_sheet(path: str | Path, sheet: np.ndarray, width: int = 1440) -> None:
    """The sheet as a PNG (atomically), scaled to ``width`` pixels across."""
    from mgslam.atomic import atomic_open

    scale = min(1.0, width / sheet.shape[1])
    if scale < 1.0:
        size = (round(sheet.shape[1] * scale), round(sheet.shape[0] * scale))
        sheet = cv2.resize(sheet, size, interpolation=cv2.INTER_AREA)
    ok, data = cv2.imencode(".png", np.ascontiguousarray(sheet[..., ::-1]))
    if not ok:
        raise MgslamError("cannot encode the sheet as PNG", path)
    with atomic_open(path, "wb") as handle:
        handle.write(data.tobytes())
