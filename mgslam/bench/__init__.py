"""Benchmarks: the harness that runs ours beside its peers (ORB VO, COLMAP), above the pipeline."""
