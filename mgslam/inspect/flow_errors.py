"""``mgslam graph flow-errors``: each edge's measured flow against the ground truth's epipolar
geometry, by the edge's weight.

The snapshot keeps every edge's measured target; the ground-truth poses of its host and target
frames give the epipolar line the target must lie on, whatever the patch's depth. The Sampson
distance from that line (``mgslam.eval.epipolar``) is thus an error of the flow itself, free of
the optimizer. Binned by the weights the factors gave the edges, it shows how well the flow's
confidences rank its errors on that sequence (the ground truth's own pose errors add to every
bin alike).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.stats import spearmanr

from mgslam.errors import MgslamError
from mgslam.eval.associate import interpolated_poses
from mgslam.eval.epipolar import sampson_distances
from mgslam.inspect.graph import GraphSnapshot
from mgslam.trajectory import Trajectory

WEIGHT_BINS = (0.0, 0.05, 0.1, 0.2, 0.3, 0.45, 0.6, 0.75, np.inf)
OUTLIER_PX = 3.0  # an edge this far from its epipolar line counts as an outlier


@dataclass(frozen=True)
class EdgeFlowErrors:
    """The edges whose host and target frames have a ground-truth pose and a baseline."""

    weights: np.ndarray  # (n,) the edges' weights in the factors
    errors: np.ndarray  # (n,) Sampson distance of the measured target, px
    edges: int  # all edges of the snapshot


def ground_truth_poses(
    snap: GraphSnapshot, gt: Trajectory, max_diff: float
) -> dict[int, np.ndarray]:
    """The ground truth's camera-to-world pose of every snapshot frame it covers, interpolated at
    the frame's timestamp from poses within ``max_diff`` seconds."""
    frames = np.concatenate([snap.frames, snap.dropped_frames])
    stamps = np.concatenate([snap.timestamps, snap.arrays["dropped_timestamp"]])
    mine, poses = interpolated_poses(gt, stamps, max_diff)
    return {int(frames[i]): pose for i, pose in zip(mine, poses, strict=True)}


def edge_flow_errors(snap: GraphSnapshot, gt: Trajectory, max_diff: float = 0.02) -> EdgeFlowErrors:
    """The Sampson distance of every edge's measured target under the ground-truth poses of its
    frames (interpolated at their timestamps, from poses within ``max_diff`` seconds)."""
    pose_of = ground_truth_poses(snap, gt, max_diff)
    hosts, targets = snap.edge_host, snap.edge_target
    posed = np.fromiter(pose_of, dtype=np.int64, count=len(pose_of))
    known = np.isin(hosts, posed) & np.isin(targets, posed)
    if not known.any():
        raise MgslamError(
            f"no edge has ground-truth poses at both ends (no frame timestamp within {max_diff:g} s"
            " of the ground truth's)"
        )
    fx, fy, cx, cy = snap.calib
    k = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    rows = snap.patch_rows(snap.edge_patch[known])
    errors = sampson_distances(
        k,
        np.stack([pose_of[int(h)] for h in hosts[known]]),
        np.stack([pose_of[int(t)] for t in targets[known]]),
        snap.patch_centre[rows],
        snap.edge_flow[known],
    )
    finite = np.isfinite(errors)
    if not finite.any():
        raise MgslamError(
            "no edge's two frames lie apart in the ground truth (no epipolar geometry)"
        )
    return EdgeFlowErrors(snap.edge_weight[known][finite], errors[finite], snap.num_edges)


def flow_error_report(result: EdgeFlowErrors, bins: tuple[float, ...] = WEIGHT_BINS) -> dict:
    """Medians, 90th percentiles and outlier shares of the errors, overall and per weight bin,
    and the rank correlation of weight and error (negative: higher weights, smaller errors)."""
    e, w = result.errors, result.weights

    def figures(x: np.ndarray) -> dict[str, Any]:
        return {
            "edges": int(len(x)),
            "median_px": float(np.median(x)),
            "p90_px": float(np.percentile(x, 90)),
            "outliers": float(np.mean(x > OUTLIER_PX)),
        }

    report: dict[str, Any] = {"edges": result.edges, "matched": figures(e), "bins": []}
    spread = len(e) > 2 and np.ptp(w) > 0 and np.ptp(e) > 0
    report["spearman"] = float(spearmanr(w, e).statistic) if spread else None
    for lo, hi in zip(bins[:-1], bins[1:], strict=True):
        inside = (w >= lo) & (w < hi)
        if inside.any():
            top = float(hi) if np.isfinite(hi) else None  # JSON has no infinity
            report["bins"].append({"weights": [float(lo), top], **figures(e[inside])})
    return report


def format_flow_error_report(report: dict) -> str:
    """The report as a table."""
    m = report["matched"]
    rho = report["spearman"]
    lines = [
        f"{m['edges']} of {report['edges']} edges with ground-truth poses at both ends: median "
        f"{m['median_px']:.3f} px from their epipolar lines, 90th percentile {m['p90_px']:.3f} px,"
        f" {100 * m['outliers']:.1f} % beyond {OUTLIER_PX:g} px",
        "rank correlation of weight and error: " + ("-" if rho is None else f"{rho:+.3f}"),
        f"{'weight':<14}{'edges':>8}{'median [px]':>13}{'p90 [px]':>10}{f'> {OUTLIER_PX:g} px':>9}",
    ]
    for b in report["bins"]:
        lo, hi = b["weights"]
        span = f"[{lo:.2f}, {hi:.2f})" if hi is not None else f"[{lo:.2f}, -)"
        lines.append(
            f"{span:<14}{b['edges']:>8}{b['median_px']:>13.3f}{b['p90_px']:>10.3f}"
            f"{100 * b['outliers']:>8.1f}%"
        )
    return "\n".join(lines)
