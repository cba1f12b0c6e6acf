"""``mgslam export``: a run as a COLMAP model, a PLY point cloud or a trajectory file."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from mgslam.cli.arguments import add_command, add_output_flags, add_run_folder, new_output, wrote


def register(subparsers: Any) -> None:
    """Add the ``export`` subcommand and its formats."""
    parser = add_command(
        subparsers,
        "export",
        help="export a run: COLMAP model, PLY patch cloud, KITTI/EuRoC/TUM trajectory",
        description="Export a run folder to formats other tools read.",
    )
    formats = parser.add_subparsers(dest="format", metavar="FORMAT", required=True)

    p = add_command(
        formats,
        "colmap",
        help="keyframe images, camera, poses and patch points as a COLMAP model (pycolmap)",
        description="Write OUT/images/ (keyframes) and OUT/sparse/0/ (cameras, images, "
        "points3D as COLMAP binaries): the layout COLMAP and 3D Gaussian Splatting trainers open.",
    )
    add_run_folder(p, snapshot=True)
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (new or empty)")
    add_output_flags(p, quiet="no 'wrote' line", overwrite="replace a non-empty DIR")
    p.set_defaults(func=_colmap)

    p = add_command(formats, "ply", help="the observed patch points as a coloured PLY (open3d)")
    add_run_folder(p, snapshot=True)
    p.add_argument("--out", required=True, metavar="FILE", help="PLY file to write")
    add_output_flags(p, quiet="no 'wrote' line")
    p.set_defaults(func=_ply)

    for name, what in (
        ("kitti", "KITTI pose lines (3x4 camera-to-world)"),
        ("euroc", "EuRoC csv (ns, position, quaternion wxyz)"),
        ("tum", "TUM lines (timestamp tx ty tz qx qy qz qw)"),
    ):
        p = add_command(formats, name, help=f"the trajectory as {what}")
        add_run_folder(p)
        p.add_argument("--out", required=True, metavar="FILE", help="file to write")
        add_output_flags(p, quiet="no 'wrote' line")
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
    wrote(
        args,
        f"{args.out}: {result.images} images, {result.points} points, "
        f"{result.observations} observations, mean reprojection error "
        f"{result.mean_reprojection_error:.3f} px",
    )
    return 0


def _ply(args: argparse.Namespace) -> int:
    from mgslam.export.ply import export_ply
    from mgslam.inspect.graph import GraphSnapshot

    out = new_output(args.out, args.overwrite)
    count = export_ply(GraphSnapshot.load(Path(args.run)), out)
    wrote(args, f"{out} ({count} points)")
    return 0


def _trajectory(args: argparse.Namespace) -> int:
    from mgslam.export.trajectories import run_trajectory, write_trajectory

    out = new_output(args.out, args.overwrite)
    times = getattr(args, "times", None)
    times = None if times is None else new_output(times, args.overwrite)
    trajectory = run_trajectory(Path(args.run), keyframes=args.keyframes)
    write_trajectory(trajectory, args.format, out, times)
    wrote(args, f"{out} ({len(trajectory)} poses, {args.format})")
    return 0
