"""A finished run's map: load it, render it at the estimated poses, score it against the input.

The run folder holds ``map.ply``, ``trajectory.tum`` (every tracked frame), ``keyframes.tum`` and
``summary.json`` whose ``input`` entry says where the frames are (path, dataset kind, size,
stride, calibration), so the input frames can be read again.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mgslam.camera import Intrinsics
from mgslam.errors import MgslamError
from mgslam.mapping.gaussians import MapSnapshot
from mgslam.mapping.losses import psnr, ssim
from mgslam.mapping.mapper import MAP_NAME, render_snapshot
from mgslam.mapping.ply import read_ply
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


def load_run(run_dir: str | Path) -> MappedRun:
    """The map, poses and input description of a run folder; MgslamError naming what is missing."""
    root = Path(run_dir)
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
    fx, fy, cx, cy = (float(v) for v in source["intrinsics"])
    intr = Intrinsics(fx, fy, cx, cy, int(source["width"]), int(source["height"]))
    trajectory = read_tum(root / "trajectory.tum")
    kf_path = root / "keyframes.tum"
    keyframes = read_tum(kf_path).timestamps if kf_path.is_file() else np.zeros(0)
    return MappedRun(root, summary, snap, intr, trajectory, keyframes)


def render_pose(run: MappedRun, pose: np.ndarray) -> np.ndarray:
    """The map rendered at camera-to-world ``pose``: RGB float32 (H, W, 3) in [0, 1]."""
    return render_snapshot(run.snapshot, pose, run.intrinsics).rgb.clamp(0, 1).numpy()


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
        rendered = torch.as_tensor(render_pose(run, pose))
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
    }
    for name, sel in groups.items():
        result[name] = {
            "frames": len(sel),
            **{k: mean(sel, k) for k in ("psnr", "ssim", "lpips")},
        }
    result["frames"] = rows
    return result
