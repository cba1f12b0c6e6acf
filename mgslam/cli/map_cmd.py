"""``mgslam map``: refine a finished run's map (the paper's post-processing)."""

from __future__ import annotations

import argparse
from typing import Any

from mgslam.cli import arguments as cli
from mgslam.errors import MgslamError


def register(subparsers: Any) -> None:
    p = cli.add_command(
        subparsers,
        "map",
        help="refine a finished run's Gaussian map from its keyframes and optimized poses",
        description="Refine the run's map.ply (or build one from the keyframes' patches where the "
        "run had --no-map) over all keyframes, with density control, and per-keyframe exposures "
        "and pose refinement where the mapping settings turn them on. Writes map.ply (the old "
        "one kept until the new one is complete), map_refinement.csv and map_refinement.png (the "
        "held-out PSNR over steps), keyframes_refined.tum and exposure.json (where on) into the "
        "run folder, and its figures into summary.json (map_refinement).",
    )
    cli.add_run_folder(p, "run_dir")
    budget = p.add_mutually_exclusive_group()
    budget.add_argument(
        "--minutes", type=cli.positive_float, default=None, help="wall-time budget (default: 5)"
    )
    budget.add_argument("--steps", type=cli.positive_int, default=None, help="step budget")
    p.add_argument(
        "--held-out",
        type=int,
        default=8,
        metavar="N",
        help="frames between keyframes rendered to follow the refinement (0: none)",
    )
    cli.add_overrides(p, "mapping.exposure=channel (mapping keys only)")
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"), help="torch device")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=main)


def mapping_overrides(texts: list[str]) -> dict[str, Any]:
    """The ``mapping.*`` keys of ``--set`` overrides, range-checked; MgslamError for others."""
    from mgslam.config import load_config, parse_override

    values: dict[str, Any] = {}
    for text in texts:
        nested = parse_override(text)
        if set(nested) != {"mapping"}:
            raise MgslamError(f"only mapping.* keys can be set here, not {text!r}", "--set")
        values.update(nested["mapping"])
    checked = load_config(overrides=[{"mapping": values}])["mapping"]
    return {k: checked[k] for k in values}


def main(args: argparse.Namespace) -> int:
    from mgslam.device import resolve_device
    from mgslam.mapping.postprocess import MapRefinement
    from mgslam.runfolder import editing

    device = str(resolve_device(args.device))
    overrides = mapping_overrides(args.overrides)
    minutes = args.minutes if args.minutes is not None else (None if args.steps else 5.0)
    seconds = 60.0 * minutes if minutes else 0.0
    with editing(args.run_dir):  # no run writes the folder meanwhile
        refinement = MapRefinement(args.run_dir, overrides, device=device, held_out=args.held_out)
        refinement.run(steps=args.steps or 0, seconds=seconds, progress=not args.quiet)
        record = refinement.write()
    before, after = record["held_out_psnr_before"], record["held_out_psnr_after"]
    held = (
        f", held-out PSNR {before:.2f} -> {after:.2f} dB (1/2 resolution)"
        if before is not None and after is not None
        else ""
    )
    ate = record.get("keyframe_ate")
    ate_text = (
        f"; keyframe ATE {100 * ate['tracker_m']:.2f} cm tracked, "
        f"{100 * ate['refined_m']:.2f} cm refined"
        if ate
        else ""
    )
    if args.quiet:
        return 0
    print(
        f"map: {record['steps']} steps in {record['seconds']:.0f} s, {record['gaussians']} "
        f"Gaussians{held}{ate_text}"
    )
    cli.wrote(args, args.run_dir)
    return 0
