"""The snapshot's factors rebuilt: as GTSAM factors, and per edge in NumPy.

``rebuild_batches`` makes for every batch the factors the tracker made (pair factors from the
edge rows, prior and gauge factors from the prior rows); ``rebuilt_errors`` evaluates them at the
stored values. ``edge_residuals`` computes the same pair-factor errors edge by edge without
GTSAM (reprojections, residuals, robust weighted errors) for plots and summaries.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from mgslam.backend.solvers import D, X
from mgslam.factors.gauge import make_distance_factor
from mgslam.factors.reprojection import (
    PairEdges,
    huber_weights,
    make_pair_factor,
    reprojection_residuals,
)
from mgslam.inspect.graph import GraphSnapshot


def rebuild_batches(snap: GraphSnapshot) -> list[list[gtsam.NonlinearFactor]]:
    """The factors of every batch, in batch order, rebuilt from the stored measurements.

    Pair batches become nonlinear ``make_pair_factor``s (the form the batch solver uses; the
    iSAM2 backend holds their linearization), priors their gtsam factors.
    """
    a = snap.arrays
    factors: list[list[gtsam.NonlinearFactor]] = [[] for _ in range(snap.num_batches)]
    for b in range(snap.num_batches):
        rows = snap.batch_edges(b)
        if len(rows) == 0:
            continue
        host, target = int(snap.edge_host[rows[0]]), int(snap.edge_target[rows[0]])
        factors[b].append(make_pair_factor(X(host), X(target), D(host), pair_edges(snap, rows)))
    for b, f, mean, sigma in zip(
        a["prior_pose_batch"],
        a["prior_pose_frame"],
        a["prior_pose_mean"],
        a["prior_pose_sigma"],
        strict=True,
    ):
        noise = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigma, dtype=np.float64))
        factors[int(b)].append(gtsam.PriorFactorPose3(X(int(f)), gtsam.Pose3(mean), noise))
    depth_batch, depth_frame = a["prior_depth_batch"], a["prior_depth_frame"]
    groups = np.unique(np.stack([depth_batch, depth_frame], axis=1), axis=0)
    for b, f in groups.reshape(-1, 2):
        sel = np.nonzero((depth_batch == b) & (depth_frame == f))[0]
        sel = sel[np.argsort(a["prior_depth_slot"][sel], kind="stable")]
        noise = gtsam.noiseModel.Diagonal.Sigmas(a["prior_depth_sigma"][sel].astype(np.float64))
        mean = a["prior_depth_mean"][sel].astype(np.float64)
        factors[int(b)].append(gtsam.PriorFactorVector(D(int(f)), mean, noise))
    for b, (fa, fb), value, sigma in zip(
        a["prior_distance_batch"],
        a["prior_distance_frames"],
        a["prior_distance_value"],
        a["prior_distance_sigma"],
        strict=True,
    ):
        factors[int(b)].append(
            make_distance_factor(X(int(fa)), X(int(fb)), float(value), float(sigma))
        )
    return factors


def pair_edges(snap: GraphSnapshot, rows: np.ndarray) -> PairEdges:
    """The measurements of the edge rows ``rows`` (one host, one target) as ``PairEdges``."""
    prow = snap.patch_rows(snap.edge_patch[rows])
    return PairEdges(
        snap.calib,
        snap.patch_slot[prow],
        snap.patch_centre[prow],
        snap.edge_flow[rows],
        snap.edge_weight[rows],
        snap.huber,
    )


def rebuilt_errors(snap: GraphSnapshot, values: gtsam.Values | None = None) -> np.ndarray:
    """Error (gtsam's 0.5 * squared whitened norm) of each batch's rebuilt factors."""
    values = snap.values() if values is None else values
    return np.array(
        [sum(float(f.error(values)) for f in batch) for batch in rebuild_batches(snap)],
        dtype=np.float64,
    )


def rebuilt_graph(snap: GraphSnapshot) -> gtsam.NonlinearFactorGraph:
    """All rebuilt factors in one graph (for solvers and linearization)."""
    graph = gtsam.NonlinearFactorGraph()
    for batch in rebuild_batches(snap):
        for factor in batch:
            graph.add(factor)
    return graph


@dataclass
class EdgeResiduals:
    """Per-edge quantities at the stored estimate, one row per snapshot edge."""

    reprojection: np.ndarray  # (E, 2) the patch centre reprojected into the target frame
    residual: np.ndarray  # (E, 2) reprojection - flow target, px (0 where invalid)
    valid: np.ndarray  # (E,) the target depth test passed
    error: np.ndarray  # (E,) the edge's share of the factor error (robust, weighted)

    @property
    def chi2(self) -> np.ndarray:
        """Squared whitened (robust, weighted) residual per edge: twice ``error``."""
        return 2.0 * self.error


def edge_residuals(snap: GraphSnapshot) -> EdgeResiduals:
    """Reprojections, residuals and errors of every edge, batch by batch (one pose pair each)."""
    e = snap.num_edges
    reproj = np.full((e, 2), np.nan)
    residual = np.zeros((e, 2))
    valid = np.zeros(e, dtype=bool)
    for b in np.unique(snap.edge_batch):
        rows = snap.batch_edges(int(b))
        host, target = int(snap.edge_host[rows[0]]), int(snap.edge_target[rows[0]])
        prow = snap.patch_rows(snap.edge_patch[rows])
        res, _, _, _, ok = reprojection_residuals(
            snap.pose(host),
            snap.pose(target),
            snap.patch_inv_depth[prow],
            snap.calib,
            snap.patch_centre[prow],
            snap.edge_flow[rows],
        )
        residual[rows] = res
        valid[rows] = ok
        reproj[rows[ok]] = res[ok] + snap.edge_flow[rows[ok]]
    norm = np.sqrt(np.maximum(snap.edge_weight, 0.0)) * np.hypot(residual[:, 0], residual[:, 1])
    # the pair factor's Huber IRLS scaling turns r**2 / 2 into huber * r / 2 beyond the threshold
    error = 0.5 * norm**2 * huber_weights(norm, snap.huber)
    return EdgeResiduals(reproj, residual, valid, np.where(valid, error, 0.0))
