"""``mgslam run``: track a sequence (or the built-in synthetic one) and write a run folder."""

from __future__ import annotations

import argparse
import datetime as dt
import os
import tempfile
from pathlib import Path

from mgslam.cli.arguments import add_command, add_overrides
from mgslam.device import DEVICES
from mgslam.errors import MgslamError
from mgslam.runfolder import check_target


def register(subparsers: argparse._SubParsersAction) -> None:
    """The ``run`` subcommand and its options."""
    p = add_command(
        subparsers,
        "run",
        help="track a sequence and write trajectory, summary and factor-graph snapshot",
        description="Track a monocular RGB sequence. Without PATH, the built-in synthetic loop "
        "sequence is rendered once (cached) and tracked.",
    )
    p.add_argument(
        "path",
        nargs="?",
        metavar="PATH",
        help="dataset folder or video file (TUM, EuRoC, Replica, ScanNet, KITTI, images, video)",
    )
    p.add_argument(
        "--backend",
        choices=("isam2", "batch"),
        default=None,
        help="isam2: incremental (default); batch: Levenberg-Marquardt from scratch",
    )
    p.add_argument(
        "--flow",
        choices=("lk", "learned", "dpvo"),
        default=None,
        help="patch flow (flow.kind): learned (Lucas-Kanade with the shipped learned head, "
        "default; with --weights FILE.pt our patch network), lk (pyramidal Lucas-Kanade with "
        "hand-made confidences), dpvo (DPVO's released weights, with --weights dpvo.pth)",
    )
    p.add_argument(
        "--weights",
        metavar="FILE",
        help="checkpoint for --flow learned (an LK head .npz or a patch network) or dpvo",
    )
    p.add_argument(
        "--config",
        action="append",
        default=[],
        metavar="FILE",
        help="YAML config layered over configs/default.yaml and the dataset preset (repeatable)",
    )
    add_overrides(p, "frontend.patches_per_frame=64")
    p.add_argument(
        "--dataset",
        metavar="KIND",
        default=None,
        help="dataset kind instead of detecting it: tum, euroc, replica, scannet, kitti, images, "
        "video",
    )
    p.add_argument(
        "--calib", metavar="FILE", help="intrinsics file: one line 'fx fy cx cy [k1 k2 p1 p2]'"
    )
    p.add_argument("--gt", metavar="FILE", help="ground-truth trajectory (TUM, EuRoC or KITTI)")
    _add_run_options(p)
    p.set_defaults(func=main)


def _add_run_options(p: argparse.ArgumentParser) -> None:
    """Output, loop closure, mapping, frame selection and display options of ``mgslam run``."""
    p.add_argument("--out", metavar="DIR", help="run folder (default runs/<sequence>-<time>)")
    p.add_argument(
        "--overwrite", action="store_true", help="allow writing into a folder that holds a run"
    )
    p.add_argument("--no-loop", action="store_true", help="disable loop closure")
    p.add_argument(
        "--clip-model", metavar="NAME", help="open_clip model of the loop closer (loop.clip_model)"
    )
    p.add_argument(
        "--clip-pretrained",
        metavar="TAG|FILE",
        help="its open_clip pretrained tag or a local checkpoint file (loop.clip_pretrained)",
    )
    p.add_argument("--no-map", action="store_true", help="disable Gaussian mapping")
    p.add_argument(
        "--sampler",
        choices=("random", "render", "auto"),
        default=None,
        help="patch centres: random (DPVO, default), render (where the map renders worst) or "
        "auto (render where mapping is on)",
    )
    p.add_argument("--max-frames", type=int, metavar="N", help="track at most N frames")
    p.add_argument("--stride", type=int, metavar="K", help="use every K-th frame")
    p.add_argument("--seed", type=int, help="random seed (patch sampling)")
    p.add_argument(
        "--device",
        choices=DEVICES,
        default=None,
        help="torch device of the mapper, rasterizer and patch network (run.device): auto "
        "(CUDA where torch sees one, default), cpu or cuda",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--view",
        action="store_true",
        help="show keyframes, trajectory and patch points live in rerun (the view extra)",
    )


def prepare_out_dir(out: Path, overwrite: bool) -> Path:
    """Check early (before frames are read) that ``out`` may receive the run: not a file, no run
    in it unless ``overwrite``, its parent writable. ``run_slam`` checks again under the lock
    and writes the folder beside it (``mgslam.runfolder``)."""
    if out.exists() and not out.is_dir():
        raise MgslamError("output path exists and is not a folder", out)
    parent = out.absolute().parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise MgslamError(f"cannot create output folder: {exc.strerror}", out) from None
    for place in (parent, out) if out.is_dir() else (parent,):
        try:  # access() says yes to root on read-only or special file systems: try a real file
            fd, probe = tempfile.mkstemp(dir=place, prefix=".mgslam-probe-")
            os.close(fd)
            os.unlink(probe)
        except OSError as exc:
            raise MgslamError(f"output folder is not writable: {exc.strerror}", out) from None
    check_target(out, overwrite)
    return out


def main(args: argparse.Namespace) -> int:
    from mgslam.config import load_config
    from mgslam.data.detect import detect_kind, open_sequence, preset_for
    from mgslam.data.synthetic_cache import default_sequence
    from mgslam.device import resolve_device
    from mgslam.slam import run_slam

    if args.path is None:
        path = None  # rendered below, once the config is known to be valid
        kind = "tum"
        preset = "synthetic"
    else:
        path = Path(args.path)
        kind = args.dataset or detect_kind(path)
        preset = preset_for(kind)
    overrides = [_cli_layer(args)]
    config = load_config(preset, args.config, [*args.overrides, *overrides])
    if config["run"]["device"] == "cuda":  # refused up front without CUDA (auto: no torch import)
        resolve_device("cuda")
    data = config["data"]
    if path is None:
        path = default_sequence()
    reader = open_sequence(
        path, kind=kind, width=data["width"], height=data["height"], calib=args.calib, gt=args.gt
    )
    stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    out = prepare_out_dir(
        Path(args.out) if args.out else Path("runs") / f"{reader.name}-{stamp}", args.overwrite
    )
    source = {"calib": args.calib, "gt": args.gt, "dataset": args.dataset}
    listeners = []
    if args.view:
        from mgslam.inspect.view import LiveView, import_rerun

        recording = import_rerun().RecordingStream("mgslam")
        recording.spawn()
        listeners.append(LiveView(recording))
    result = run_slam(
        reader,
        config,
        out,
        progress=not args.quiet,
        source=source,
        listeners=listeners,
        overwrite=args.overwrite,
    )
    _report(result.summary, config["loop"]["enabled"])
    print(f"wrote {out}")
    return 0


def _cli_layer(args: argparse.Namespace) -> dict:
    """The config layer the command-line options make (sections they leave alone are out)."""
    if args.max_frames is not None and args.max_frames < 0:
        raise MgslamError(f"--max-frames must be 0 (all) or more, got {args.max_frames}")
    if args.stride is not None and args.stride < 1:
        raise MgslamError(f"--stride must be 1 or more, got {args.stride}")
    cli = {
        "backend": {"kind": args.backend} if args.backend else {},
        "flow": {
            k: v for k, v in (("kind", args.flow), ("weights", args.weights)) if v is not None
        },
        "loop": {
            k: v
            for k, v in (
                ("enabled", False if args.no_loop else None),
                ("clip_model", args.clip_model),
                ("clip_pretrained", args.clip_pretrained),
            )
            if v is not None
        },
        "mapping": {"enabled": False} if args.no_map else {},
        "frontend": {"sampler": args.sampler} if args.sampler else {},
        "data": {
            k: v
            for k, v in (("max_frames", args.max_frames), ("stride", args.stride))
            if v is not None
        },
        "run": {k: v for k, v in (("seed", args.seed), ("device", args.device)) if v is not None},
    }
    return {k: v for k, v in cli.items() if v}


def _report(s: dict, loop_enabled: bool) -> None:
    """The run's figures, a few lines on stdout."""
    print(
        f"{s['frames']} frames, {s['keyframes']} keyframes, {s['fps']:.1f} frames/s, "
        f"median backend update {s['backend_update_ms']['median']:.1f} ms"
    )
    if s.get("mapping"):
        m = s["mapping"]
        print(
            f"map: {m['gaussians']} Gaussians from {m['keyframes']} keyframes, "
            f"mapping busy {m['busy_s']:.1f} s, final refinement {m['final_s']:.1f} s"
        )
    if s.get("ate"):
        ate = s["ate"]
        still = ate.get("ate.still_rmse")
        reference = "" if still is None else f" (a camera that never moves: {still:.4f} m)"
        print(f"ATE RMSE (Sim(3)): {ate['ate.rmse']:.4f} m over {ate['matched']} poses{reference}")
        print(
            f"RPE over {ate['rpe.delta']} frame: {ate['rpe.trans.rmse']:.4f} m, "
            f"{ate['rpe.rot.rmse_deg']:.3f} deg RMSE"
        )
    if loop_enabled:
        print(f"loop closures: {len(s['loops'])}")
