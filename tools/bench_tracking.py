"""Tracking speed: frames per second and milliseconds per stage (flow, pose, factors, backend).

    .venv/bin/python tools/bench_tracking.py [PATH] [--frames N] [--backend isam2|batch]

Without PATH, the built-in synthetic loop sequence. Prints one table; mapping and loop closure off.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from mgslam.config import load_config
from mgslam.data.detect import detect_kind, open_sequence, preset_for
from mgslam.data.synthetic_cache import default_sequence
from mgslam.errors import MgslamError
from mgslam.slam import run_slam


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("path", nargs="?", help="sequence (default: the built-in synthetic loop)")
    parser.add_argument("--frames", type=int, default=150, help="frames to track (default 150)")
    parser.add_argument("--backend", default="isam2", choices=("isam2", "batch"))
    args = parser.parse_args()
    try:
        path = Path(args.path) if args.path else default_sequence()
        kind = detect_kind(path)
        preset = "synthetic" if args.path is None else preset_for(kind)
        config = load_config(
            preset,
            overrides=[
                {
                    "data": {"max_frames": args.frames},
                    "backend": {"kind": args.backend},
                    "loop": {"enabled": False},
                    "mapping": {"enabled": False},
                }
            ],
        )
        reader = open_sequence(path, kind=kind, width=config.data.width, height=config.data.height)
        with tempfile.TemporaryDirectory() as out:
            summary = run_slam(reader, config, Path(out), progress=True).summary
    except MgslamError as exc:
        print(f"bench_tracking: error: {exc}", file=sys.stderr)
        return 2
    frames = summary["frames"]
    print(
        f"sequence {summary['sequence']}: {frames} frames, {summary['keyframes']} keyframes, "
        f"backend {summary['backend']}"
    )
    print(f"{'stage':<10} {'ms/frame':>10}")
    for stage, seconds in sorted(summary["time_per_stage_s"].items()):
        print(f"{stage:<10} {1e3 * seconds / frames:>10.1f}")
    updates = summary["backend_update_ms"]
    print(f"{'total':<10} {1e3 * summary['time_s'] / frames:>10.1f}")
    print(f"frames per second: {summary['fps']:.2f}")
    print(
        f"backend update: median {updates['median']:.1f} ms, "
        f"max {updates['max']:.1f} ms over {updates['count']}"
    )
    print(f"peak memory: {summary['peak_memory_mb']:.0f} MiB")
    if summary.get("ate"):
        print(f"ATE RMSE (Sim(3)): {summary['ate']['ate.rmse']:.4f} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
