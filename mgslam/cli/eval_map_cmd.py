"""``mgslam eval-map``: PSNR, SSIM and LPIPS of a run's map against its input frames."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from mgslam.cli import arguments as cli


def register(subparsers: Any) -> None:
    p = cli.add_command(
        subparsers,
        "eval-map",
        help="rendering quality (PSNR, SSIM, LPIPS) of a run's map against the input frames",
        description="Render the run's map.ply at the estimated pose of every N-th tracked frame "
        "(keyframes and the others) and compare with the input image. LPIPS needs the lpips "
        "package and its AlexNet weights; without them it is reported unavailable.",
    )
    cli.add_run_folder(p, "run_dir")
    p.add_argument(
        "--every", type=cli.positive_int, default=5, metavar="N", help="every N-th frame"
    )
    cli.add_json(p, "the figures and per-frame rows")
    p.add_argument("--no-lpips", action="store_true", help="skip LPIPS")
    p.add_argument(
        "--sheet",
        metavar="FILE.png",
        help="also write a contact sheet: input | render | error of a few frames between keyframes",
    )
    cli.add_output_flags(p, quiet="no 'wrote' lines")
    p.set_defaults(func=main)


def _fmt(value: float | None, digits: int) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def main(args: argparse.Namespace) -> int:
    from mgslam.mapping.evaluation import contact_sheet, evaluate_map, load_run, write_sheet

    cli.claim_outputs(args, args.json, args.sheet)
    run = load_run(args.run_dir)
    result = evaluate_map(run, every=args.every, use_lpips=not args.no_lpips)
    if args.json != cli.STDOUT:
        print(f"poses: {result['poses']}; exposure: {result['exposure']}")
    for name in ("all", "non_keyframes", "keyframes") if args.json != cli.STDOUT else ():
        g = result[name]
        print(
            f"{name:>13}: {g['frames']:4d} frames  PSNR {_fmt(g['psnr'], 2)} dB  "
            f"SSIM {_fmt(g['ssim'], 4)}  LPIPS {_fmt(g['lpips'], 4)}"
        )
    if result["lpips_unavailable"] and not args.no_lpips:
        print(f"LPIPS unavailable: {result['lpips_unavailable']}", file=sys.stderr)
    cli.write_figures(args, result)
    if args.sheet:
        write_sheet(args.sheet, contact_sheet(run))
        cli.wrote(args, args.sheet)
    return 0
