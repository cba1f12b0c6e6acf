"""``mgslam query``: rank a run's keyframes by CLIP similarity to a text, optional contact sheet."""

from __future__ import annotations

import argparse
from pathlib import Path

from mgslam.errors import MgslamError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "query",
        help="find the keyframes of a run that match a text (CLIP)",
        description="Rank the keyframes of a run folder by CLIP text-image similarity and print "
        "timestamp, pose (TUM: tx ty tz qx qy qz qw), image path and score of the best ones.",
    )
    p.add_argument("run_dir", metavar="RUN_DIR", help="run folder written by `mgslam run`")
    p.add_argument("text", metavar="TEXT", help='what to look for, e.g. "a red chair"')
    p.add_argument("--top", type=int, default=5, metavar="K", help="how many (default 5)")
    p.add_argument("--sheet", metavar="FILE", help="also write a contact-sheet PNG of the hits")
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
    index_path = run_dir / INDEX_NAME
    index = KeyframeIndex.read(index_path)
    embedder = embedder_for(index, index_path)
    hits = query(index, embedder, args.text, args.top)
    if not hits:
        raise MgslamError("the run has no keyframes to search", index_path)
    print(f"{'rank':>4} {'score':>7} {'timestamp':>12}  pose (tx ty tz qx qy qz qw)  image")
    for hit in hits:
        q = rot_to_quat(hit.pose[:3, :3])
        pose = " ".join(f"{v:.4f}" for v in (*hit.pose[:3, 3], *q))
        print(f"{hit.rank:>4} {hit.score:>7.4f} {hit.timestamp:>12.6f}  {pose}  {hit.path or '-'}")
    if args.sheet:
        contact_sheet(index, hits, Path(args.sheet), run_dir)
        print(f"wrote {args.sheet}")
    return 0
