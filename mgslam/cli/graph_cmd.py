"""``mgslam graph``: inspect a run's factor-graph snapshot (summary, dot, plot, residuals; flow
errors and pair headings against ground truth)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mgslam.cli import arguments as cli

ACTIONS = ("summary", "dot", "plot", "residuals", "flow-errors", "headings")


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
    parser = cli.add_command(
        subparsers,
        "graph",
        help="inspect a run's factor graph: " + ", ".join(ACTIONS),
        description="Inspect the factor-graph snapshot (graph.npz) a run folder holds.",
    )
    actions = parser.add_subparsers(
        dest="action", metavar="{" + ",".join(ACTIONS) + "}", required=True
    )

    p = cli.add_command(
        actions,
        "summary",
        help="variables, factors by kind and batch, errors, confidences, iSAM2 statistics",
    )
    cli.add_run_folder(p, snapshot=True)
    cli.add_json(p, "the summary")
    p.add_argument(
        "--worst", type=int, default=8, metavar="N", help="list the N batches of largest error"
    )
    cli.add_output_flags(p, quiet="no 'wrote' line")
    p.set_defaults(func=_summary)

    p = cli.add_command(actions, "dot", help="the pose-level graph as Graphviz DOT")
    cli.add_run_folder(p, snapshot=True)
    p.add_argument("--out", metavar="FILE", help="DOT file to write (default: standard output)")
    cli.add_output_flags(p, quiet="no 'wrote' line")
    p.add_argument(
        "--frames",
        type=_frame_range,
        default=(None, None),
        metavar="A:B",
        help="only keyframes with ids from A to B (inclusive; either side may be left out)",
    )
    p.set_defaults(func=_dot)

    p = cli.add_command(
        actions,
        "plot",
        help="PNGs: sparsity pattern, per-batch error over time, trajectory with loops",
    )
    cli.add_run_folder(p, snapshot=True)
    p.add_argument("--out", required=True, metavar="DIR", help="folder for the PNGs")
    cli.add_output_flags(p, quiet="no 'wrote' lines", overwrite="replace the PNGs in DIR")
    p.set_defaults(func=_plot)

    p = cli.add_command(
        actions, "residuals", help="one keyframe's patch residuals drawn on its image (PNG)"
    )
    cli.add_run_folder(p, snapshot=True)
    p.add_argument("frame", type=int, metavar="FRAME", help="keyframe id (input frame index)")
    p.add_argument("--out", required=True, metavar="FILE", help="PNG to write")
    p.add_argument(
        "--scale",
        type=cli.positive_float,
        default=1.0,
        help="arrow length factor (1: true pixels; residuals are often sub-pixel)",
    )
    cli.add_output_flags(p, quiet="no 'wrote' line")
    p.set_defaults(func=_residuals)
    _register_ground_truth_actions(actions)


def _register_ground_truth_actions(actions: Any) -> None:
    """The actions that measure a run against ground truth."""
    p = cli.add_command(
        actions,
        "flow-errors",
        help="each edge's flow against the ground truth's epipolar lines, by the edge's weight",
        description="The Sampson distance of every edge's measured target from the epipolar "
        "line that the ground-truth poses of its two frames give (no depth needed: an error of "
        "the flow itself), overall and binned by the edge's weight in the factors, with the rank "
        "correlation of weight and error.",
    )
    cli.add_run_folder(p, snapshot=True)
    _ground_truth_arguments(p)
    cli.add_json(p)
    cli.add_output_flags(p, quiet="no 'wrote' line")
    p.set_defaults(func=_flow_errors)

    p = cli.add_command(
        actions,
        "headings",
        help="each frame pair's direction of travel from its own flows and from the run's "
        "poses, against the ground truth's, by frame gap",
        description="For every (host, target) pair with enough edges: the direction of travel "
        "of the essential matrix its measured flows alone give and that of the run's "
        "poses, each as the angle to the ground truth's, and the flows' Sampson distances under "
        "the three motions; medians by frame gap. Flows nearer the truth than the run's poses: "
        "the optimization lost a translation the flows held.",
    )
    cli.add_run_folder(p, snapshot=True)
    _ground_truth_arguments(p)
    min_edges = "fewest weighted edges a pair needs (5 at least)"
    p.add_argument("--min-edges", type=cli.positive_int, default=40, metavar="N", help=min_edges)
    cli.add_json(p)
    cli.add_output_flags(p, quiet="no 'wrote' line")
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
        type=cli.positive_float,
        default=0.02,
        metavar="S",
        help="largest time difference in seconds between a frame and its ground-truth pose",
    )


def _load(args: argparse.Namespace):
    from mgslam.inspect.graph import GraphSnapshot

    return GraphSnapshot.load(Path(args.run))


def _summary(args: argparse.Namespace) -> int:
    from mgslam.inspect.summary import format_summary, graph_summary

    cli.claim_outputs(args, args.json)
    summary = graph_summary(_load(args), worst=max(args.worst, 0))
    return _emit(args, summary, format_summary)


def _emit(args: argparse.Namespace, figures: dict, text: Callable[[dict], str]) -> int:
    """``figures`` as ``--json`` asks (a file or stdout), else printed as ``text`` formats them."""
    if args.json is None:
        print(text(figures))
    else:
        cli.write_figures(args, figures)
    return 0


def _dot(args: argparse.Namespace) -> int:
    from mgslam.atomic import atomic_open
    from mgslam.inspect.dot import graph_dot

    out = None if args.out is None else cli.new_output(args.out, args.overwrite)
    first, last = args.frames
    text = graph_dot(_load(args), first, last)
    if out is None:
        sys.stdout.write(text)
        return 0
    with atomic_open(out, "w") as handle:
        handle.write(text)
    cli.wrote(args, str(out))
    return 0


def _plot(args: argparse.Namespace) -> int:
    from mgslam.inspect.plots import PLOT_NAMES, write_plots

    for name in PLOT_NAMES:
        cli.new_output(Path(args.out) / name, args.overwrite)
    for path in write_plots(_load(args), Path(args.out)):
        cli.wrote(args, str(path))
    return 0


def _residuals(args: argparse.Namespace) -> int:
    from mgslam.inspect.residual_image import draw_residuals

    out = cli.new_output(args.out, args.overwrite)
    count = draw_residuals(_load(args), args.frame, out, args.scale)
    cli.wrote(args, f"{out} ({count} edges)")
    return 0


def _flow_errors(args: argparse.Namespace) -> int:
    from mgslam.inspect.flow_errors import (
        edge_flow_errors,
        flow_error_report,
        format_flow_error_report,
    )

    cli.claim_outputs(args, args.json)
    snap = _load(args)
    report = flow_error_report(edge_flow_errors(snap, _ground_truth(args), args.max_diff))
    return _emit(args, report, format_flow_error_report)


def _ground_truth(args: argparse.Namespace):
    from mgslam.cli.run_folder import run_ground_truth
    from mgslam.trajectory import read_trajectory

    return read_trajectory(args.gt) if args.gt else run_ground_truth(args.run)


def _headings(args: argparse.Namespace) -> int:
    from mgslam.inspect.headings import format_heading_report, heading_report, pair_headings

    cli.claim_outputs(args, args.json)
    snap = _load(args)
    result = pair_headings(snap, _ground_truth(args), args.max_diff, max(args.min_edges, 5))
    return _emit(args, heading_report(result), format_heading_report)
