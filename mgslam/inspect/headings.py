"""``mgslam graph headings``: the translation direction of each frame pair, from the pair's own
flows and from the run's poses, against the ground truth's, by frame gap.

For every (host, target) pair with enough edges, the edges' measured flows alone give an
essential matrix (least median of squares, OpenCV) and so a direction of travel; the run's
optimized poses give another. Both are compared with the ground truth's direction (the angle
between the lines, 0-90 degrees), and the flows' Sampson distances are given under each of the
three motions. Where the pair's own flows point nearer the truth than the run's poses do, the
flows held the translation and the multi-view optimization lost it; where both are far off, the
flows did not hold it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from mgslam.errors import MgslamError
from mgslam.eval.epipolar import essential_matrices
from mgslam.geometry import sampson_error
from mgslam.inspect.flow_errors import ground_truth_poses
from mgslam.inspect.graph import GraphSnapshot
from mgslam.trajectory import Trajectory

GAP_BINS = (1, 2, 4, 7, 10)  # lower ends of the frame-gap bins of the report


@dataclass(frozen=True)
class PairHeadings:
    """One row per frame pair with enough edges and a ground-truth baseline."""

    gap: np.ndarray  # (n,) target minus host frame index
    baseline: np.ndarray  # (n,) ground-truth distance between the two cameras (its units)
    flow_deg: np.ndarray  # (n,) the pair's own essential matrix against the ground truth
    run_deg: np.ndarray  # (n,) the run's relative pose against the ground truth
    flow_px: np.ndarray  # (n,) median Sampson distance under the pair's own essential matrix
    run_px: np.ndarray  # (n,) ... under the run's poses (NaN where they share a centre)
    gt_px: np.ndarray  # (n,) ... under the ground truth's poses


def line_angle(a: np.ndarray, b: np.ndarray) -> float:
    """Degrees (0-90) between the lines along 3-vectors ``a`` and ``b``."""
    cos = abs(float(a @ b)) / max(float(np.linalg.norm(a) * np.linalg.norm(b)), 1e-300)
    return float(np.degrees(np.arccos(min(cos, 1.0))))


def pose_essential(host: np.ndarray, target: np.ndarray) -> tuple[np.ndarray | None, np.ndarray]:
    """Essential matrix ``[t]x R`` of two camera-to-world poses (None where they share a centre)
    and the translation ``t`` from host to target."""
    e, t = essential_matrices(host, target)
    shared = np.linalg.norm(t[0]) <= 1e-12 * max(1.0, float(np.abs(host[:3, 3]).max()))
    return (None if shared else e[0]), t[0]


def _median_sampson(k: np.ndarray, e: np.ndarray | None, x1: np.ndarray, x2: np.ndarray) -> float:
    return float("nan") if e is None else float(np.median(sampson_error(k, e, x1, x2)))


def _flow_motion(
    k: np.ndarray, x1: np.ndarray, x2: np.ndarray
) -> tuple[np.ndarray, np.ndarray] | None:
    """Essential matrix and unit translation of one pair's matches; None where the fit fails.
    (Least median of squares: on the synthetic fr1/rpy render its headings were 17 degrees off
    the truth's, RANSAC's at 0.5 px 21.)"""
    cv2.setRNGSeed(0)  # the same pairs give the same figures on every call
    e, mask = cv2.findEssentialMat(x1, x2, k, method=cv2.LMEDS)
    if e is None or e.shape != (3, 3):
        return None
    _, _, t, _ = cv2.recoverPose(e, x1, x2, k, mask=mask.copy())
    return e, t[:, 0]


def pair_headings(
    snap: GraphSnapshot,
    gt: Trajectory,
    max_diff: float = 0.02,
    min_edges: int = 40,
) -> PairHeadings:
    """Headings and epipolar fits of every pair of ``min_edges`` or more weighted edges whose
    frames both have a ground-truth pose."""
    gt_pose = ground_truth_poses(snap, gt, max_diff)
    fx, fy, cx, cy = snap.calib
    k = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    weighted = np.nonzero(snap.edge_weight > 0)[0]
    pairs = np.stack([snap.edge_host[weighted], snap.edge_target[weighted]], axis=1)
    keys, inverse = np.unique(pairs, axis=0, return_inverse=True)
    rows: list[tuple[float, ...]] = []
    for index, (host, target) in enumerate(keys):
        edges = weighted[inverse.ravel() == index]
        if len(edges) < min_edges or host not in gt_pose or target not in gt_pose:
            continue
        e_gt, t_gt = pose_essential(gt_pose[host], gt_pose[target])
        if e_gt is None:
            continue
        x1 = snap.patch_centre[snap.patch_rows(snap.edge_patch[edges])]
        x2 = snap.edge_flow[edges]
        fit = _flow_motion(k, x1, x2)
        if fit is None:
            continue
        e_run, t_run = pose_essential(snap.pose(host), snap.pose(target))
        rows.append(
            (
                target - host,
                float(np.linalg.norm(t_gt)),
                line_angle(fit[1], t_gt),
                90.0 if e_run is None else line_angle(t_run, t_gt),
                _median_sampson(k, fit[0], x1, x2),
                _median_sampson(k, e_run, x1, x2),
                _median_sampson(k, e_gt, x1, x2),
            )
        )
    if not rows:
        raise MgslamError(
            f"no frame pair has {min_edges} weighted edges and ground-truth poses at both ends"
            " apart (lower --min-edges, or check the ground truth's timestamps)"
        )
    columns = np.array(rows).T
    return PairHeadings(columns[0].astype(np.int64), *columns[1:])


def heading_report(result: PairHeadings, bins: tuple[int, ...] = GAP_BINS) -> dict:
    """Medians per frame-gap bin (the last bin open-ended) and over all pairs."""

    def figures(inside: np.ndarray) -> dict[str, Any]:
        return {
            "pairs": int(inside.sum()),
            "baseline": float(np.median(result.baseline[inside])),
            "flow_deg": float(np.median(result.flow_deg[inside])),
            "run_deg": float(np.median(result.run_deg[inside])),
            "flow_px": float(np.nanmedian(result.flow_px[inside])),
            "run_px": float(np.nanmedian(result.run_px[inside])),
            "gt_px": float(np.nanmedian(result.gt_px[inside])),
        }

    gap = np.abs(result.gap)
    report: dict[str, Any] = {"all": figures(np.ones(len(gap), dtype=bool)), "bins": []}
    for lo, hi in zip(bins, (*bins[1:], None), strict=True):
        inside = (gap >= lo) & (gap < (np.inf if hi is None else hi))
        if inside.any():
            report["bins"].append({"gaps": [lo, None if hi is None else hi - 1], **figures(inside)})
    return report


def format_heading_report(report: dict) -> str:
    """The report as a table."""
    head = (
        f"{'frame gap':<11}{'pairs':>6}{'baseline':>10}{'flows [deg]':>13}{'run [deg]':>11}"
        f"{'flows [px]':>12}{'run [px]':>10}{'truth [px]':>12}"
    )
    lines = [
        "heading error against the ground truth (median angle between the directions of travel)"
        " and median Sampson distance of the pair's flows, under the pair's own essential"
        " matrix (flows), the run's poses (run) and the ground truth's (truth)",
        head,
    ]
    for b in [*report["bins"], {"gaps": None, **report["all"]}]:
        if b["gaps"] is None:
            span = "all"
        else:
            lo, hi = b["gaps"]
            span = f"{lo}" if hi == lo else f"{lo}-{'' if hi is None else hi}"
        lines.append(
            f"{span:<11}{b['pairs']:>6}{b['baseline']:>10.4f}{b['flow_deg']:>13.1f}"
            f"{b['run_deg']:>11.1f}{b['flow_px']:>12.3f}{b['run_px']:>10.3f}{b['gt_px']:>12.3f}"
        )
    return "\n".join(lines)
