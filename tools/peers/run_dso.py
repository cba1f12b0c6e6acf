"""DSO on real sequences: trials of ``dso_dataset`` on the frames our reader gives, one table.

Each sequence is read at the size of the preset ``mgslam run`` picks for it (TUM 640x480, KITTI
fitted into 1024x480) or ``--size``; DSO gets those frames undistorted, cropped to multiples of 8
(see mgslam/bench/dso.py). Per trial: ATE (Sim(3), on the frames DSO posed), frames posed / all,
frames per second (frames processed over DSO's process time, start to exit; DSO stops where it
loses track), its peak memory, resets and track loss; a failure is a row with its cause (and the
end of DSO's log printed). With ``--ours DIR`` (our runs of each sequence in DIR/SEQUENCE-seed*/,
as ``mgslam run --out`` writes them), each trial also gets our ATE on the same frames DSO posed
(median over those runs). Build DSO first (tools/peers/build_dso.sh).

    .venv/bin/python tools/peers/run_dso.py ../shared/data/real/kitti_clip1 --trials 3
    .venv/bin/python tools/peers/run_dso.py ../shared/data/real/* --trials 3 \\
        --record docs/results/peers-real.json
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path
from typing import Any

import numpy as np

from mgslam.bench.dso import dso_binary, dso_trial, match_frames
from mgslam.bench.record import write_table_record
from mgslam.config import load_config
from mgslam.data.detect import detect_kind, open_sequence, preset_for
from mgslam.data.folder import image_size
from mgslam.errors import MgslamError
from mgslam.eval.metrics import ate
from mgslam.trajectory import Trajectory, read_tum

ROOT = Path(__file__).resolve().parents[2]
COLUMNS = [
    "sequence",
    "size",
    "trial",
    "ATE [cm]",
    "ours, same frames [cm]",
    "posed",
    "frames/s",
    "peak mem [MiB]",
    "resets",
    "lost",
    "failure / note",
]


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("sequences", nargs="+", type=Path, help="sequence folders")
    p.add_argument("--trials", type=int, default=3)
    p.add_argument("--size", help="WxH or 'native' for every sequence (default: its preset's)")
    p.add_argument("--timeout", type=float, default=900.0, help="seconds per DSO run")
    p.add_argument("--binary", help="dso_dataset (default: $MGSLAM_DSO or the build cache)")
    p.add_argument("--work", type=Path, help="keep each trial's inputs, result and log here")
    p.add_argument("--ours", type=Path, help="our runs: DIR/SEQUENCE-seed*/trajectory.tum")
    p.add_argument("--record", type=Path, help="write the table as a record (docs/results/)")
    return p.parse_args(argv)


def sequence_size(path: Path, size: str | None) -> tuple[int, int]:
    """``size`` (WxH; ``native``: the files' own) or the size of the preset ``mgslam run`` uses."""
    if size == "native":
        first = next(iter(open_sequence(path)))
        if first.path is None:
            raise MgslamError("the sequence's frames are not files: give --size WxH", path)
        return image_size(first.path)
    if size:
        try:
            w, h = (int(v) for v in size.lower().split("x"))
        except ValueError:
            raise MgslamError(f"--size must be WxH, not {size!r}") from None
        return w, h
    data = load_config(preset_for(detect_kind(path)))["data"]
    return int(data["width"]), int(data["height"])


def run_sequence(path: Path, args: argparse.Namespace) -> list[dict[str, Any]]:
    """The trials on one sequence (records of dso_trial, with sequence and trial)."""
    width, height = sequence_size(path, args.size)
    reader = open_sequence(path, width=width, height=height)
    frames, gt = list(reader), reader.ground_truth()
    records = []
    for trial in range(args.trials):
        work = args.work / f"{path.name}-{trial}" if args.work else None
        record = dso_trial(frames, gt, args.timeout, binary=args.binary, work_dir=work)
        record.update(sequence=path.name, trial=trial)
        if args.ours and gt is not None and record.get("posed_timestamps"):
            record["ours_ate"] = ours_on_frames(args.ours, path.name, gt, record)
        records.append(record)
        print(summary_line(record), flush=True)
        if record.get("error") and record.get("log_tail"):
            print("  " + record["log_tail"].replace("\n", "\n  "), flush=True)
    return records


def _median(values: Any) -> float | None:
    numbers = [v for v in values if v is not None]
    return statistics.median(numbers) if numbers else None


def _cm(value: float | None) -> float | None:
    return None if value is None else round(100 * value, 2)


def _mib(value: float | None) -> int | str:
    return "-" if value is None else round(value)


def ours_on_frames(
    folder: Path, sequence: str, gt: Trajectory, record: dict[str, Any]
) -> float | None:
    """Median ATE (m) of our runs of ``sequence`` in ``folder`` on the frames DSO posed."""
    stamps = np.array(record["posed_timestamps"])
    values = []
    for run in sorted(folder.glob(f"{sequence}-seed*")):
        ours = match_frames(stamps, read_tum(run / "trajectory.tum"))
        if len(ours) >= 3:
            values.append(float(ate(gt, ours, "sim3", 0.02).rmse))
    return statistics.median(values) if values else None


def summary_line(r: dict[str, Any]) -> str:
    if r.get("error"):
        return f"{r['sequence']} trial {r['trial']}: FAILED {r['error']}"
    ate = "-" if r.get("ate") is None else f"{100 * r['ate']:.2f} cm"
    return (
        f"{r['sequence']} trial {r['trial']}: ATE {ate}, posed {r['registered']}/{r['frames']},"
        f" {r['fps']:.1f} frames/s, {_mib(r['peak_memory_mb'])} MiB, resets {r['resets']},"
        f" lost {r['lost']} (last posed frame {r['last_posed']})"
    )


def table_rows(records: list[dict[str, Any]]) -> list[list[Any]]:
    """One row per trial, then a median row per sequence (over its trials that ran)."""
    rows: list[list[Any]] = []
    for seq in dict.fromkeys(r["sequence"] for r in records):
        mine = [r for r in records if r["sequence"] == seq]
        for r in mine:
            size = "x".join(str(v) for v in r.get("size") or []) or "-"
            if r.get("error"):
                rows.append([seq, size, r["trial"], "-", "-", "-", "-", "-", "-", "-", r["error"]])
                continue
            ate = None if r.get("ate") is None else round(100 * r["ate"], 2)
            note = ""
            if ate is None:
                note = f"{r['registered']} pose(s): too few to align"
                if r["resets"]:
                    note += f"; initialization failed {r['resets']} times (resets)"
            else:
                notes = []
                if r["resets"]:
                    notes.append(f"{r['resets']} resets (poses before the last one discarded)")
                if r.get("nan_poses"):
                    notes.append(f"{r['nan_poses']} nan pose(s) left out")
                if r["lost"]:
                    notes.append(f"track lost after frame {r['last_posed']}")
                note = "; ".join(notes)
            rows.append(
                [
                    seq,
                    size,
                    r["trial"],
                    ate,
                    _cm(r.get("ours_ate")),
                    f"{r['registered']}/{r['frames']}",
                    round(r["fps"], 1),
                    _mib(r["peak_memory_mb"]),
                    r["resets"],
                    "yes" if r["lost"] else "no",
                    note,
                ]
            )
        ran = [r for r in mine if not r.get("error")]
        ates = [100 * r["ate"] for r in ran if r.get("ate") is not None]
        posed = [r["registered"] for r in ran]
        rows.append(
            [
                seq,
                "",
                "median",
                round(statistics.median(ates), 2) if ates else None,
                _cm(_median(r.get("ours_ate") for r in ran)),
                f"{statistics.median(posed):g}/{mine[0]['frames']}" if posed else "-",
                round(statistics.median(r["fps"] for r in ran), 1) if ran else None,
                _mib(_median(r["peak_memory_mb"] for r in ran)),
                "",
                "",
                f"{len(mine) - len(ran)} of {len(mine)} failed" if len(ran) < len(mine) else "",
            ]
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        dso_binary(args.binary)
        records = [r for path in args.sequences for r in run_sequence(path, args)]
    except MgslamError as exc:
        print(f"run_dso: {exc}", file=sys.stderr)
        return 1
    if args.record:
        command = " ".join(
            ["tools/peers/run_dso.py", *(argv if argv is not None else sys.argv[1:])]
        )
        rows = table_rows(records)
        written = write_table_record(args.record, command, ROOT, COLUMNS, rows, trials=records)
        print(f"wrote {written}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
