"""``mgslam query``: rank a run's keyframes by CLIP similarity to a text, optional contact sheet."""

from __future__ import annotations

import argparse
from pathlib import Path

from mgslam.cli import arguments as cli
from mgslam.errors import MgslamError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = cli.add_command(
        subparsers,
        "query",
        help="find the keyframes of a run that match a text (CLIP)",
        description="Rank the keyframes of a run folder by CLIP text-image similarity and print "
        "timestamp, pose (TUM: tx ty tz qx qy qz qw), image path and score of the best ones.",
    )
    cli.add_run_folder(p, "run_dir")
    p.add_argument("text", metavar="TEXT", help='what to look for, e.g. "a red chair"')
    p.add_argument("--top", type=int, default=5, metavar="K", help="how many")
    p.add_argument("--sheet", metavar="FILE", help="also write a contact-sheet PNG of the hits")
    cli.add_json(p, "the hits (rank, score, timestamp, pose, image)")
    cli.add_output_flags(p, quiet="no 'wrote' line")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from mgslam.geometry import rot_to_quat
    from mgslam.loop.index import INDEX_NAME, KeyframeIndex
    from mgslam.loop.query import contact_sheet, embedder_for, query

    if args.top < 1:
        raise MgslamError(f"--top must be 1 or more, got {args.top}")
    if not args.text.strip():
        raise MgslamError("the query text is empty")
    run_dir = Path(args.run_dir)
    if not run_dir.is_dir():
        raise MgslamError("no such run folder", run_dir)
    cli.claim_outputs(args, args.sheet, args.json)
    index_path = run_dir / INDEX_NAME
    index = KeyframeIndex.read(index_path)
    embedder = embedder_for(index, index_path)
    hits = query(index, embedder, args.text, args.top)
    if not hits:
        raise MgslamError("the run has no keyframes to search", index_path)
    rows = [
        {
            "rank": hit.rank,
            "score": float(hit.score),
            "timestamp": float(hit.timestamp),
            "pose": [float(v) for v in (*hit.pose[:3, 3], *rot_to_quat(hit.pose[:3, :3]))],
            "image": None if hit.path is None else str(hit.path),
        }
        for hit in hits
    ]
    if args.json != cli.STDOUT:
        print(f"{'rank':>4} {'score':>7} {'timestamp':>12}  pose (tx ty tz qx qy qz qw)  image")
    for row in rows if args.json != cli.STDOUT else ():
        pose = " ".join(f"{v:.4f}" for v in row["pose"])
        stamp = f"{row['timestamp']:>12.6f}"
        print(f"{row['rank']:>4} {row['score']:>7.4f} {stamp}  {pose}  {row['image'] or '-'}")
    cli.write_figures(args, rows)
    if args.sheet:
        contact_sheet(index, hits, Path(args.sheet), run_dir)
        cli.wrote(args, args.sheet)
    return 0
