"""``mgslam synth OUT``: render a built-in synthetic sequence as a TUM RGB-D folder."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``synth`` subcommand to ``subparsers``."""
    parser = subparsers.add_parser(
        "synth",
        help="render a synthetic TUM RGB-D sequence with ground truth",
        description="Render a procedurally textured room along a camera path into a TUM RGB-D "
        "folder: rgb/, depth/ (uint16, metres * 5000), rgb.txt, depth.txt, groundtruth.txt, "
        "calibration.txt (fx fy cx cy) and synthetic.json.",
    )
    parser.add_argument(
        "out",
        type=Path,
        metavar="OUT",
        help="folder to create (must not exist or be empty, unless --overwrite)",
    )
    parser.add_argument(
        "--path",
        default="loop",
        metavar="loop|line|FILE",
        help="camera path: 'loop' (a closed lap of about 13 m that returns to its start), 'line' "
        "(a traverse that never revisits a view) or a TUM/EuRoC trajectory file to follow, "
        "resampled at --rate and fitted into the room (default: loop)",
    )
    parser.add_argument(
        "--frames",
        type=int,
        default=400,
        help="number of frames (a FILE path may give fewer; default: 400)",
    )
    parser.add_argument("--rate", type=float, default=15.0, help="frame rate in Hz (default: 15)")
    parser.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seed of the room's layout and textures and of the path's wobble (default: 0)",
    )
    parser.add_argument(
        "--width", type=int, default=640, help="image width in pixels (default: 640)"
    )
    parser.add_argument(
        "--height", type=int, default=480, help="image height in pixels (default: 480)"
    )
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="replace OUT if it holds an earlier synthetic sequence",
    )
    parser.add_argument(
        "--exposure",
        type=float,
        default=0.0,
        metavar="SHARE",
        help="motion-blur each colour frame by the camera's motion over this share of the frame "
        "interval, 0-1 (default: 0, sharp)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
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
