"""``mgslam synth OUT``: render a built-in synthetic sequence as a TUM RGB-D folder."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from mgslam.cli.arguments import add_command, add_output_flags


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``synth`` subcommand to ``subparsers``."""
    parser = add_command(
        subparsers,
        "synth",
        help="render a synthetic TUM RGB-D sequence with ground truth",
        description="Render a procedurally textured room along a camera path into a TUM RGB-D "
        "folder: rgb/, depth/ (uint16, metres * 5000), rgb.txt, depth.txt, groundtruth.txt, "
        "calibration.txt (fx fy cx cy) and synthetic.json.",
    )
    parser.add_argument(
        "--out",
        type=Path,
        required=True,
        metavar="DIR",
        help="folder to create (must not exist or be empty, unless --overwrite)",
    )
    parser.add_argument(
        "--path",
        default="loop",
        metavar="loop|line|FILE",
        help="camera path: 'loop' (a closed lap of about 13 m that returns to its start), 'line' "
        "(a traverse that never revisits a view) or a TUM/EuRoC trajectory file to follow, "
        "resampled at --rate and fitted into the room",
    )
    parser.add_argument(
        "--frames",
        type=int,
        default=400,
        help="number of frames (a FILE path may give fewer)",
    )
    parser.add_argument("--rate", type=float, default=15.0, help="frame rate in Hz")
    parser.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seed of the room's layout and textures and of the path's wobble",
    )
    parser.add_argument("--width", type=int, default=640, help="image width in pixels")
    parser.add_argument("--height", type=int, default=480, help="image height in pixels")
    parser.add_argument(
        "--exposure",
        type=float,
        default=0.0,
        metavar="SHARE",
        help="motion-blur each colour frame by the camera's motion over this share of the frame "
        "interval, 0-1 (0: sharp)",
    )
    add_output_flags(
        parser, quiet="no progress bar", overwrite="replace an earlier synthetic sequence in DIR"
    )
    parser.set_defaults(func=run)
    return parser


def run(args: argparse.Namespace) -> int:
    """Render the sequence; print the folder, frame count and time taken."""
    from mgslam.data.synthetic import render_sequence

    start = time.perf_counter()
    folder = render_sequence(
        args.out,
        path=args.path,
        frames=args.frames,
        rate=args.rate,
        seed=args.seed,
        width=args.width,
        height=args.height,
        progress=not args.quiet,
        overwrite=args.overwrite,
        exposure=args.exposure,
    )
    frames = sum(
        1 for line in (folder / "rgb.txt").read_text().splitlines() if line and line[0] != "#"
    )
    print(f"{folder}: {frames} frames in {time.perf_counter() - start:.1f} s")
    return 0
