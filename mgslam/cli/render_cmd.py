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
from mgslam.cli.arguments import (
    add_command,
    add_output_flags,
    add_run_folder,
    new_output,
    positive_int,
)
from mgslam.errors import MgslamError


def register(subparsers: Any) -> None:
    p = add_command(
        subparsers,
        "render",
        help="render a run's map.ply at the poses of its trajectory.tum",
        description="Render the Gaussian map of a run folder at every N-th estimated pose "
        "(trajectory.tum) and write PNGs named by timestamp.",
    )
    add_run_folder(p, "run_dir")
    p.add_argument("--every", type=positive_int, default=1, metavar="N", help="every N-th pose")
    p.add_argument("--out", metavar="DIR", help="output folder (default RUN/renders)")
    add_output_flags(p, quiet="no progress bar", overwrite="write into a DIR that holds files")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from mgslam.mapping.evaluation import load_run, render_pose

    run = load_run(args.run_dir)
    out = new_output(Path(args.out) if args.out else run.root / "renders", args.overwrite)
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
