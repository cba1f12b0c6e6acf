"""Mapping on record: run the mapping cases one after the other and tabulate time, ATE and PSNR.

Each case is one ``mgslam run ... --quiet`` process timed from start to exit (the whole run:
start-up, tracking, the mapper's last window, the final refinement and the map written), then
``mgslam eval-map RUN --every 3 --no-lpips`` for the non-keyframe PSNR/SSIM. The first case is
tracking only (``--no-map``): the time the others are held to (whole run <= 2x it + 30 s).
``--record FILE`` puts the table on record (docs/results/mapping.json, for the README).

``--real`` runs the real-footage suite instead: each case tracked (``--no-loop``), its map then
refined by ``mgslam map RUN --minutes M`` (the paper's post-processing), both timed, with the
peak memory of each process; the table is docs/results/mapping-real.json.

    nice -n 5 .venv/bin/python tools/map_record.py --record docs/results/mapping.json
    .venv/bin/python tools/map_record.py --only paper,dense --frames 60
    .venv/bin/python tools/map_record.py --real --minutes 10 --record docs/results/mapping-real.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from mgslam.bench.record import markdown_table, write_table_record

ROOT = Path(__file__).resolve().parents[1]
MGSLAM = str(ROOT / ".venv" / "bin" / "mgslam")
REAL = ROOT.parent / "shared" / "data" / "real"
RPY = REAL / "rgbd_dataset_freiburg1_rpy"
SEVEN = REAL / "seven_scenes_a"


@dataclass(frozen=True)
class Case:
    name: str
    path: str  # "" : the built-in loop
    args: tuple[str, ...]
    frames: int = 0  # 0: the --frames option


CASES = (
    Case("tracking only", "", ("--no-map",)),
    Case("dense", "", ("--set", "mapping.mode=dense", "--sampler", "random")),
    Case("dense, render sampler", "", ("--set", "mapping.mode=dense", "--sampler", "render")),
    Case("paper", "", ("--set", "mapping.mode=paper", "--sampler", "random")),
    Case("paper, render sampler", "", ("--set", "mapping.mode=paper", "--sampler", "render")),
    Case("fr1/rpy first half, dense", str(RPY), ("--set", "mapping.mode=dense"), 180),
)
REAL_CASES = (
    Case("7-Scenes redkitchen", str(SEVEN), (), 180),
    Case("7-Scenes redkitchen", str(SEVEN), (), 500),
    Case("fr1/rpy first half", str(RPY), (), 180),
    Case("built-in loop", "", (), 150),
)
REAL_COLUMNS = [
    "sequence", "frames", "whole run s", "tracking s", "map minutes", "refinement s",
    "keyframes", "Gaussians", "peak GB", "ATE cm", "KF ATE cm (refined)",
    "run PSNR dB", "non-KF PSNR dB", "non-KF SSIM",
]  # fmt: skip
COLUMNS = [
    "case", "sequence", "frames", "options", "whole run s", "tracking s", "keyframes",
    "Gaussians", "ATE cm", "non-KF PSNR dB", "non-KF SSIM",
]  # fmt: skip


def run_case(case: Case, work: Path, frames: int, extra: list[str]) -> list[str | int]:
    """Run one case and its eval-map; the table row (``COLUMNS``)."""
    out = work / case.name.replace(" ", "_").replace(",", "").replace("/", "_")
    n = case.frames or frames
    path = [case.path] if case.path else []
    command = [MGSLAM, "run", *path, "--max-frames", str(n), "--no-loop", "--quiet",
               "--overwrite", "--out", str(out), *case.args, *extra]  # fmt: skip
    start = time.perf_counter()
    proc = subprocess.run(command, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        lines = [line for line in proc.stderr.splitlines() if line.strip()]
        raise SystemExit(f"map_record: {case.name}: {lines[-1] if lines else proc.returncode}")
    summary = json.loads((out / "summary.json").read_text())
    mapping = summary.get("mapping") or {}
    psnr = ssim = "-"
    if mapping:
        group = eval_map(out)
        psnr, ssim = f"{group['psnr']:.2f}", f"{group['ssim']:.3f}"
    ate = (summary.get("ate") or {}).get("ate.rmse")
    print(f"{case.name}: {wall:.1f} s, PSNR {psnr}, SSIM {ssim}", file=sys.stderr)
    return [
        case.name,
        Path(case.path).name if case.path else "built-in loop",
        summary["frames"],
        " ".join(case.args),
        f"{wall:.1f}",
        f"{summary['time_s']:.1f}",
        summary["keyframes"],
        mapping.get("gaussians", "-"),
        "-" if ate is None else f"{ate * 100:.2f}",
        psnr,
        ssim,
    ]


def timed(command: list[str]) -> tuple[float, float]:
    """Run ``command``; its wall time (s) and peak resident memory (GB). Exits on failure."""
    with tempfile.TemporaryFile("w+") as err:
        start = time.perf_counter()
        proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=err, text=True)
        _, status, usage = os.wait4(proc.pid, 0)  # this process's own peak, in KiB
        wall = time.perf_counter() - start
        proc.returncode = os.waitstatus_to_exitcode(status)
        if proc.returncode != 0:
            err.seek(0)
            lines = [line for line in err.read().splitlines() if line.strip()]
            raise SystemExit(f"map_record: {' '.join(command[1:3])}: {lines[-1] if lines else ''}")
    return wall, usage.ru_maxrss / 2**20


def eval_map(out: Path) -> dict:
    """``mgslam eval-map``'s figures of the frames between keyframes (not timed: one torch
    thread, as two spin for minutes on a busy 2-core CPU)."""
    subprocess.run([MGSLAM, "eval-map", str(out), "--every", "3", "--no-lpips", "--overwrite",
                    "--json", str(out / "eval.json")], capture_output=True, check=True,
                   env={**os.environ, "OMP_NUM_THREADS": "1"})  # fmt: skip
    return json.loads((out / "eval.json").read_text())["non_keyframes"]


def run_real_case(case: Case, work: Path, minutes: float, extra: list[str]) -> list[str | int]:
    """Track one real case, refine its map for ``minutes``, score it (``REAL_COLUMNS``)."""
    out = work / f"{case.name.replace(' ', '_').replace('/', '_')}_{case.frames}"
    path = [case.path] if case.path else []
    wall, peak_run = timed([MGSLAM, "run", *path, "--max-frames", str(case.frames), "--no-loop",
                            "--quiet", "--overwrite", "--out", str(out), *extra])  # fmt: skip
    run_psnr = eval_map(out)["psnr"]
    map_wall, peak_map = timed([MGSLAM, "map", str(out), "--minutes", str(minutes), "--quiet"])
    summary = json.loads((out / "summary.json").read_text())
    group = eval_map(out)
    refined = summary["map_refinement"]
    kf = refined.get("keyframe_ate") or {}
    ate = (summary.get("ate") or {}).get("ate.rmse")
    kf_ate = f"{100 * kf['tracker_m']:.2f} ({100 * kf['refined_m']:.2f})" if kf else "-"
    print(f"{case.name} {case.frames}: PSNR {run_psnr:.2f} -> {group['psnr']:.2f}", file=sys.stderr)
    return [
        case.name, summary["frames"], f"{wall:.1f}", f"{summary['time_s']:.1f}", f"{minutes:g}",
        f"{refined['seconds']:.0f}", summary["keyframes"], refined["gaussians"],
        f"{max(peak_run, peak_map):.2f}", "-" if ate is None else f"{100 * ate:.2f}", kf_ate,
        f"{run_psnr:.2f}", f"{group['psnr']:.2f}", f"{group['ssim']:.3f}",
    ]  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=150, help="frames of the built-in loop")
    parser.add_argument("--only", default="", help="comma-separated case names (default: all)")
    parser.add_argument("--work", type=Path, help="run folders (default: a temporary folder)")
    parser.add_argument("--record", type=Path, help="put the table on record in this JSON file")
    parser.add_argument("--real", action="store_true", help="the real-footage suite")
    parser.add_argument("--minutes", type=float, default=10.0, help="--real: mgslam map budget")
    parser.add_argument("extra", nargs="*", help="more arguments for mgslam run (after --)")
    args = parser.parse_args(argv)
    wanted = {s.strip() for s in args.only.split(",") if s.strip()}
    cases = [c for c in (REAL_CASES if args.real else CASES) if not wanted or c.name in wanted]
    if not cases:
        print(f"map_record: no case named {sorted(wanted)}", file=sys.stderr)
        return 2
    columns = REAL_COLUMNS if args.real else COLUMNS
    with tempfile.TemporaryDirectory(prefix="mgslam-map-") as tmp:
        work = args.work or Path(tmp)
        if args.real:
            rows = [run_real_case(c, work, args.minutes, args.extra) for c in cases]
        else:
            rows = [run_case(c, work, args.frames, args.extra) for c in cases]
    print(markdown_table(columns, rows))
    if args.record:
        command = " ".join(["tools/map_record.py", *(argv if argv is not None else sys.argv[1:])])
        print(f"wrote {write_table_record(args.record, command, ROOT, columns, rows)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
