"""Benchmark: our system and its peers (ORB VO, DSO, COLMAP) on synthetic sequences, one table.

    .venv/bin/python tools/benchmark.py [--quick] [--trials N] [--jobs N] [--frames N]
        [--size WxH] [--sequences a,b] [--systems a,b] [--cache DIR] [--ray ADDRESS]
        [--record FILE | --no-record]

Sequences (rendered once into --cache): loop-room (the 400-frame loop), tum-fr1-xyz and
euroc-v1_01 (their ground-truth motion in the synthetic room), long-loop (three laps).
Systems: ours (loop closure and mapping on), ours-noloop (both off), orb-vo, dso (its binary,
built by tools/peers/build_dso.sh; left out of the default list where it is missing), colmap (on
our keyframes). Each figure is the median over the trials; every trial runs in its own process.
The result goes on record as JSON under docs/results/ (machine, commit, command, summary rows,
trials; see mgslam/bench/record.py), which tools/readme_tables.py turns into README tables.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import shlex
import sys
from pathlib import Path
from typing import Any

from mgslam.bench.benchmark import (
    DATA_ENV,
    BenchConfig,
    default_sequences,
    run_benchmark,
    spec_dict,
)
from mgslam.bench.dso import dso_binary
from mgslam.bench.record import make_record, write_record
from mgslam.bench.summary import SYSTEMS, format_table, records_json, summarize
from mgslam.config import parse_override
from mgslam.errors import MgslamError


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be WIDTHxHEIGHT, not {text!r}") from None
    if not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise argparse.ArgumentTypeError(f"size out of range: {text}")
    return w, h


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, not {value}")
    return value


ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results"


def _default_data() -> Path:
    """$MGSLAM_DATA, else the checkout's sibling ``shared/data`` folder."""
    env = os.environ.get(DATA_ENV, "")
    return Path(env) if env else ROOT.parent / "shared" / "data"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="smoke run: 60 frames, 320x240, 1 trial")
    p.add_argument("--trials", type=_positive, help="trials per sequence and system (default 5)")
    p.add_argument("--jobs", type=_positive, default=1, help="parallel trial processes")
    p.add_argument("--frames", type=int, help="frames per sequence (default: all)")
    p.add_argument("--size", type=_size, help="image size WxH (default 640x480)")
    p.add_argument("--threads", type=_positive, default=1, help="threads per trial (default 1)")
    p.add_argument("--sequences", help="comma-separated subset of the sequences")
    p.add_argument("--systems", help=f"comma-separated subset of {','.join(SYSTEMS)}")
    p.add_argument(
        "--cache", type=Path, default=Path("~/.cache/mgslam/bench"), help="rendered sequences"
    )
    p.add_argument(
        "--shared",
        type=Path,
        default=_default_data(),
        help="reference data folder (default: $MGSLAM_DATA, else ../shared/data)",
    )
    p.add_argument("--ray", metavar="ADDRESS", help="run the trials on this Ray cluster")
    p.add_argument("--colmap-stride", type=_positive, default=5, help="without our keyframes")
    p.add_argument("--seed", type=int, default=0, help="seed of trial 0 (trial i: seed + i)")
    p.add_argument("--json", type=Path, help="also write every trial's figures here")
    p.add_argument(
        "--record",
        type=Path,
        help=f"the result file (default {RESULTS.relative_to(ROOT)}/benchmark-DATE.json; "
        "--quick: none); tools/readme_tables.py builds README tables from these",
    )
    p.add_argument("--no-record", action="store_true", help="write no result file")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config key of ours, e.g. --set mapping.final_seconds=60",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p.parse_args(argv)


def _flat_override(text: str) -> tuple[str, Any]:
    """``a.b=value`` as ("a.b", parsed value)."""
    key, node = [], parse_override(text)
    while isinstance(node, dict):
        ((name, node),) = node.items()
        key.append(name)
    return ".".join(key), node


def config_from(args: argparse.Namespace) -> BenchConfig:
    """The BenchConfig the arguments ask for."""
    sequences = default_sequences(args.shared)
    if args.sequences:
        wanted = [s.strip() for s in args.sequences.split(",") if s.strip()]
        known = {s.name: s for s in sequences}
        for name in wanted:
            if name not in known:
                raise MgslamError(f"unknown sequence {name!r} (known: {', '.join(known)})")
        sequences = [known[n] for n in wanted]
    systems = SYSTEMS
    if args.systems:
        systems = tuple(s.strip() for s in args.systems.split(",") if s.strip())
    else:
        try:
            dso_binary()
        except MgslamError as exc:
            systems = tuple(s for s in SYSTEMS if s != "dso")
            print(f"benchmark: dso left out: {exc}", file=sys.stderr)
    width, height = args.size or ((320, 240) if args.quick else (640, 480))
    frames = args.frames if args.frames is not None else (60 if args.quick else 0)
    if frames < 0 or frames == 1:
        raise MgslamError(f"--frames must be 0 (all) or at least 2, not {frames}")
    return BenchConfig(
        sequences=sequences,
        systems=systems,
        trials=args.trials or (1 if args.quick else 5),
        overrides=tuple(_flat_override(text) for text in args.set),
        max_frames=frames,
        width=width,
        height=height,
        threads=args.threads,
        cache=args.cache.expanduser(),
        jobs=args.jobs,
        executor="ray" if args.ray else "process",
        ray_address=args.ray,
        colmap_stride=args.colmap_stride,
        seed=args.seed,
        progress=not args.quiet,
    )


def record_path(args: argparse.Namespace) -> Path | None:
    """Where the result file goes: --record, else a dated file under docs/results (not --quick)."""
    if args.no_record or (args.quick and args.record is None):
        return None
    if args.record is not None:
        return args.record
    return RESULTS / f"benchmark-{dt.datetime.now(dt.UTC):%Y%m%d-%H%M%S}.json"


def write_result(path: Path, cfg: BenchConfig, records: list[dict], argv: list[str]) -> Path:
    """The benchmark's result record: its settings, summary rows and trials, with provenance."""
    settings = {
        "width": cfg.width,
        "height": cfg.height,
        "max_frames": cfg.max_frames,
        "trials": cfg.trials,
        "threads": cfg.threads,
        "jobs": cfg.jobs,
        "seed": cfg.seed,
        "systems": list(cfg.systems),
        "sequences": [spec_dict(s) for s in cfg.sequences],
        "overrides": [list(o) for o in cfg.overrides],
    }
    record = make_record(
        "benchmark",
        shlex.join(["tools/benchmark.py", *argv]),
        ROOT,
        settings=settings,
        rows=summarize(records),
        records=records_json(records),
    )
    return write_record(path, record)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse_args(argv)
    try:
        cfg = config_from(args)
        records = run_benchmark(cfg)
        if args.json:
            from mgslam.atomic import write_json

            write_json(args.json, records_json(records))
        path = record_path(args)
        if path is not None:
            print(f"result record: {write_result(path, cfg, records, argv)}")
    except MgslamError as exc:
        print(f"benchmark: error: {exc}", file=sys.stderr)
        return 2
    print(
        f"{cfg.width}x{cfg.height}, {cfg.max_frames or 'all'} frames, median of {cfg.trials} "
        f"trial(s), {cfg.threads} thread(s) per trial"
    )
    print(format_table(summarize(records)))
    failed = [r for r in records if r.get("error")]
    for r in failed:
        print(f"failed: {r['sequence']} {r['system']} trial {r['trial']}: {r['error']}")
    if failed and not args.quiet:
        print(json.dumps(records_json(failed)[:1], indent=1), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
