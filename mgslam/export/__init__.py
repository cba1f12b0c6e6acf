"""Exports of a run: COLMAP model, patch point cloud (PLY), trajectories (KITTI, EuRoC, TUM)."""
