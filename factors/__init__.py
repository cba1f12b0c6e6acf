"""Custom GTSAM factors: weighted patch reprojection factors and ISAM2 factor batches."""

from mgslam.factors.batches import BatchKind, BatchRegistry, FactorBatch
from mgslam.factors.reprojection import (
    MIN_DEPTH_RATIO,
    PairEdges,
    bearings,
    calib_tuple,
    huber_weights,
    make_pair_factor,
    pair_quadratics,
    reprojection_residuals,
)

__all__ = [
    "MIN_DEPTH_RATIO",
    "BatchKind",
    "PairEdges",
    "BatchRegistry",
    "FactorBatch",
    "bearings",
    "calib_tuple",
    "huber_weights",
    "make_pair_factor",
    "pair_quadratics",
    "reprojection_residuals",
]
