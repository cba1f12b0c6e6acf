"""``mgslam eval``: ATE and RPE of an estimated trajectory against ground truth."""

from __future__ import annotations

import argparse
from typing import Any

from mgslam.cli.arguments import positive_int
from mgslam.eval.align import ALIGN_MODES
from mgslam.eval.metrics import evaluate_files, format_figures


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
    parser = subparsers.add_parser(
        "eval",
        help="ATE and RPE of an estimated trajectory against ground truth (as evo computes them)",
        description="Associate the poses of an estimated trajectory with ground truth by "
        "timestamp, align them (Umeyama, Sim(3) by default, as `evo_ape tum GT EST -as`) and "
        "print the absolute trajectory error (ATE) of the camera positions and the relative pose "
        "error (RPE). Files may be TUM, EuRoC csv, DPVO's EuRoC txt or KITTI; the format is "
        "detected.",
    )
    parser.add_argument("--gt", required=True, metavar="FILE", help="ground-truth trajectory")
    parser.add_argument("--est", required=True, metavar="FILE", help="estimated trajectory")
    parser.add_argument(
        "--align",
        choices=ALIGN_MODES,
        default="sim3",
        help="alignment of the estimate onto the ground truth: sim3 (rotation, translation, "
        "scale; right for monocular SLAM), se3 (no scale) or none (default: %(default)s)",
    )
    parser.add_argument(
        "--max-diff",
        type=_non_negative_seconds,
        default=0.01,
        metavar="S",
        help="largest time difference in seconds for two poses to be associated "
        "(default: %(default)s)",
    )
    parser.add_argument(
        "--delta",
        type=positive_int,
        default=1,
        metavar="N",
        help="RPE pose pairs are N associated frames apart (default: %(default)s)",
    )
    parser.add_argument("--json", metavar="FILE", help="also write the figures to FILE as JSON")
    parser.add_argument(
        "--plot",
        metavar="FILE",
        help="also write a PNG of both trajectories (top view, axes over time) to FILE",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Evaluate, print the table, write the requested files."""
    figures = evaluate_files(
        args.gt,
        args.est,
        align=args.align,
        max_diff=args.max_diff,
        delta=args.delta,
        json_path=args.json,
        plot_path=args.plot,
    )
    print(format_figures(figures))
    for label, path in (("figures", args.json), ("plot", args.plot)):
        if path is not None:
            print(f"wrote {label}: {path}")
    return 0
