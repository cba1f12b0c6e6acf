"""Patch network CPU speed: feature encoding, the frontend's per-frame flow, a DPVO window update.

    .venv/bin/python tools/bench_patchnet.py [--variant dpvo|small] [--weights FILE]
        [--patches 96] [--window 10] [--size 640x480] [--threads 1]
    .venv/bin/python tools/bench_patchnet.py --slam [--seeds 3] [--synthetic DIR ...]
        [--real ../shared/data/real] [--flows lk,learned] [--record FILE]
        [-- extra mgslam run options]

``--slam`` compares flows end to end instead: per sequence (the held-out synthetic sequences,
rendered from rooms and seeds never used in training, and every real sequence) and seed, one
``mgslam run PATH --no-map --no-loop --seed S --quiet --flow F`` per flow, the flows of a seed
back to back; it prints the median ATE over seeds, the tracking losses (lost frames, segments)
and the frame rate of each flow relative to the first one (median of the back-to-back ratios),
by wall time and by CPU time (user + system of the run's process: steadier on a shared machine).

Prints milliseconds for: encoding one frame (both encoders); the flow the frontend asks for per
frame (``window`` host frames x ``patches`` patches into the newest frame, one predict call per
host, as the tracker calls it, caches warm); and one update step of DPVO's window graph (every
patch of the ``window`` frames into every frame of the window, in one batch).
"""

from __future__ import annotations

import mgslam  # noqa: F401 - before numpy: one SIMD level on every CPU (mgslam/simd.py)

# isort: split
import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from mgslam.bench.record import markdown_table, write_table_record
from mgslam.errors import MgslamError
from mgslam.frontend.patchnet.checkpoint import load_checkpoint
from mgslam.frontend.patchnet.correlation import patch_grid
from mgslam.frontend.patchnet.learned_flow import LearnedFlow, image_tensor
from mgslam.frontend.patchnet.network import RES, PatchNet, PatchNetConfig


def timed(fn, repeat: int) -> float:
    """Median milliseconds of ``repeat`` calls (after one warm-up call)."""
    fn()
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * float(np.median(times))


ROOT = Path(__file__).resolve().parents[1]
HELDOUT = (("loop", 40), ("line", 41))  # held-out synthetic sequences: rooms 40/41, never trained


def heldout_sequences(folder: Path, frames: int = 150) -> list[Path]:
    """The held-out synthetic sequences under ``folder`` (rendered on first use)."""
    from mgslam.data.synthetic import render_sequence
    from mgslam.data.synthetic_cache import sequence_complete

    out = []
    for path, seed in HELDOUT:
        where = folder / f"{path}{seed}"
        if not sequence_complete(where):
            render_sequence(
                where,
                path=path,
                frames=frames,
                rate=15.0,
                seed=seed,
                progress=False,
                overwrite=True,
            )
        out.append(where)
    return out


def slam_run(path: Path, flow: str, seed: int, work: Path, extra: list[str]) -> dict:
    """One ``mgslam run``; ATE (m), fps, lost frames and segments from its summary."""
    kind, *sets = flow.split("+")  # e.g. learned+flow.head_2d=false
    out = work / f"{path.name}-{flow.replace('=', '_')}-seed{seed}"
    command = [
        str(ROOT / ".venv" / "bin" / "mgslam"), "run", str(path), "--no-map", "--no-loop",
        "--seed", str(seed), "--quiet", "--overwrite", "--out", str(out), "--flow", kind,
        *[arg for s in sets for arg in ("--set", s)], *extra,
    ]  # fmt: skip
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    proc = subprocess.run(command, capture_output=True, text=True)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu_s = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    summary_file = out / "summary.json"
    summary = json.loads(summary_file.read_text()) if summary_file.is_file() else {}
    ate = (summary.get("ate") or {}).get("ate.rmse")
    return {
        "ok": proc.returncode == 0 and ate is not None,
        "ate": ate,
        "fps": summary.get("fps"),
        "cpu_fps": summary["frames"] / cpu_s if summary.get("frames") and cpu_s > 0 else None,
        "lost": len(summary.get("lost_frames", [])),
        "segments": len(summary.get("segments", [])),
        "flow_s": (summary.get("time_per_stage_s") or {}).get("flow"),
        "error": "" if proc.returncode == 0 else (proc.stderr.strip().splitlines() or ["?"])[-1],
    }


def _ratios(first: list[dict], other: list[dict], key: str) -> list[float]:
    """Back-to-back ratios other/first of ``key`` (runs of the same seeds, in order)."""
    return [b[key] / a[key] for a, b in zip(first, other, strict=True) if a[key] and b[key]]


def comparison_table(
    rows: dict[str, dict[str, list[dict]]], flows: list[str]
) -> tuple[list[str], list[list[str]]]:
    """Columns and cells: per sequence each flow's median ATE [cm] and lost frames/segments
    summed over seeds, then each other flow's frame rate over the first's (median of the
    back-to-back ratios, wall and CPU time); a last row with the medians of all pairs."""
    columns = ["sequence"]
    columns += [c for f in flows for c in (f"{f} ATE median [cm]", f"{f} lost/segments")]
    columns += [f"{f}/{flows[0]} {k}" for k in ("fps", "CPU fps") for f in flows[1:]]
    table: list[list[str]] = []
    pooled: dict[tuple[str, str], list[float]] = {}
    for name, by_flow in rows.items():
        cells = [name]
        for flow in flows:
            runs = by_flow[flow]
            ates = [r["ate"] for r in runs if r["ate"] is not None]
            ok = len(ates) == len(runs)
            cells.append(f"{100 * np.median(ates):.2f}" if ok else f"{len(ates)}/{len(runs)} ok")
            cells.append(f"{sum(r['lost'] for r in runs)}/{sum(r['segments'] for r in runs)}")
        for key in ("fps", "cpu_fps"):
            for flow in flows[1:]:
                ratios = _ratios(by_flow[flows[0]], by_flow[flow], key)
                pooled.setdefault((key, flow), []).extend(ratios)
                cells.append(f"{np.median(ratios):.3f}" if ratios else "-")
        table.append(cells)
    if len(flows) > 1:
        last = ["all (median of pairs)"] + ["" for _ in flows for _ in range(2)]
        last += [f"{np.median(pooled[(k, f)]):.3f}" if pooled.get((k, f)) else "-"
                 for k in ("fps", "cpu_fps") for f in flows[1:]]  # fmt: skip
        table.append(last)
    return columns, table


def slam_main(argv: list[str]) -> int:
    """``--slam``: the end-to-end comparison of flows."""
    extra = argv[argv.index("--") + 1 :] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser(description="lk vs learned flow, end to end")
    p.add_argument("--slam", action="store_true")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument(
        "--flows", default="lk,learned", help="comma-separated, each KIND[+KEY=VALUE...]"
    )
    p.add_argument(
        "--synthetic",
        type=Path,
        default=ROOT / "runs" / "heldout",
        help="folder of the held-out synthetic sequences (rendered there if absent)",
    )
    p.add_argument("--real", type=Path, default=ROOT.parent / "shared" / "data" / "real")
    p.add_argument("--only", default="", help="run only sequences whose name contains this")
    p.add_argument("--work", type=Path, default=None, help="run folders (default: temporary)")
    p.add_argument("--json", type=Path, default=None, help="write every run's figures here")
    p.add_argument("--record", type=Path, help="put the table on record in this JSON file")
    args = p.parse_args(argv)
    flows = [f for f in args.flows.split(",") if f]
    seqs = heldout_sequences(args.synthetic)
    if args.real.is_dir():
        seqs += sorted(q for q in args.real.iterdir() if q.is_dir())
    seqs = [q for q in seqs if args.only in q.name]
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_patchnet-"))
    rows: dict[str, dict[str, list[dict]]] = {}
    for path in seqs:
        for seed in range(args.seeds):
            for flow in flows:  # back to back
                r = slam_run(path, flow, seed, work, extra)
                rows.setdefault(path.name, {}).setdefault(flow, []).append(r)
                print(f"{path.name} seed {seed} {flow}: {r}", file=sys.stderr, flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    columns, table = comparison_table(rows, flows)
    print(markdown_table(columns, table))
    if args.record:
        command = " ".join(["tools/bench_patchnet.py", *sys.argv[1:]])
        print(f"wrote {write_table_record(args.record, command, ROOT, columns, table)}")
    return 0


def _parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variant", choices=("dpvo", "small"), default="dpvo")
    p.add_argument("--weights", help="checkpoint (default: random weights of --variant)")
    p.add_argument("--patches", type=int, default=96)
    p.add_argument("--window", type=int, default=10)
    p.add_argument("--size", default="640x480", help="image WIDTHxHEIGHT")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--repeat", type=int, default=3)
    return p.parse_args()


def _network(args: argparse.Namespace) -> PatchNet:
    """The checkpoint of ``--weights``, else seeded random weights of ``--variant``."""
    if args.weights:
        return load_checkpoint(args.weights)[0]
    torch.manual_seed(0)
    return PatchNet(PatchNetConfig() if args.variant == "dpvo" else PatchNetConfig.small())


def _window_update(
    net: PatchNet, images: dict[int, np.ndarray], centres: dict[int, np.ndarray], n: int, m: int
) -> tuple[Callable[[], None], int]:
    """One update step of DPVO's window graph on the first ``n`` frames, and its edge count."""
    with torch.inference_mode():
        fmaps, imaps = zip(*(net.encode(image_tensor(images[i])) for i in range(n)), strict=True)
        fmap = torch.cat(fmaps)
        pyramid = [lvl.contiguous(memory_format=torch.channels_last) for lvl in net.pyramid(fmap)]
        g, ctx = zip(
            *(
                net.patch_features(
                    fmaps[i][0], imaps[i][0], torch.from_numpy(centres[i]).float() / RES
                )
                for i in range(n)
            ),
            strict=True,
        )
        gmap_p, ctx_p = torch.cat(g), torch.cat(ctx)  # (n*m, ...)
        kk = torch.arange(n * m).repeat_interleave(n)
        jj = torch.arange(n).repeat(n * m)
        ii = kk // m
        gmap, context = gmap_p[kk], ctx_p[kk]
        coords = patch_grid(
            torch.from_numpy(np.concatenate([centres[i] for i in range(n)])).float()[kk] / RES,
            net.P,
        )
        hidden = torch.zeros(len(kk), net.DIM)

    def window_update() -> None:
        with torch.inference_mode():
            net.step(hidden, context, gmap, pyramid, jj, coords, ii, jj, kk)

    return window_update, len(kk)


def _report(net: PatchNet, w: int, h: int, n: int, m: int, edges: int, ms: list[float]) -> None:
    """Print the milliseconds ``ms`` of encoding, frontend flow and window update."""
    ms_encode, ms_frontend, ms_window = ms
    params = sum(p.numel() for p in net.parameters())
    print(
        f"patch network {net.cfg.dim}/{net.cfg.feature_dim}/{net.cfg.encoder_dim} "
        f"({params / 1e6:.2f} M parameters), {w}x{h}, torch threads {torch.get_num_threads()}"
    )
    print(f"{'what':<52} {'ms':>9}")
    print(f"{'encode one frame (fnet + inet)':<52} {ms_encode:>9.1f}")
    label = f"frontend flow: {n} hosts x {m} patches -> new frame"
    print(f"{label:<52} {ms_frontend:>9.1f}")
    label = f"window update: {n * m} patches x {n} frames ({edges} edges)"
    print(f"{label:<52} {ms_window:>9.1f}")
    print(f"per new frame (encode + frontend flow): {ms_encode + ms_frontend:.1f} ms")


def main() -> int:
    if "--slam" in sys.argv[1:]:
        return slam_main(sys.argv[1:])
    args = _parse_args()
    torch.set_num_threads(max(1, args.threads))
    try:
        w, h = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        print(
            f"bench_patchnet: error: --size must be WIDTHxHEIGHT, not {args.size!r}",
            file=sys.stderr,
        )
        return 2
    try:
        net = _network(args)
    except MgslamError as exc:
        print(f"bench_patchnet: error: {exc}", file=sys.stderr)
        return 2
    net.eval()
    rng = np.random.default_rng(0)
    n, m = args.window, args.patches
    base = rng.integers(0, 256, (h + 40, w + 40), dtype=np.uint8)
    images = {i: np.ascontiguousarray(base[i : i + h, 2 * i : 2 * i + w]) for i in range(n + 1)}
    centres = {i: rng.uniform(8, [w - 9, h - 9], (m, 2)) for i in range(n + 1)}
    flow = LearnedFlow(net, iterations=1)
    newest = n

    def encode() -> None:
        with torch.inference_mode():
            net.encode(image_tensor(images[0]))

    def frontend_flow() -> None:
        for host in range(n):
            c = centres[host]
            flow.predict(images, np.full(m, host), np.full(m, newest), c, c + 2.0 * (newest - host))

    window_update, edges = _window_update(net, images, centres, n, m)
    ms = [timed(fn, args.repeat) for fn in (encode, frontend_flow, window_update)]
    _report(net, w, h, n, m, edges, ms)
    return 0


if __name__ == "__main__":
    sys.exit(main())
