"""``mgslam graph``: inspect a run's factor-graph snapshot (summary, dot, plot, residuals)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any


def _frame_range(text: str) -> tuple[int | None, int | None]:
    from mgslam.inspect.dot import parse_frames

    try:
        return parse_frames(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(
            f"{exc} (use A:B, A: or :B, frame ids inclusive)"
        ) from None


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be positive: {text!r}")
    return value


def register(subparsers: Any) -> None:
    """Add the ``graph`` subcommand and its actions."""
    parser = subparsers.add_parser(
        "graph",
        help="inspect a run's factor graph (summary, Graphviz DOT, plots, residual images)",
        description="Inspect the factor-graph snapshot (graph.npz) a run folder holds.",
    )
    actions = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    run_help = "run folder (or its graph.npz)"

    p = actions.add_parser(
        "summary",
        help="variables, factors by kind and batch, errors, confidences, iSAM2 statistics",
    )
    p.add_argument("run", metavar="RUN_DIR", help=run_help)
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument(
        "--worst", type=int, default=8, metavar="N", help="list the N batches of largest error"
    )
    p.set_defaults(func=_summary)

    p = actions.add_parser("dot", help="the pose-level graph as Graphviz DOT on standard output")
    p.add_argument("run", metavar="RUN_DIR", help=run_help)
    p.add_argument(
        "--frames",
        type=_frame_range,
        default=(None, None),
        metavar="A:B",
        help="only keyframes with ids from A to B (inclusive; either side may be left out)",
    )
    p.set_defaults(func=_dot)

    p = actions.add_parser(
        "plot", help="PNGs: sparsity pattern, per-batch error over time, trajectory with loops"
    )
    p.add_argument("run", metavar="RUN_DIR", help=run_help)
    p.add_argument("--out", required=True, metavar="DIR", help="folder for the PNGs")
    p.set_defaults(func=_plot)

    p = actions.add_parser(
        "residuals", help="one keyframe's patch residuals drawn on its image (PNG)"
    )
    p.add_argument("run", metavar="RUN_DIR", help=run_help)
    p.add_argument("frame", type=int, metavar="FRAME", help="keyframe id (input frame index)")
    p.add_argument("--out", required=True, metavar="FILE", help="PNG to write")
    p.add_argument(
        "--scale",
        type=_positive,
        default=1.0,
        help="arrow length factor (default 1: true pixels; residuals are often sub-pixel)",
    )
    p.set_defaults(func=_residuals)


def _load(args: argparse.Namespace):
    from mgslam.inspect.graph import GraphSnapshot

    return GraphSnapshot.load(Path(args.run))


def _summary(args: argparse.Namespace) -> int:
    from mgslam.inspect.summary import format_summary, graph_summary

    summary = graph_summary(_load(args), worst=max(args.worst, 0))
    if args.json:
        json.dump(summary, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print(format_summary(summary))
    return 0


def _dot(args: argparse.Namespace) -> int:
    from mgslam.inspect.dot import graph_dot

    first, last = args.frames
    sys.stdout.write(graph_dot(_load(args), first, last))
    return 0


def _plot(args: argparse.Namespace) -> int:
    from mgslam.inspect.plots import write_plots

    for path in write_plots(_load(args), Path(args.out)):
        print(f"wrote {path}")
    return 0


def _residuals(args: argparse.Namespace) -> int:
    from mgslam.inspect.residual_image import draw_residuals

    count = draw_residuals(_load(args), args.frame, Path(args.out), args.scale)
    print(f"wrote {args.out} ({count} edges)")
    return 0
