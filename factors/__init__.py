"""Custom GTSAM factors: weighted patch reprojection factors and ISAM2 factor batches."""

from factors.batches import BatchKind, BatchRegistry, FactorBatch
from factors.reprojection import (
    MIN_DEPTH_RATIO,
    bearings,
    calib_tuple,
    huber_weights,
    make_pair_factor,
    reprojection_residuals,
    skew,
)

__all__ = [
    "MIN_DEPTH_RATIO",
    "BatchKind",
    "BatchRegistry",
    "FactorBatch",
    "bearings",
    "calib_tuple",
    "huber_weights",
    "make_pair_factor",
    "reprojection_residuals",
    "skew",
]
