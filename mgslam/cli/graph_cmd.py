"""``mgslam graph``: inspect a run's factor-graph snapshot (summary, dot, plot, residuals; flow
errors and pair headings against ground truth)."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mgslam.cli.arguments import positive_float, positive_int


def _frame_range(text: str) -> tuple[int | None, int | None]:
    from mgslam.inspect.dot import parse_frames

    try:
        return parse_frames(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(
            f"{exc} (use A:B, A: or :B, frame ids inclusive)"
        ) from None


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
        type=positive_float,
        default=1.0,
        help="arrow length factor (default 1: true pixels; residuals are often sub-pixel)",
    )
    p.set_defaults(func=_residuals)
    _register_ground_truth_actions(actions, run_help)


def _register_ground_truth_actions(actions: Any, run_help: str) -> None:
    """The actions that measure a run against ground truth."""
    p = actions.add_parser(
        "flow-errors",
        help="each edge's flow against the ground truth's epipolar lines, by the edge's weight",
        description="The Sampson distance of every edge's measured target from the epipolar "
        "line that the ground-truth poses of its two frames give (no depth needed: an error of "
        "the flow itself), overall and binned by the edge's weight in the factors, with the rank "
        "correlation of weight and error.",
    )
    p.add_argument("run", metavar="RUN_DIR", help=run_help)
    _ground_truth_arguments(p)
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    p.set_defaults(func=_flow_errors)

    p = actions.add_parser(
        "headings",
        help="each frame pair's direction of travel from its own flows and from the run's "
        "poses, against the ground truth's, by frame gap",
        description="For every (host, target) pair with enough edges: the direction of travel "
        "of the essential matrix its measured flows alone give and that of the run's "
        "poses, each as the angle to the ground truth's, and the flows' Sampson distances under "
        "the three motions; medians by frame gap. Flows nearer the truth than the run's poses: "
        "the optimization lost a translation the flows held.",
    )
    p.add_argument("run", metavar="RUN_DIR", help=run_help)
    _ground_truth_arguments(p)
    min_edges = "fewest weighted edges a pair needs (default 40; 5 at least)"
    p.add_argument("--min-edges", type=positive_int, default=40, metavar="N", help=min_edges)
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    p.set_defaults(func=_headings)


def _ground_truth_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--gt",
        metavar="FILE",
        help="ground-truth trajectory (TUM, EuRoC csv or KITTI; default: the ground truth of the "
        "sequence the run read, from its summary.json)",
    )
    p.add_argument(
        "--max-diff",
        type=positive_float,
        default=0.02,
        metavar="S",
        help="largest time difference in seconds between a frame and its ground-truth pose",
    )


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

    snap = _load(args)
    report = flow_error_report(edge_flow_errors(snap, _ground_truth(args), args.max_diff))
    return _emit(report, args.json, format_flow_error_report)


def _ground_truth(args: argparse.Namespace):
    from mgslam.trajectory import read_trajectory

    return read_trajectory(args.gt) if args.gt else _run_ground_truth(Path(args.run))


def _headings(args: argparse.Namespace) -> int:
    from mgslam.inspect.headings import format_heading_report, heading_report, pair_headings

    snap = _load(args)
    result = pair_headings(snap, _ground_truth(args), args.max_diff, max(args.min_edges, 5))
    return _emit(heading_report(result), args.json, format_heading_report)
