"""Speed as a ratio to a classical reference workload timed interleaved with ours.

Runs reference, ours, reference, ... (``--pairs`` runs of ours), prints each pair and the medians
(ours/reference ratio, frames/s, start-up time to the first tracked frame), and writes the record
to docs/results/ (``--record FILE``; ``--no-record`` to skip). Without ``--sequence``: the
built-in loop.

    .venv/bin/python tools/speed.py                       # built-in loop, tracking only
    .venv/bin/python tools/speed.py --pairs 3 -- --no-loop
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mgslam.bench.record import write_table_record
from mgslam.bench.speed import interleaved, summarize
from mgslam.data.synthetic_cache import default_sequence
from mgslam.errors import MgslamError

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--sequence", type=Path, help="sequence folder (default: the built-in loop)"
    )
    parser.add_argument("--pairs", type=int, default=3, help="runs of ours (default 3)")
    parser.add_argument("--record", type=Path, help="record file (default docs/results/speed.json)")
    parser.add_argument("--no-record", action="store_true", help="write no record")
    parser.add_argument("extra", nargs="*", help="more arguments for mgslam run (after --)")
    args = parser.parse_args(argv)
    if args.pairs < 1:
        parser.error("--pairs must be at least 1")
    try:
        sequence = args.sequence or default_sequence()
        pairs = interleaved(sequence, args.pairs, args.extra)
    except MgslamError as exc:
        print(f"speed: {exc}", file=sys.stderr)
        return 2
    rows = []
    for i, p in enumerate(pairs):
        startup = f"{p.startup_s:.2f} s" if p.startup_s is not None else "-"
        ate = f"{p.ate_m * 100:.2f} cm" if p.ate_m is not None else "-"
        rows.append(
            [
                i,
                round(p.ours_fps, 1),
                *(round(r, 1) for r in p.reference_fps),
                round(p.ratio, 3),
                startup,
                ate,
            ]
        )
        print(
            f"pair {i}: ours {p.ours_fps:.1f} frames/s, reference {p.reference_fps[0]:.1f} / "
            f"{p.reference_fps[1]:.1f}, ratio {p.ratio:.3f}, start-up {startup}, ATE {ate}"
        )
    s = summarize(pairs)
    startup = f"{s['startup_s']:.2f} s" if s["startup_s"] is not None else "-"
    print(
        f"median: ratio {s['ratio']:.3f} (ours {s['ours_fps']:.1f}, reference "
        f"{s['reference_fps']:.1f} frames/s), start-up {startup}"
    )
    rows.append(
        [
            "median",
            round(s["ours_fps"], 1),
            round(s["reference_fps"], 1),
            "",
            round(s["ratio"], 3),
            startup,
            "",
        ]
    )
    if not args.no_record:
        command = " ".join(["tools/speed.py", *(argv if argv is not None else sys.argv[1:])])
        columns = [
            "pair", "ours fps", "reference before", "reference after", "ratio", "start-up", "ATE",
        ]  # fmt: skip
        path = args.record or ROOT / "docs" / "results" / "speed.json"
        written = write_table_record(
            path, command, ROOT, columns, rows, summary=s, sequence=str(sequence)
        )
        print(f"wrote {written}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
