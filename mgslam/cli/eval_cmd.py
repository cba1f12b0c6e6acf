"""``mgslam eval``: ATE and RPE of an estimated trajectory against ground truth."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from mgslam.cli import arguments as cli
from mgslam.errors import MgslamError
from mgslam.eval.align import ALIGN_MODES
from mgslam.eval.metrics import evaluate_trajectories, format_figures


def _non_negative_seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (value >= 0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"must be a non-negative number of seconds: {text!r}")
    return value


def register(subparsers: Any) -> None:
    """Add the ``eval`` subcommand."""
    parser = cli.add_command(
        subparsers,
        "eval",
        help="ATE and RPE of an estimated trajectory against ground truth (as evo computes them)",
        description="Associate the poses of an estimated trajectory with ground truth by "
        "timestamp, align them (Umeyama, Sim(3) by default, as `evo_ape tum GT EST -as`) and "
        "print the absolute trajectory error (ATE) of the camera positions and the relative pose "
        "error (RPE). Files may be TUM, EuRoC csv, DPVO's EuRoC txt or KITTI; the format is "
        "detected. Given a run folder, its trajectory.tum is the estimate and the ground truth "
        "of the sequence it read the reference.",
    )
    parser.add_argument(
        "run",
        nargs="?",
        metavar="RUN",
        help="run folder written by `mgslam run` (else both --gt and --est)",
    )
    parser.add_argument(
        "--gt", metavar="FILE", help="ground-truth trajectory (with RUN: its sequence's)"
    )
    parser.add_argument(
        "--est", metavar="FILE", help="estimated trajectory (with RUN: its trajectory.tum)"
    )
    parser.add_argument(
        "--align",
        choices=ALIGN_MODES,
        default="sim3",
        help="alignment of the estimate onto the ground truth: sim3 (rotation, translation, "
        "scale; right for monocular SLAM), se3 (no scale) or none",
    )
    parser.add_argument(
        "--max-diff",
        type=_non_negative_seconds,
        default=0.01,
        metavar="S",
        help="largest time difference in seconds for two poses to be associated",
    )
    parser.add_argument(
        "--delta",
        type=cli.positive_int,
        default=1,
        metavar="N",
        help="RPE pose pairs are N associated frames apart",
    )
    cli.add_json(parser)
    parser.add_argument(
        "--plot",
        metavar="FILE",
        help="also write a PNG of both trajectories (top view, axes over time) to FILE",
    )
    cli.add_output_flags(parser, quiet="no 'wrote' lines")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Evaluate, print the table (or the JSON on stdout), write the requested files."""
    from mgslam.trajectory import read_trajectory

    if args.run is None and (args.gt is None or args.est is None):
        raise MgslamError("give a run folder, or both --gt FILE and --est FILE")
    est_path = args.est or str(Path(args.run) / "trajectory.tum")
    cli.claim_outputs(args, args.json, args.plot)  # refused before the evaluation, not after
    if args.gt is not None:
        gt, gt_name = read_trajectory(args.gt), args.gt
    else:
        from mgslam.cli.run_folder import run_ground_truth

        gt, gt_name = run_ground_truth(args.run), f"ground truth of {args.run}"
    figures = evaluate_trajectories(
        gt,
        read_trajectory(est_path),
        gt_name,
        est_path,
        align=args.align,
        max_diff=args.max_diff,
        delta=args.delta,
        plot_path=args.plot,
    )
    if args.json != cli.STDOUT:
        print(format_figures(figures))
    cli.write_figures(args, figures)
    if args.plot is not None:
        cli.wrote(args, f"plot: {args.plot}")
    return 0
