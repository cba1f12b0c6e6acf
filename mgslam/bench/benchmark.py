"""The benchmark harness: synthetic sequences, trials of our system and the peers, one table.

A trial is one system (``ours``: loop closure and mapping on; ``ours-noloop``: both off;
``orb-vo``; ``dso``, see ``mgslam.bench.dso``; ``colmap``) on one sequence with one seed. Every
trial runs in a fresh process (a process pool with one task per worker, or a Ray task on a fresh
worker) so the peak memory is that trial's (DSO's: that of its own process). Each figure in the
table is the median over the trials. COLMAP runs on the keyframes our system chose in the trial
with the same index (every ``colmap_stride``-th frame where ours did not run), so the two are
compared on the same images.
"""

from __future__ import annotations

import multiprocessing
import os
import statistics
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from mgslam.bench.summary import SYSTEMS
from mgslam.errors import MgslamError

__all__ = [
    "BenchConfig",
    "SequenceSpec",
    "TrialSpec",
    "data_root",
    "default_sequences",
    "prepare_sequences",
    "run_benchmark",
    "run_trial",
    "run_trials",
]

DATA_ENV = "MGSLAM_DATA"  # the reference data folder (trajectories/tum, trajectories/euroc, ...)
_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
LAP_FRAMES = 400  # frames per lap of the loop path (the built-in sequence's density)


@dataclass(frozen=True)
class SequenceSpec:
    """A synthetic sequence: a path ('loop', 'line' or a trajectory file) rendered at ``rate``.

    ``laps`` > 1 repeats the loop path (``frames`` per lap) as one long trajectory.
    """

    name: str
    path: str
    frames: int
    rate: float = 15.0
    seed: int = 0
    laps: int = 1


def data_root(data: str | Path | None = None) -> Path:
    """The reference data folder: ``data`` where given, else ``$MGSLAM_DATA``."""
    if data is not None:
        return Path(data).expanduser()
    env = os.environ.get(DATA_ENV, "")
    if not env:
        raise MgslamError(
            f"the reference data folder is unknown: pass it (--shared DIR) or set ${DATA_ENV}"
        )
    return Path(env).expanduser()


def default_sequences(shared: str | Path | None = None) -> list[SequenceSpec]:
    """The loop room, TUM fr1/xyz motion, EuRoC V1_01 motion and a three-lap loop.

    The two recorded motions are read from ``shared`` (default ``$MGSLAM_DATA``, see data_root).
    """
    data = data_root(shared)
    return [
        SequenceSpec("loop-room", "loop", LAP_FRAMES),
        SequenceSpec(
            "tum-fr1-xyz",
            str(data / "trajectories" / "tum" / "freiburg1_xyz-groundtruth.txt"),
            400,
        ),
        SequenceSpec("euroc-v1_01", str(data / "trajectories" / "euroc" / "V1_01_easy.txt"), 400),
        SequenceSpec("long-loop", "loop", LAP_FRAMES, laps=3),
    ]


def _loop_file(spec: SequenceSpec, cache: Path, count: int) -> Path:
    """A trajectory file of the first ``count`` poses of ``spec.laps`` laps of the loop path.

    Rendering from a file places the path in the room anew (see ``camera_path``), so a
    partial or repeated loop is the same motion, not the same coordinates, as the full lap.
    """
    from mgslam.data.synthetic import camera_path
    from mgslam.trajectory import Trajectory, write_tum

    name = f"loop-{spec.laps}x{spec.frames}-first{count}-{spec.rate:g}hz-s{spec.seed}.txt"
    path = cache / "paths" / name
    if path.is_file():
        return path
    lap = camera_path("loop", spec.frames, spec.rate, spec.seed)
    # one pose more than rendered: the resampling must not lose the last frame to the
    # rounding of the file's timestamps
    poses = np.concatenate([lap.poses] * (spec.laps + 1))[: count + 1]
    path.parent.mkdir(parents=True, exist_ok=True)
    write_tum(path, Trajectory(np.arange(len(poses)) / spec.rate, poses))
    return path


def prepare_sequences(
    specs: Iterable[SequenceSpec],
    cache: str | Path,
    width: int,
    height: int,
    max_frames: int = 0,
    progress: bool = True,
) -> dict[str, Path]:
    """Render (or find in ``cache``) every sequence at ``width`` x ``height``; name -> folder.

    With ``max_frames`` only the first that many frames of each are rendered.
    """
    from mgslam.data.synthetic_cache import cached_sequence

    cache = Path(cache).expanduser()
    folders: dict[str, Path] = {}
    for spec in specs:
        total = spec.frames * max(spec.laps, 1)
        count = min(total, max_frames) if max_frames else total
        if spec.path == "loop" and count < total or spec.laps > 1:
            source = str(_loop_file(spec, cache, count).resolve())
        elif spec.path in ("loop", "line"):
            if count < total:
                raise MgslamError(f"the 'line' path cannot be cut to {count} frames")
            source = spec.path
        else:
            file = Path(spec.path)
            if not file.is_file():
                raise MgslamError("trajectory file of a benchmark sequence is missing", file)
            source = str(file.resolve())
        folder = cache / f"{spec.name}-{count}-{spec.rate:g}hz-s{spec.seed}-{width}x{height}"
        folders[spec.name] = cached_sequence(
            folder, source, count, spec.rate, spec.seed, width, height, progress
        )
    return folders


@dataclass(frozen=True)
class TrialSpec:
    """One system on one sequence folder with one seed (picklable, for any executor)."""

    sequence: str
    folder: str
    system: str
    trial: int
    seed: int
    width: int
    height: int
    max_frames: int = 0
    threads: int = 1
    keyframes: tuple[float, ...] | None = None  # COLMAP's images (timestamps)
    colmap_stride: int = 5
    colmap_features: int = 4096
    orb_features: int = 2000
    overrides: tuple[tuple[str, Any], ...] = ()  # extra config keys for ours: ("a.b", value)


def _thread_env(threads: int) -> dict[str, str]:
    """Thread limits of a trial process: ``threads`` for OpenMP and MKL, one for OpenBLAS (its
    idle threads spin after every small product, as in the ``mgslam`` command)."""
    n = str(max(int(threads), 1))
    return {"OMP_NUM_THREADS": n, "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": n}


def _limit_threads(threads: int) -> None:
    """Pin numpy/torch/OpenCV to ``threads`` threads in this (trial) process."""
    n = max(int(threads), 1)
    os.environ.update(_thread_env(n))  # for libraries loaded later; the pool sets them at start
    import cv2

    cv2.setNumThreads(n)
    try:
        import torch

        torch.set_num_threads(n)
    except ImportError:  # pragma: no cover - torch is a dependency
        pass


def _frames(spec: TrialSpec) -> tuple[list[Any], Any]:
    """The trial's frames (as our reader yields them) and the ground truth."""
    from mgslam.data.detect import open_sequence

    reader = open_sequence(spec.folder, width=spec.width, height=spec.height)
    frames = []
    for frame in reader:
        frames.append(frame)
        if spec.max_frames and len(frames) >= spec.max_frames:
            break
    return frames, reader.ground_truth()


def _peak_memory_mb() -> float:
    from mgslam.slam import peak_memory_mb

    return peak_memory_mb()


def _run_ours(spec: TrialSpec) -> dict[str, Any]:
    from mgslam.config import load_config
    from mgslam.data.detect import open_sequence
    from mgslam.slam import run_slam

    enabled = spec.system == "ours"
    layer: dict[str, Any] = {
        "data": {"max_frames": spec.max_frames, "width": spec.width, "height": spec.height},
        "loop": {"enabled": enabled},
        "mapping": {"enabled": enabled},
        "run": {"seed": spec.seed, "threads": spec.threads},
    }
    for key, value in spec.overrides:
        node = layer
        parts = key.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = value
    config = load_config("synthetic", overrides=[layer])
    reader = open_sequence(spec.folder, width=spec.width, height=spec.height)
    with tempfile.TemporaryDirectory(prefix="mgslam-bench-") as out:
        result = run_slam(reader, config, Path(out), progress=False)
    s = result.summary
    frames = max(int(s.get("frames", 0)), 1)
    stages = {k: 1e3 * v / frames for k, v in (s.get("time_per_stage_s") or {}).items()}
    mapping = s.get("mapping") if isinstance(s.get("mapping"), dict) else {}
    psnr = mapping.get("keyframe_psnr", mapping.get("psnr")) if mapping else None
    loops = s.get("loops")
    per_keyframe = {  # correction_s is that of all the keyframe's loops together
        loop["frames"][0]: float(loop["correction_s"])
        for loop in (loops if isinstance(loops, list) else [])
        if isinstance(loop, dict) and loop.get("correction_s") is not None
    }
    corrections = sorted(per_keyframe.values())
    return {
        "ate": (s.get("ate") or {}).get("ate.rmse"),
        "psnr": psnr,
        "fps": s.get("fps"),
        "time_s": s.get("time_s"),
        "frames": s.get("frames"),
        "registered": s.get("frames_with_pose"),
        "stages_ms": stages,
        "backend_ms": (s.get("backend_update_ms") or {}).get("median"),
        "peak_memory_mb": s.get("peak_memory_mb"),
        "loops": len(loops) if isinstance(loops, list) else loops,
        "correction_median_s": statistics.median(corrections) if corrections else None,
        "correction_max_s": corrections[-1] if corrections else None,
        "keyframes": [float(t) for t in result.keyframes.timestamps],
    }


def _run_peer(spec: TrialSpec) -> dict[str, Any]:
    from mgslam.bench.orb_vo import orb_vo
    from mgslam.bench.peers import colmap_mapping, peer_ate, select_keyframes

    frames, gt = _frames(spec)
    if spec.system == "orb-vo":
        result = orb_vo(frames, features=spec.orb_features, seed=spec.seed, threads=spec.threads)
    else:
        if spec.keyframes:
            chosen = select_keyframes(frames, spec.keyframes)
        else:
            chosen = frames[:: max(spec.colmap_stride, 1)]
        result = colmap_mapping(
            chosen,
            seed=spec.seed,
            threads=spec.threads,
            max_features=spec.colmap_features,
        )
    return {
        "ate": None if gt is None else peer_ate(gt, result),
        "fps": len(frames) / result.seconds if result.seconds > 0 else None,
        "time_s": result.seconds,
        "frames": len(frames),
        "images": result.frames,
        "registered": result.registered,
        "peak_memory_mb": _peak_memory_mb(),
    }


def run_trial(spec: TrialSpec) -> dict[str, Any]:
    """Run one trial here; a JSON-ready dict of its figures (``error`` set where it failed)."""
    _limit_threads(spec.threads)
    record: dict[str, Any] = {
        "sequence": spec.sequence,
        "system": spec.system,
        "trial": spec.trial,
        "seed": spec.seed,
        "error": None,
    }
    started = time.perf_counter()
    try:
        if spec.system in ("ours", "ours-noloop"):
            record.update(_run_ours(spec))
        elif spec.system in ("orb-vo", "colmap"):
            record.update(_run_peer(spec))
        elif spec.system == "dso":
            from mgslam.bench.dso import dso_trial

            record.update(dso_trial(*_frames(spec)))
        else:
            raise MgslamError(f"unknown system {spec.system!r} (known: {', '.join(SYSTEMS)})")
    except MgslamError as exc:
        record["error"] = str(exc)
    except Exception as exc:  # a failed trial is a row of '-', not a lost sweep
        record["error"] = f"{type(exc).__name__}: {exc}"
        record["traceback"] = traceback.format_exc(limit=8)
    record["wall_s"] = time.perf_counter() - started
    return record


# ----------------------------------------------------------------------------- executors


def _ray_runner(address: str, threads: int) -> Callable[[list[TrialSpec]], list[dict[str, Any]]]:
    """Run trials as Ray tasks on the cluster at ``address`` (a fresh worker for each)."""
    try:
        import ray
    except ImportError:
        raise MgslamError("ray is not installed: pip install 'mgslam[ray]'") from None

    def run(specs: list[TrialSpec]) -> list[dict[str, Any]]:
        if not ray.is_initialized():
            ray.init(address=address, log_to_driver=False)
        remote = ray.remote(num_cpus=max(threads, 1), max_calls=1)(run_trial)
        return list(ray.get([remote.remote(s) for s in specs]))

    return run


def run_trials(
    specs: Sequence[TrialSpec],
    jobs: int = 1,
    executor: str = "process",
    ray_address: str | None = None,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Run ``specs`` and return their records in the same order.

    ``executor``: "process" (a pool of ``jobs`` processes, one trial per process), "serial"
    (in this process, one after another: peak memory is then cumulative) or "ray".
    """
    specs = list(specs)
    if not specs:
        return []
    if executor == "ray":
        if not ray_address:
            raise MgslamError("the ray executor needs a cluster address (--ray ADDRESS)")
        return _ray_runner(ray_address, specs[0].threads)(specs)
    bar = tqdm(
        total=len(specs), unit="trial", desc="benchmark", disable=not progress, file=sys.stderr
    )
    records: list[dict[str, Any] | None] = [None] * len(specs)
    with bar:
        if executor == "serial":
            for i, spec in enumerate(specs):
                records[i] = run_trial(spec)
                bar.update()
        elif executor == "process":
            context = multiprocessing.get_context("spawn")
            saved = {k: os.environ.get(k) for k in _THREAD_VARS}
            os.environ.update(_thread_env(specs[0].threads))
            try:
                pool = ProcessPoolExecutor(
                    max_workers=max(int(jobs), 1), mp_context=context, max_tasks_per_child=1
                )
            finally:  # the workers inherit the thread limits set above at their start
                for k, v in saved.items():
                    if v is None:
                        os.environ.pop(k, None)
                    else:
                        os.environ[k] = v
            with pool:
                futures = {pool.submit(run_trial, spec): i for i, spec in enumerate(specs)}
                from concurrent.futures import as_completed

                for future in as_completed(futures):
                    records[futures[future]] = future.result()
                    bar.update()
        else:
            raise MgslamError(f"unknown executor {executor!r}: use process, serial or ray")
    return [r for r in records if r is not None]


# ----------------------------------------------------------------------------- the sweep


@dataclass
class BenchConfig:
    """What ``run_benchmark`` runs."""

    sequences: list[SequenceSpec] = field(default_factory=default_sequences)
    systems: tuple[str, ...] = SYSTEMS
    trials: int = 5
    max_frames: int = 0  # 0: every frame of each sequence
    width: int = 640
    height: int = 480
    threads: int = 1
    cache: Path = Path("~/.cache/mgslam/bench")
    jobs: int = 1
    executor: str = "process"
    ray_address: str | None = None
    colmap_stride: int = 5
    colmap_features: int = 4096
    seed: int = 0
    progress: bool = True
    overrides: tuple[tuple[str, Any], ...] = ()  # config keys of ours: ("a.b", value)


def _specs(
    cfg: BenchConfig,
    folders: dict[str, Path],
    systems: Iterable[str],
    keyframes: dict[tuple[str, int], tuple[float, ...]] | None = None,
) -> list[TrialSpec]:
    out = []
    for seq in cfg.sequences:
        for system in systems:
            for trial in range(cfg.trials):
                out.append(
                    TrialSpec(
                        sequence=seq.name,
                        folder=str(folders[seq.name]),
                        system=system,
                        trial=trial,
                        seed=cfg.seed + trial,
                        width=cfg.width,
                        height=cfg.height,
                        max_frames=cfg.max_frames,
                        threads=cfg.threads,
                        keyframes=(keyframes or {}).get((seq.name, trial)),
                        colmap_stride=cfg.colmap_stride,
                        colmap_features=cfg.colmap_features,
                        overrides=cfg.overrides,
                    )
                )
    return out


def run_benchmark(cfg: BenchConfig) -> list[dict[str, Any]]:
    """Render the sequences, run every trial (COLMAP after ours, on its keyframes); records."""
    unknown = [s for s in cfg.systems if s not in SYSTEMS]
    if unknown:
        raise MgslamError(f"unknown system {unknown[0]!r} (known: {', '.join(SYSTEMS)})")
    if cfg.trials < 1:
        raise MgslamError(f"trials must be at least 1, not {cfg.trials}")
    folders = prepare_sequences(
        cfg.sequences, cfg.cache, cfg.width, cfg.height, cfg.max_frames, cfg.progress
    )
    first = [s for s in cfg.systems if s != "colmap"]
    records = run_trials(
        _specs(cfg, folders, first), cfg.jobs, cfg.executor, cfg.ray_address, cfg.progress
    )
    if "colmap" in cfg.systems:
        keyframes = {
            (r["sequence"], r["trial"]): tuple(r["keyframes"])
            for r in records
            if r["system"] == "ours" and not r["error"] and len(r.get("keyframes") or []) >= 3
        }
        records += run_trials(
            _specs(cfg, folders, ["colmap"], keyframes),
            cfg.jobs,
            cfg.executor,
            cfg.ray_address,
            cfg.progress,
        )
    return records


def quick_config(**changes: Any) -> BenchConfig:
    """The smoke configuration: 60 frames at 320x240, one trial, every sequence."""
    return replace(BenchConfig(trials=1, max_frames=60, width=320, height=240), **changes)


def spec_dict(spec: SequenceSpec) -> dict[str, Any]:
    """A sequence spec as plain data."""
    return asdict(spec)
