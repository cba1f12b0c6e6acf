"""Robustness of mgslam: bad input to every command, tracking failures, crash safety, a long
sequence and reproducibility. Runs every case and prints a table (case, outcome, figure); the exit
status is 1 when a case fails.

    nice -n 10 .venv/bin/python tools/robustness.py                 # everything but the long run
    nice -n 10 .venv/bin/python tools/robustness.py --only bad-input
    nice -n 10 .venv/bin/python tools/robustness.py --only long --long-seq DIR   # a TUM folder,
        # e.g. `mgslam synth --out DIR --frames 3000 --width 160 --height 120`

The cases live in tests/reliability_cases.py (tests/test_reliability.py runs them one test
each); this tool is the command line over them.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from reliability_cases import (  # noqa: E402  (the cases live under tests/)
    Inputs,
    Result,
    Scenes,
    check_atomic_write,
    check_bad_input,
    check_corrupt_frame_skipped,
    check_error_mid_run,
    check_hard_kill,
    check_interrupt,
    check_long,
    check_reproducible,
    check_stationary_euroc,
    check_tracking,
)


def format_table(results: list[Result]) -> str:
    """The results as a Markdown table."""
    rows = [("case", "outcome", "figure")] + [
        (
            r.case,
            ("PASS " if r.passed else "FAIL ") + r.outcome.replace("|", "/"),
            r.figure.replace("|", "/"),
        )
        for r in results
    ]
    widths = [max(len(row[k]) for row in rows) for k in range(3)]
    lines = [
        "| " + " | ".join(v.ljust(w) for v, w in zip(row, widths, strict=True)) + " |"
        for row in rows
    ]
    lines.insert(1, "|" + "|".join("-" * (w + 2) for w in widths) + "|")
    return "\n".join(lines)


GROUPS = ("bad-input", "tracking", "crash", "repro", "long")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=GROUPS, action="append", help="run only these groups")
    parser.add_argument("--work", type=Path, help="folder for inputs and runs (default: temp)")
    parser.add_argument("--long-seq", type=Path, help="TUM folder of the long sequence")
    parser.add_argument("--long-frames", type=int, default=0, help="frames of it (0: all)")
    parser.add_argument("--json", type=Path, help="also write the rows as JSON")
    args = parser.parse_args(argv)
    groups = set(args.only or [g for g in GROUPS if g != "long" or args.long_seq])
    if args.work is not None and args.work.exists() and any(args.work.iterdir()):
        parser.error(f"--work {args.work} is not empty (its inputs are made afresh)")
    with contextlib.ExitStack() as stack:
        work = args.work or Path(stack.enter_context(tempfile.TemporaryDirectory()))
        work.mkdir(parents=True, exist_ok=True)
        results: list[Result] = []
        scenes = None
        if "bad-input" in groups:
            inputs = Inputs(work / "inputs")
            results += check_bad_input(inputs)
            results.append(check_corrupt_frame_skipped(inputs))
        if groups & {"tracking", "crash", "repro"}:
            scenes = Scenes()
            base = scenes.sequence(scenes.plan("baseline"))
        if "tracking" in groups:
            results.append(check_stationary_euroc(work))
            results += check_tracking(work, scenes)
        if "crash" in groups:
            results += [
                check_interrupt(work, base),
                check_error_mid_run(work, base),
                check_hard_kill(work, base),
                check_atomic_write(work),
            ]
        if "repro" in groups:
            results.append(check_reproducible(work, base))
        if "long" in groups:
            if args.long_seq is None:
                parser.error("--only long needs --long-seq DIR")
            results.append(check_long(args.long_seq, work, args.long_frames))
        print(format_table(results))
        if args.json:
            args.json.write_text(json.dumps([r.__dict__ for r in results], indent=2) + "\n")
        failed = [r.case for r in results if not r.passed]
        print(f"{len(results) - len(failed)} of {len(results)} cases pass")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
