"""``mgslam render``: render a run's Gaussian map at its estimated poses."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from mgslam.atomic import atomic_open
from mgslam.cli.arguments import positive_int
from mgslam.errors import MgslamError


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "render",
        help="render a run's map.ply at the poses of its trajectory.tum",
        description="Render the Gaussian map of a run folder at every N-th estimated pose "
        "(trajectory.tum) and write PNGs named by timestamp.",
    )
    p.add_argument("run_dir", metavar="RUN_DIR", help="run folder written by `mgslam run`")
    p.add_argument("--every", type=positive_int, default=1, metavar="N", help="every N-th pose")
    p.add_argument("--out", metavar="DIR", help="output folder (default RUN_DIR/renders)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from mgslam.mapping.evaluation import load_run, render_pose

    run = load_run(args.run_dir)
    out = Path(args.out) if args.out else run.root / "renders"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise MgslamError(f"cannot create output folder: {exc.strerror}", out) from None
    indices = range(0, len(run.trajectory), args.every)
    for i in tqdm(indices, desc="rendering", unit="view", disable=args.quiet, file=sys.stderr):
        rgb = render_pose(run, run.trajectory.poses[i], run.trajectory.timestamps[i])
        ok, png = cv2.imencode(".png", (rgb[:, :, ::-1] * 255 + 0.5).astype(np.uint8))
        if not ok:
            raise MgslamError("cannot encode image", out)
        with atomic_open(out / f"{run.trajectory.timestamps[i]:.6f}.png", "wb") as handle:
            handle.write(png.tobytes())
    print(f"rendered {len(indices)} views of {len(run.snapshot)} Gaussians into {out}")
    return 0
