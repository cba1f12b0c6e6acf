"""``mgslam graph``: inspect a run's factor-graph snapshot (summary, dot, plot, residuals, flow
errors against ground truth)."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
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

    p = actions.add_parser(
        "flow-errors",
        help="each edge's flow against the ground truth's epipolar lines, by the edge's weight",
        description="The Sampson distance of every edge's measured target from the epipolar "
        "line that the ground-truth poses of its two frames give (no depth needed: an error of "
        "the flow itself), overall and binned by the edge's weight in the factors, with the rank "
        "correlation of weight and error.",
    )
    p.add_argument("run", metavar="RUN_DIR", help=run_help)
    p.add_argument(
        "--gt",
        metavar="FILE",
        help="ground-truth trajectory (TUM, EuRoC csv or KITTI; default: the ground truth of the "
        "sequence the run read, from its summary.json)",
    )
    p.add_argument(
        "--max-diff",
        type=_positive,
        default=0.02,
        metavar="S",
        help="largest time difference in seconds between a frame and its ground-truth pose",
    )
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    p.set_defaults(func=_flow_errors)


def _load(args: argparse.Namespace):
    from mgslam.inspect.graph import GraphSnapshot

    return GraphSnapshot.load(Path(args.run))


def _summary(args: argparse.Namespace) -> int:
    from mgslam.inspect.summary import format_summary, graph_summary

    summary = graph_summary(_load(args), worst=max(args.worst, 0))
    return _emit(summary, args.json, format_summary)


def _emit(figures: dict, as_json: bool, text: Callable[[dict], str]) -> int:
    """Print ``figures`` as JSON or as ``text`` formats them."""
    if as_json:
        json.dump(figures, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print(text(figures))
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


def _run_ground_truth(run: Path):
    """The ground truth of the sequence a run folder's summary.json names."""
    from mgslam.data.detect import reopen_input
    from mgslam.errors import MgslamError

    folder = run.parent if run.suffix == ".npz" else run
    summary = folder / "summary.json"
    try:
        source = json.loads(summary.read_text())["input"]
        reader = reopen_input(source, with_gt=True)
    except (OSError, ValueError, KeyError, TypeError):
        raise MgslamError(
            "no readable summary.json to find the ground truth; pass --gt FILE", summary
        ) from None
    except MgslamError as exc:
        raise MgslamError(f"{exc}; pass --gt FILE") from None
    gt = reader.ground_truth()
    if gt is None:
        raise MgslamError(f"{source['path']} has no ground truth; pass --gt FILE", summary)
    return gt


def _flow_errors(args: argparse.Namespace) -> int:
    from mgslam.inspect.flow_errors import (
        edge_flow_errors,
        flow_error_report,
        format_flow_error_report,
    )
    from mgslam.trajectory import read_trajectory

    snap = _load(args)
    gt = read_trajectory(args.gt) if args.gt else _run_ground_truth(Path(args.run))
    report = flow_error_report(edge_flow_errors(snap, gt, args.max_diff))
    return _emit(report, args.json, format_flow_error_report)
