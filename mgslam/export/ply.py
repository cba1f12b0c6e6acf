"""``mgslam export ply``: the observed patches of the keyframes as a coloured point cloud."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import open3d as o3d

from mgslam.errors import MgslamError
from mgslam.inspect.graph import GraphSnapshot


def patch_cloud(snap: GraphSnapshot) -> o3d.geometry.PointCloud:
    """World points and RGB colours of every observed keyframe patch with positive depth."""
    rows = snap.observed_patches()
    points = snap.world_points(rows)
    keep = np.isfinite(points).all(axis=1)
    cloud = o3d.geometry.PointCloud()
    cloud.points = o3d.utility.Vector3dVector(points[keep])
    cloud.colors = o3d.utility.Vector3dVector(snap.patch_colour[rows[keep]] / 255.0)
    return cloud


def export_ply(snap: GraphSnapshot, out: Path) -> int:
    """Write the patch cloud to ``out`` (binary PLY, atomically); returns the point count."""
    out = Path(out)
    cloud = patch_cloud(snap)
    if len(cloud.points) == 0:
        raise MgslamError("the snapshot has no observed patch points to export", snap.path)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=f".{out.name}.", suffix=".ply")
        os.close(fd)
    except OSError as exc:
        raise MgslamError(f"cannot write: {exc.strerror or exc}", out) from None
    try:
        if not o3d.io.write_point_cloud(tmp, cloud, write_ascii=False):
            raise MgslamError("open3d could not write the point cloud", out)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return len(cloud.points)
