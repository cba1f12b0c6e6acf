"""Trajectory error figures as evo computes them: ATE (evo_ape) and RPE (evo_rpe).

``evaluate_files`` is the library side of ``mgslam eval``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mgslam.atomic import write_json
from mgslam.errors import MgslamError
from mgslam.eval.align import align as align_trajectory
from mgslam.eval.associate import associate
from mgslam.geometry import invert_pose
from mgslam.trajectory import Trajectory, read_trajectory


@dataclass
class ErrorStats:
    """Summary of non-negative per-item errors (evo's statistics; ``std`` is the population std)."""

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    sse: float

    @classmethod
    def of(cls, errors: np.ndarray) -> ErrorStats:
        e = np.asarray(errors, dtype=np.float64)
        if len(e) == 0:
            raise MgslamError("no errors to summarize")
        sse = float(np.sum(e**2))
        return cls(
            rmse=float(np.sqrt(sse / len(e))),
            mean=float(np.mean(e)),
            median=float(np.median(e)),
            std=float(np.std(e)),
            min=float(np.min(e)),
            max=float(np.max(e)),
            sse=sse,
        )


@dataclass
class AteResult(ErrorStats):
    """Translation ATE of the aligned estimate: statistics, alignment and per-pose errors.

    ``gt`` and ``est_aligned`` are the associated poses (same length as ``errors``);
    ``transform`` (rigid 4x4) and ``scale`` map the estimate onto the ground truth.
    """

    matched: int
    scale: float
    align: str
    transform: np.ndarray
    errors: np.ndarray
    gt: Trajectory
    est_aligned: Trajectory


@dataclass
class RpeResult:
    """RPE over pose pairs ``delta`` frames apart: translation (m) and rotation (deg)."""

    trans: ErrorStats
    rot_deg: ErrorStats
    delta: int
    pairs: int
    trans_errors: np.ndarray
    rot_errors_deg: np.ndarray


def _associated(
    gt: Trajectory,
    est: Trajectory,
    max_diff: float,
    gt_name: str | None,
    est_name: str | None,
) -> tuple[Trajectory, Trajectory]:
    gt_idx, est_idx = associate(gt, est, max_diff, gt_name=gt_name, est_name=est_name)
    return gt.subset(gt_idx), est.subset(est_idx)


def _aligned(
    gt: Trajectory, est: Trajectory, mode: str, est_name: str | None
) -> tuple[Trajectory, np.ndarray, float]:
    try:
        return align_trajectory(est, gt, mode)
    except MgslamError as exc:
        if est_name is None:
            raise
        raise MgslamError(str(exc), est_name) from None


def _ate_of_associated(
    gt: Trajectory, est: Trajectory, mode: str, est_name: str | None
) -> AteResult:
    est_aligned, transform, scale = _aligned(gt, est, mode, est_name)
    errors = np.linalg.norm(gt.positions - est_aligned.positions, axis=1)
    stats = ErrorStats.of(errors)
    return AteResult(
        **vars(stats),
        matched=len(gt),
        scale=scale,
        align=mode,
        transform=transform,
        errors=errors,
        gt=gt,
        est_aligned=est_aligned,
    )


def ate(
    gt: Trajectory,
    est: Trajectory,
    align: str = "sim3",
    max_diff: float = 0.01,
    *,
    gt_name: str | None = None,
    est_name: str | None = None,
) -> AteResult:
    """Absolute translation error of the camera positions, as ``evo_ape tum GT EST -as``.

    Poses are associated by timestamp (``max_diff`` seconds), the estimate is aligned onto the
    ground truth (``align``: "sim3", "se3" or "none"), and the error of each pose is the
    distance between the two camera centres.
    """
    gt_a, est_a = _associated(gt, est, max_diff, gt_name, est_name)
    return _ate_of_associated(gt_a, est_a, align, est_name)


def still_camera_rmse(gt: Trajectory) -> float:
    """The ATE RMSE (m) of a camera that never moves: the ground truth's RMS distance from its
    mean position, which an estimate reaches by motion the Sim(3) alignment shrinks to a point
    (a reference for sequences whose camera stays near one place)."""
    positions = gt.positions
    if len(positions) == 0:
        raise MgslamError("no ground-truth poses")
    return float(np.sqrt(np.mean(np.sum((positions - positions.mean(axis=0)) ** 2, axis=1))))


def _rotation_angles(r: np.ndarray) -> np.ndarray:
    """Angles (rad) of rotations (..., 3, 3), accurate for small angles too."""
    axis = np.stack(
        [r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]],
        axis=-1,
    )
    sin = 0.5 * np.linalg.norm(axis, axis=-1)
    cos = 0.5 * (np.trace(r, axis1=-2, axis2=-1) - 1.0)
    return np.arctan2(sin, cos)


def _rpe_of_associated(gt: Trajectory, est: Trajectory, delta: int) -> RpeResult:
    if isinstance(delta, bool) or not isinstance(delta, int | np.integer) or delta < 1:
        raise MgslamError(f"RPE delta must be a whole number of frames >= 1, got {delta!r}")
    delta = int(delta)
    ids = np.arange(0, len(gt), delta)
    first, second = ids[:-1], ids[1:]
    if len(first) == 0:
        raise MgslamError(
            f"RPE needs at least {delta + 1} matched poses for delta {delta}, got {len(gt)}"
        )
    gt_rel = invert_pose(gt.poses[first]) @ gt.poses[second]
    est_rel = invert_pose(est.poses[first]) @ est.poses[second]
    error = invert_pose(gt_rel) @ est_rel
    trans = np.linalg.norm(error[:, :3, 3], axis=1)
    rot = np.degrees(_rotation_angles(error[:, :3, :3]))
    return RpeResult(
        trans=ErrorStats.of(trans),
        rot_deg=ErrorStats.of(rot),
        delta=delta,
        pairs=len(first),
        trans_errors=trans,
        rot_errors_deg=rot,
    )


def rpe(
    gt: Trajectory,
    est: Trajectory,
    delta: int = 1,
    align: str = "sim3",
    max_diff: float = 0.01,
    *,
    gt_name: str | None = None,
    est_name: str | None = None,
) -> RpeResult:
    """Relative pose error over consecutive pose pairs ``delta`` frames apart, as ``evo_rpe``.

    Poses are associated and aligned as in ``ate`` (only the Sim(3) scale changes the RPE);
    frames are counted in the associated estimate, pairs are (0, delta), (delta, 2 delta), ...
    The error of a pair is ``(Q_i^-1 Q_j)^-1 (P_i^-1 P_j)``: its translation norm (m) and its
    rotation angle (deg).
    """
    gt_a, est_a = _associated(gt, est, max_diff, gt_name, est_name)
    est_aligned, _, _ = _aligned(gt_a, est_a, align, est_name)
    return _rpe_of_associated(gt_a, est_aligned, delta)


def evaluate(
    gt: Trajectory,
    est: Trajectory,
    align: str = "sim3",
    max_diff: float = 0.01,
    delta: int = 1,
    *,
    gt_name: str | None = None,
    est_name: str | None = None,
) -> dict[str, Any]:
    """ATE and RPE figures as one flat dict (plain floats, ints and strings, JSON-ready)."""
    result = ate(gt, est, align, max_diff, gt_name=gt_name, est_name=est_name)
    return _figures(
        result,
        _rpe_of_associated(result.gt, result.est_aligned, delta),
        len(gt),
        len(est),
        max_diff,
    )


def _figures(
    result: AteResult, rel: RpeResult, gt_poses: int, est_poses: int, max_diff: float
) -> dict[str, Any]:
    figures: dict[str, Any] = {
        "align": result.align,
        "max_diff": float(max_diff),
        "gt_poses": int(gt_poses),
        "est_poses": int(est_poses),
        "matched": int(result.matched),
        "scale": float(result.scale),
    }
    for key in ("rmse", "mean", "median", "std", "min", "max", "sse"):
        figures[f"ate.{key}"] = float(getattr(result, key))
    figures["ate.still_rmse"] = still_camera_rmse(result.gt)
    figures["rpe.delta"] = rel.delta
    figures["rpe.pairs"] = rel.pairs
    for key in ("rmse", "mean", "median", "max"):
        figures[f"rpe.trans.{key}"] = float(getattr(rel.trans, key))
    for key in ("rmse", "mean", "median", "max"):
        figures[f"rpe.rot.{key}_deg"] = float(getattr(rel.rot_deg, key))
    return figures


def format_figures(figures: dict[str, Any]) -> str:
    """A readable table of the figures of ``evaluate``."""
    rows = [
        ("alignment", str(figures["align"]), ""),
        (
            "matched poses",
            f"{figures['matched']} (of {figures['gt_poses']} ground truth, "
            f"{figures['est_poses']} estimated; max diff {figures['max_diff']:g} s)",
            "",
        ),
        ("scale", f"{figures['scale']:.6f}", ""),
    ]
    for key in ("rmse", "mean", "median", "std", "min", "max"):
        rows.append((f"ATE {key}", f"{figures[f'ate.{key}']:.6f}", "m"))
    if "ate.still_rmse" in figures:
        rows.append(("ATE rmse, still camera", f"{figures['ate.still_rmse']:.6f}", "m"))
    rows.append((f"RPE pairs (delta {figures['rpe.delta']} frames)", str(figures["rpe.pairs"]), ""))
    for key in ("rmse", "mean", "median", "max"):
        rows.append((f"RPE trans {key}", f"{figures[f'rpe.trans.{key}']:.6f}", "m"))
    for key in ("rmse", "mean", "median", "max"):
        rows.append((f"RPE rot {key}", f"{figures[f'rpe.rot.{key}_deg']:.6f}", "deg"))
    width = max(len(name) for name, _, _ in rows)
    return "\n".join(f"{name:<{width}}  {value} {unit}".rstrip() for name, value, unit in rows)


def evaluate_files(gt_path: str | Path, est_path: str | Path, **options: Any) -> dict[str, Any]:
    """Read both files (TUM, EuRoC or KITTI, detected) and evaluate them:
    ``evaluate_trajectories`` with its keyword ``options``. Returns the figures."""
    gt_path, est_path = Path(gt_path), Path(est_path)
    gt, est = read_trajectory(gt_path), read_trajectory(est_path)
    return evaluate_trajectories(gt, est, str(gt_path), str(est_path), **options)


def evaluate_trajectories(
    gt: Trajectory,
    est: Trajectory,
    gt_name: str,
    est_name: str,
    align: str = "sim3",
    max_diff: float = 0.01,
    delta: int = 1,
    json_path: str | Path | None = None,
    plot_path: str | Path | None = None,
) -> dict[str, Any]:
    """ATE and RPE of ``est`` against ``gt`` (named ``gt_name`` / ``est_name`` in the figures);
    optionally the figures as JSON and a PNG of the aligned trajectories. Returns the figures."""
    result = ate(gt, est, align, max_diff, gt_name=gt_name, est_name=est_name)
    rel = _rpe_of_associated(result.gt, result.est_aligned, delta)
    figures = {"gt": gt_name, "est": est_name}
    figures.update(_figures(result, rel, len(gt), len(est), max_diff))
    if json_path is not None:
        try:
            write_json(json_path, figures)
        except OSError as exc:
            raise MgslamError(f"cannot write: {exc.strerror or exc}", json_path) from None
    if plot_path is not None:
        from mgslam.eval.plot import plot_trajectories

        title = (
            f"{Path(est_name).name} vs {Path(gt_name).name}: ATE RMSE {result.rmse:.4f} m ({align})"
        )
        plot_trajectories(gt, result.est_aligned, plot_path, title)
    return figures
