"""Backends: the factor graph of poses and inverse depths, solved by iSAM2 or batch LM."""

from mgslam.backend.solvers import BatchBackend, GraphBackend, ISAM2Backend, make_backend

__all__ = ["BatchBackend", "GraphBackend", "ISAM2Backend", "make_backend"]
