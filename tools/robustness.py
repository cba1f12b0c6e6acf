"""Robustness of mgslam: bad input to every command, tracking failures, crash safety, faults
(interrupts, kills, concurrent writers and renderers, damaged frames), a long sequence and
reproducibility. Runs every case and prints a table (case, outcome, figure); the exit status is 1
when a case fails.

    nice -n 10 .venv/bin/python tools/robustness.py                 # everything but the long run
    nice -n 10 .venv/bin/python tools/robustness.py --only bad-input
    nice -n 10 .venv/bin/python tools/robustness.py --only faults --repeat 5   # each fault case
        # five times, start-up interrupts at 0.1 to 3 s; --builtin adds two concurrent runs of the
        # built-in sequence into an empty cache (renders 400 frames: minutes)
    nice -n 10 .venv/bin/python tools/robustness.py --only long --long-seq DIR   # a TUM folder,
        # e.g. `mgslam synth --out DIR --frames 3000 --width 160 --height 120`

The cases live in tests/reliability_cases.py and tests/fault_cases.py (tests/test_reliability.py
and tests/test_faults.py run them one test each); this tool is the command line over them.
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


GROUPS = ("bad-input", "tracking", "crash", "faults", "repro", "long")
STARTUP_DELAYS = (0.1, 0.3, 0.6, 1.0, 1.5, 2.0, 3.0)  # s: start-up interrupts of --only faults


def fault_results(work: Path, repeat: int, builtin: bool) -> list[Result]:
    """Every fault case ``repeat`` times (each in a fresh folder), start-up interrupts at
    STARTUP_DELAYS; with ``builtin`` two concurrent runs of the built-in sequence."""
    import signal

    import fault_cases as fc

    seq = fc.write_sequence(work / "faults-seq", frames=24, laps=3)
    long_seq = fc.write_sequence(work / "faults-long", frames=40, laps=10)  # 780 frames
    results: list[Result] = []
    for k in range(repeat):
        w = work / f"faults-{k}"
        w.mkdir()
        results += [
            fc.check_interrupt_tracking(w, seq, signal.SIGINT),
            fc.check_interrupt_tracking(w, seq, signal.SIGTERM),
            fc.check_double_interrupt(w, seq),
            fc.check_interrupt_refinement(w, seq),
            fc.check_signal_while_writing(w, seq),
            fc.check_interrupt_while_writing(w, seq),
            fc.check_kill_tracking(w, seq, frames=20),
            fc.check_kill_overwrite(w, seq),
            fc.check_second_writer(w, seq),
            fc.check_concurrent_renders(w),
            fc.check_damaged_frames(w),
            fc.check_too_many_damaged(w),
            fc.check_threads_before_workers(w),
        ]
        results += [fc.check_startup_interrupt(w, seq, d) for d in STARTUP_DELAYS]
    results.append(fc.check_kill_after(work / "faults-kill-15s", long_seq, seconds=15.0))
    if builtin:
        results.append(fc.check_concurrent_builtin(work))
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=GROUPS, action="append", help="run only these groups")
    parser.add_argument("--work", type=Path, help="folder for inputs and runs (default: temp)")
    parser.add_argument("--long-seq", type=Path, help="TUM folder of the long sequence")
    parser.add_argument("--long-frames", type=int, default=0, help="frames of it (0: all)")
    parser.add_argument("--json", type=Path, help="also write the rows as JSON")
    parser.add_argument("--repeat", type=int, default=1, help="runs of each fault case")
    parser.add_argument(
        "--builtin", action="store_true", help="faults: two runs of the built-in sequence"
    )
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
        if "faults" in groups:
            results += fault_results(work, max(args.repeat, 1), args.builtin)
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
