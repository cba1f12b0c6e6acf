"""``mgslam export``: a run as a COLMAP model, a PLY point cloud or a trajectory file."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def register(subparsers: Any) -> None:
    """Add the ``export`` subcommand and its formats."""
    parser = subparsers.add_parser(
        "export",
        help="export a run: COLMAP model, PLY patch cloud, KITTI/EuRoC/TUM trajectory",
        description="Export a run folder to formats other tools read.",
    )
    formats = parser.add_subparsers(dest="format", metavar="FORMAT", required=True)

    p = formats.add_parser(
        "colmap",
        help="keyframe images, camera, poses and patch points as a COLMAP model (pycolmap)",
        description="Write OUT/images/ (keyframes) and OUT/sparse/0/ (cameras, images, "
        "points3D as COLMAP binaries): the layout COLMAP and 3D Gaussian Splatting trainers open.",
    )
    p.add_argument("run", metavar="RUN_DIR", help="run folder")
    p.add_argument("out", metavar="OUT", help="output folder (new or empty)")
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty OUT")
    p.set_defaults(func=_colmap)

    p = formats.add_parser("ply", help="the observed patch points as a coloured PLY (open3d)")
    p.add_argument("run", metavar="RUN_DIR", help="run folder")
    p.add_argument("out", metavar="OUT", help="PLY file to write")
    p.set_defaults(func=_ply)

    for name, what in (
        ("kitti", "KITTI pose lines (3x4 camera-to-world)"),
        ("euroc", "EuRoC csv (ns, position, quaternion wxyz)"),
        ("tum", "TUM lines (timestamp tx ty tz qx qy qz qw)"),
    ):
        p = formats.add_parser(name, help=f"the trajectory as {what}")
        p.add_argument("run", metavar="RUN_DIR", help="run folder")
        p.add_argument("out", metavar="OUT", help="file to write")
        p.add_argument(
            "--keyframes",
            action="store_true",
            help="only the keyframes (from the snapshot) instead of every tracked frame",
        )
        if name == "kitti":
            p.add_argument("--times", metavar="FILE", help="also write the timestamps, one a line")
        p.set_defaults(func=_trajectory)


def _colmap(args: argparse.Namespace) -> int:
    from mgslam.export.colmap import export_colmap
    from mgslam.inspect.graph import GraphSnapshot

    result = export_colmap(GraphSnapshot.load(Path(args.run)), Path(args.out), args.overwrite)
    print(
        f"wrote {args.out}: {result.images} images, {result.points} points, "
        f"{result.observations} observations, mean reprojection error "
        f"{result.mean_reprojection_error:.3f} px"
    )
    return 0


def _ply(args: argparse.Namespace) -> int:
    from mgslam.export.ply import export_ply
    from mgslam.inspect.graph import GraphSnapshot

    count = export_ply(GraphSnapshot.load(Path(args.run)), Path(args.out))
    print(f"wrote {args.out} ({count} points)")
    return 0


def _trajectory(args: argparse.Namespace) -> int:
    from mgslam.export.trajectories import run_trajectory, write_trajectory

    trajectory = run_trajectory(Path(args.run), keyframes=args.keyframes)
    times = getattr(args, "times", None)
    write_trajectory(trajectory, args.format, Path(args.out), Path(times) if times else None)
    print(f"wrote {args.out} ({len(trajectory)} poses, {args.format})")
    return 0
