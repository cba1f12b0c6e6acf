"""Backends: the factor graph of poses and inverse depths, solved by iSAM2 or batch LM."""

from collections.abc import Mapping
from typing import Any

from mgslam.backend.batch import BatchBackend
from mgslam.backend.isam2 import ISAM2Backend
from mgslam.backend.solvers import GraphBackend
from mgslam.errors import MgslamError

__all__ = ["BatchBackend", "GraphBackend", "ISAM2Backend", "make_backend"]


def make_backend(kind: str, config: Mapping) -> GraphBackend:
    """The backend named ``kind`` ('isam2' or 'batch') configured from the backend section."""
    options: dict[str, Any] = dict(
        relinearize_threshold=config["relinearize_threshold"],
        relinearize_skip=config["relinearize_skip"],
        depth_relinearize_threshold=config["depth_relinearize_threshold"],
        loop_relinearize_threshold=config["loop_relinearize_threshold"],
    )
    if kind == "isam2":
        return ISAM2Backend(**options)
    if kind == "batch":
        return BatchBackend(**options)
    raise MgslamError(f"unknown backend {kind!r} (known: isam2, batch)")
