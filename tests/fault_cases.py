"""Fault injection: interrupts, kills, concurrent writers and renderers, damaged frames.

tests/test_faults.py runs each case as one test; tools/robustness.py (``--only faults``) prints
them as a table, where ``check_concurrent_builtin`` adds two real runs of the built-in sequence
into an empty cache. A case passes when the run folder ends whole (the previous complete run, or
a complete or partial new one, never a mix or an empty folder once a frame was tracked), the
exit status is the documented one and no traceback reaches stderr.

Signals come from a watcher thread of this process (commands run in-process through
``mgslam.cli.main.main``) or from this process to a child (``kill -9``, start-up interrupts,
two renderers): the watcher waits for the run's first checkpoint, so the signal always lands
after the first tracked frame.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from reliability_cases import CliCall, Result, call_cli

SIZE = (160, 120)  # frames of the fault sequences
ROOT = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------- inputs


def write_sequence(
    root: Path, frames: int = 24, laps: int = 1, ext: str = ".png", size: tuple[int, int] = SIZE
) -> Path:
    """A TUM folder of the built-in room: ``frames`` poses of its loop, there and back
    ``laps`` times (a long sequence from few renders), with calibration.txt and ground truth."""
    from mgslam.data.synthetic import build_scene, camera_path, render_view, synthetic_intrinsics

    intrinsics = synthetic_intrinsics(*size)
    path = camera_path("loop", 400, 15.0, 0)
    scene = build_scene(0)
    images = [render_view(scene, path.poses[i], intrinsics)[0] for i in range(frames)]
    order = (list(range(frames)) + list(range(frames - 2, 0, -1))) * laps
    (root / "rgb").mkdir(parents=True)
    lines, gt = ["# timestamp filename"], []
    for k, i in enumerate(order):
        stamp = f"{k / 15.0:.6f}"
        cv2.imwrite(str(root / "rgb" / f"{stamp}{ext}"), images[i][:, :, ::-1])
        lines.append(f"{stamp} rgb/{stamp}{ext}")
        p = path.poses[i]
        q = _quaternion(p[:3, :3])
        gt.append(f"{stamp} {p[0, 3]:.6f} {p[1, 3]:.6f} {p[2, 3]:.6f} " + " ".join(q))
    (root / "rgb.txt").write_text("\n".join(lines) + "\n")
    k = intrinsics
    (root / "calibration.txt").write_text(f"{k.fx} {k.fy} {k.cx} {k.cy}\n")
    (root / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    return root


def _quaternion(rotation: np.ndarray) -> list[str]:
    from scipy.spatial.transform import Rotation

    return [f"{v:.8f}" for v in Rotation.from_matrix(rotation).as_quat()]


def frame_file(seq: Path, index: int) -> Path:
    """The image file of frame ``index`` of ``seq`` (as its rgb.txt lists it)."""
    lines = [x for x in (seq / "rgb.txt").read_text().splitlines() if not x.startswith("#")]
    return seq / lines[index].split()[1]


def _run_args(seq: Path, out: Path, *extra: str) -> list[str]:
    return ["run", str(seq), "--out", str(out), "--quiet", "--no-loop", "--no-map", *extra]


# ----------------------------------------------------------------------------- judging


def folder_state(out: Path) -> tuple[str, dict[str, Any]]:
    """'complete', 'interrupted', 'aborted', 'partial', 'empty', 'missing' or 'mixed' (files
    that do not belong together), and the summary."""
    from mgslam.trajectory import read_tum

    if not out.exists():
        return "missing", {}
    if not any(out.iterdir()):
        return "empty", {}
    try:
        summary = json.loads((out / "summary.json").read_text())
        poses = len(read_tum(out / "trajectory.tum"))
    except (OSError, ValueError, Exception):  # noqa: BLE001 - any unreadable part: mixed
        return "mixed", {}
    if poses != summary.get("frames_with_pose"):
        return "mixed", summary
    if summary.get("partial"):
        return "partial", summary
    if summary.get("aborted"):
        return "aborted", summary
    if not (out / "graph.npz").is_file():
        return "mixed", summary
    return ("interrupted" if summary.get("interrupted") else "complete"), summary


def leftovers(out: Path) -> list[str]:
    """Staging folders, lock files and temporary files a run left beside or in ``out``."""
    beside = [p.name for p in out.parent.glob(f".{out.name}.*")]
    inside = [p.name for p in out.iterdir() if p.name.endswith(".tmp")] if out.is_dir() else []
    return sorted(beside + inside)


def no_traceback(text: str) -> bool:
    return "Traceback" not in text and "Error:" not in text.replace("error: ", "")


def _result(case: str, checks: dict[str, bool], figure: str) -> Result:
    failed = [name for name, ok in checks.items() if not ok]
    return Result(case, not failed, "ok" if not failed else "failed: " + ", ".join(failed), figure)


# ----------------------------------------------------------------------------- signals


def signal_when(ready: Callable[[], bool], sig: int, timeout: float = 60.0) -> threading.Thread:
    """A thread that sends ``sig`` to this process once ``ready()`` holds, while an in-process
    command has its handler installed (never to the test runner)."""
    from mgslam import interrupts

    def watch() -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if ready() and interrupts.current() is not None:
                os.kill(os.getpid(), sig)
                return
            time.sleep(0.01)

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    return thread


def checkpointed(out: Path, frames: int = 1) -> Callable[[], bool]:
    """Whether ``out`` holds a checkpoint of at least ``frames`` tracked frames."""

    def ready() -> bool:
        try:
            summary = json.loads((out / "summary.json").read_text())
        except (OSError, ValueError):
            return False
        return bool(summary.get("partial")) and summary.get("frames", 0) >= frames

    return ready


def check_interrupt_tracking(work: Path, seq: Path, sig: int = signal.SIGINT) -> Result:
    """One Ctrl-C (or SIGTERM) while tracking: the outputs of what was tracked, whole; exit
    128 + signal with one line."""
    name = signal.Signals(sig).name
    out = work / f"interrupt-{name}"
    watcher = signal_when(checkpointed(out), sig)
    call = call_cli(_run_args(seq, out))
    watcher.join()
    state, summary = folder_state(out)
    checks = {
        f"exit {128 + sig}": call.code == 128 + sig,
        "one line": call.err_lines[-1:] == ["mgslam run: interrupted"],
        "whole run": state == "interrupted",
        "no leftovers": not leftovers(out),
        "no traceback": call.crash is None and no_traceback(call.err),
    }
    frames = summary.get("frames", 0)
    return _result(f"faults: {name} while tracking", checks, f"{state}, {frames} frames")


@contextlib.contextmanager
def calling_first(owner: Any, name: str, first: Callable[[], None]) -> Iterator[None]:
    """Within the block ``owner.name`` calls ``first()`` before itself (a signal sent from
    there is handled at once, on the main thread; an exception from it stands in for a kill)."""
    original = getattr(owner, name)

    def wrapper(*args: Any, **kwargs: Any) -> Any:
        first()
        return original(*args, **kwargs)

    setattr(owner, name, wrapper)
    try:
        yield
    finally:
        setattr(owner, name, original)


def interrupt(times: int = 1) -> Callable[[], None]:
    """Send SIGINT to this process ``times`` times."""

    def send() -> None:
        for _ in range(times):
            os.kill(os.getpid(), signal.SIGINT)

    return send


def check_double_interrupt(work: Path, seq: Path) -> Result:
    """Ctrl-C while the run finishes (last optimization, loops, refinement), then again: the
    trajectories of what was tracked and summary.json, still whole."""
    import mgslam.slam as slam

    out = work / "double-interrupt"
    with calling_first(slam, "_finish_tracking", interrupt(2)):
        call = call_cli(_run_args(seq, out, "--max-frames", "20"))
    state, summary = folder_state(out)
    checks = {
        "exit 130": call.code == 130,
        "trajectory written": state == "aborted" and (out / "trajectory.tum").is_file(),
        "no leftovers": not leftovers(out),
        "no traceback": call.crash is None and no_traceback(call.err),
    }
    return _result("faults: Ctrl-C twice", checks, f"{state}, {summary.get('frames', 0)} frames")


def check_interrupt_refinement(work: Path, seq: Path) -> Result:
    """Ctrl-C in the final map refinement: the run is written with the map as it stands."""
    from mgslam.mapping import mapper

    out = work / "interrupt-refinement"
    refining = threading.Event()

    def ready() -> bool:  # a second into the refinement
        return refining.wait(0) and time.sleep(1.0) is None

    watcher = signal_when(ready, signal.SIGINT, timeout=300)
    argv = ["run", str(seq), "--out", str(out), "--quiet", "--no-loop", "--max-frames", "6"]
    argv += ["--set", "mapping.iterations=1", "--set", "mapping.final_seconds=600"]
    argv += ["--set", "mapping.mode=paper"]
    started = time.perf_counter()
    with calling_first(mapper.Mapper, "refine", refining.set):
        call = call_cli(argv)
    seconds = time.perf_counter() - started
    watcher.join()
    state, summary = folder_state(out)
    checks = {
        "exit 130": call.code == 130,
        "whole run": state == "interrupted",
        "map written": (out / "map.ply").is_file() and "mapping" in summary,
        "refined a while": summary.get("mapping", {}).get("final_steps", 0) > 0,
        "refinement cut": seconds < 300,
        "no traceback": call.crash is None and no_traceback(call.err),
    }
    steps = summary.get("mapping", {}).get("final_steps")
    return _result("faults: Ctrl-C in the map refinement", checks, f"{state}, {steps} steps")


def check_interrupt_while_writing(work: Path, seq: Path) -> Result:
    """A kill while the outputs are written (simulated: the snapshot writer never returns) with
    --overwrite: the previous run stays as it was, nothing is left beside it."""
    import mgslam.slam as slam

    out = work / "kill-while-writing"
    first = call_cli(_run_args(seq, out, "--max-frames", "12"))
    before = {p.name: p.read_bytes() for p in out.iterdir()}

    def killed() -> None:
        raise _Killed

    try:
        with calling_first(slam, "save_snapshot", killed):
            call_cli(_run_args(seq, out, "--max-frames", "20", "--overwrite"))
        raised = False
    except _Killed:
        raised = True
    after = {p.name: p.read_bytes() for p in out.iterdir()}
    checks = {
        "first run": first.code == 0,
        "killed": raised,
        "previous run unchanged": after == before,
        "no leftovers": not leftovers(out),
    }
    return _result("faults: kill while writing (--overwrite)", checks, f"{len(after)} files kept")


def check_signal_while_writing(work: Path, seq: Path) -> Result:
    """Ctrl-C while the outputs are written (the signal sent from the snapshot writer): the
    outputs are written whole, then the command ends with exit 130."""
    import mgslam.slam as slam

    out = work / "signal-while-writing"
    with calling_first(slam, "save_snapshot", interrupt()):
        call = call_cli(_run_args(seq, out, "--max-frames", "12"))
    state, summary = folder_state(out)
    checks = {
        "exit 130": call.code == 130,
        "whole run": state in ("complete", "interrupted") and summary.get("frames") == 12,
        "no leftovers": not leftovers(out),
        "no traceback": call.crash is None and no_traceback(call.err),
    }
    return _result("faults: Ctrl-C while writing", checks, f"{state}, {summary.get('frames')}")


class _Killed(BaseException):
    """Stands in for a kill: nothing in mgslam catches it."""


# ----------------------------------------------------------------------------- processes


def mgslam_process(
    argv: list[str], log: Path, env: dict[str, str] | None = None
) -> subprocess.Popen:
    """``python -m mgslam argv`` in a child process, stdout and stderr into ``log``."""
    environment = {**os.environ, "PYTHONPATH": str(ROOT), **(env or {})}
    with open(log, "w") as handle:
        return subprocess.Popen(
            [sys.executable, "-m", "mgslam", *argv],
            stdout=handle,
            stderr=subprocess.STDOUT,
            cwd=log.parent,
            env=environment,
        )


def wait_for(ready: Callable[[], bool], timeout: float = 60.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if ready():
            return True
        time.sleep(0.02)
    return False


def check_kill_tracking(work: Path, seq: Path, frames: int = 1) -> Result:
    """kill -9 while tracking: a partial run (trajectory and summary.json) that the tools read and
    name; a second writer meanwhile is refused; the next run needs --overwrite."""
    out = work / "kill-tracking"
    child = mgslam_process(_run_args(seq, out), work / "kill-tracking.log")
    reached = wait_for(checkpointed(out, frames))
    second = call_cli(_run_args(seq, out, "--overwrite")) if reached else CliCall(None, "", "")
    child.kill()
    child.wait()
    state, summary = folder_state(out)
    graph = call_cli(["graph", "summary", str(out)])
    est = str(out / "trajectory.tum")
    evaluated = call_cli(["eval", "--gt", str(seq / "groundtruth.txt"), "--est", est])
    again = call_cli(_run_args(seq, out, "--max-frames", "8"))
    checks = {
        "checkpoint reached": reached,
        "second writer refused": second.code == 2
        and "being written by another mgslam run" in second.err,
        "partial run left": state == "partial" and summary.get("frames", 0) >= frames,
        "tools name it": "partial run" in graph.err and "partial run" in evaluated.err,
        "next run needs --overwrite": again.code == 2 and "partial run" in again.err,
    }
    overwritten = call_cli(_run_args(seq, out, "--max-frames", "8", "--overwrite"))
    checks["--overwrite replaces it"] = overwritten.code == 0 and folder_state(out)[0] == "complete"
    checks["no leftovers"] = not leftovers(out)
    return _result(
        "faults: kill -9 while tracking", checks, f"{state}, {summary.get('frames')} frames"
    )


def check_kill_after(work: Path, seq: Path, seconds: float = 15.0, frames: int = 100) -> Result:
    """kill -9 ``seconds`` after the first tracked frame: a partial run of at least ``frames``
    frames (checkpoints every CHECKPOINT_FRAMES frames or CHECKPOINT_SECONDS)."""
    work.mkdir(parents=True, exist_ok=True)
    out = work / "kill-after"
    child = mgslam_process(_run_args(seq, out), work / "kill-after.log")
    started = wait_for(checkpointed(out))
    time.sleep(seconds)
    running = child.poll() is None
    child.kill()
    child.wait()
    state, summary = folder_state(out)
    checks = {
        "tracking started": started,
        "still running at the kill": running,
        f"partial run of {frames}+ frames": state == "partial"
        and summary.get("frames", 0) >= frames,
    }
    figure = f"{state}, {summary.get('frames')} frames after {seconds:g} s"
    return _result(f"faults: kill -9 after {seconds:g} s of tracking", checks, figure)


def check_kill_overwrite(work: Path, seq: Path) -> Result:
    """kill -9 of a run with --overwrite: the previous complete run stays whole."""
    out = work / "kill-overwrite"
    first = call_cli(_run_args(seq, out, "--max-frames", "8"))
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    child = mgslam_process(_run_args(seq, out, "--overwrite"), work / "kill-overwrite.log")
    staged = wait_for(lambda: any(out.parent.glob(f".{out.name}.mgslam-run-*")))
    time.sleep(1.5)  # tracking, checkpoints withheld: the target holds a complete run
    child.kill()
    child.wait()
    after = {p.name: p.read_bytes() for p in out.iterdir()}
    cleaned = call_cli(_run_args(seq, out, "--max-frames", "8", "--overwrite"))
    checks = {
        "first run": first.code == 0,
        "staged beside": staged,
        "previous run unchanged": after == before,
        "next run cleans up": cleaned.code == 0 and not leftovers(out),
    }
    return _result("faults: kill -9 of --overwrite", checks, f"{len(after)} files unchanged")


def check_startup_interrupt(work: Path, seq: Path, delay: float) -> Result:
    """SIGINT ``delay`` seconds after start (imports, config, opening the sequence): exit 130
    with one line."""
    out = work / f"startup-{delay:g}"
    log = work / f"startup-{delay:g}.log"
    child = mgslam_process(_run_args(seq, out), log)
    time.sleep(delay)
    child.send_signal(signal.SIGINT)
    code = child.wait(timeout=120)
    lines = [line for line in log.read_text().splitlines() if line.strip()]
    state = folder_state(out)[0]
    checks = {
        "exit 130": code == 130,
        "one line": lines == ["mgslam run: interrupted"]
        or (lines[-1:] == ["mgslam run: interrupted"] and "interrupt:" in lines[0]),
        "no traceback": no_traceback("\n".join(lines)),
        "folder whole": state in ("missing", "partial", "interrupted", "aborted"),
    }
    return _result(f"faults: Ctrl-C {delay:g} s after start", checks, f"{state}; {lines[-1:]}")


def check_second_writer(work: Path, seq: Path) -> Result:
    """A folder another process writes is refused with one line (exit 2); a lock left by a dead
    process is taken over."""
    from mgslam.locks import FileLock

    out = work / "locked"
    holder = subprocess.Popen(
        [sys.executable, "-c", _HOLD_LOCK, str(work / f".{out.name}.lock")],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert holder.stdout is not None
    holder.stdout.readline()  # the child holds the lock
    refused = call_cli(_run_args(seq, out, "--max-frames", "4"))
    holder.kill()  # a dead owner: its lock is free, its pid still in the file
    holder.wait()
    taken = call_cli(_run_args(seq, out, "--max-frames", "4"))
    lock = FileLock(work / f".{out.name}.lock")
    checks = {
        "refused, one line": refused.code == 2
        and len(refused.err_lines) == 1
        and f"pid {holder.pid}" in refused.err,
        "stale lock taken over": taken.code == 0 and folder_state(out)[0] == "complete",
        "lock removed": not lock.path.exists(),
    }
    return _result(
        "faults: second writer", checks, refused.err_lines[-1][:90] if refused.err_lines else ""
    )


_HOLD_LOCK = f"""
import sys, time
sys.path.insert(0, {str(ROOT)!r})
from mgslam.locks import FileLock
FileLock(sys.argv[1]).acquire()
print("held", flush=True)
time.sleep(600)
"""


_RENDER = f"""
import sys
sys.path.insert(0, {str(ROOT)!r})
from mgslam.data.synthetic_cache import cached_sequence
print(cached_sequence(sys.argv[1], "loop", 16, 15.0, 0, 64, 48, progress=False))
"""


def check_concurrent_renders(work: Path) -> Result:
    """Two processes render the same sequence into one (private) cache at once: both get the
    whole sequence; no temporary folder or lock is left."""
    from mgslam.data.synthetic_cache import sequence_complete

    folder = work / "cache" / "synthetic" / "tiny"
    children = [
        subprocess.Popen(
            [sys.executable, "-c", _RENDER, str(folder)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for _ in range(2)
    ]
    outputs = [child.communicate(timeout=300) for child in children]
    codes = [child.returncode for child in children]
    left = [p.name for p in folder.parent.iterdir() if p.name.startswith(".")]
    checks = {
        "both succeed": codes == [0, 0],
        "sequence whole": sequence_complete(folder),
        "no leftovers": not left,
        "no traceback": all(no_traceback(err) for _, err in outputs),
    }
    return _result("faults: two renderers, one cache", checks, f"exit {codes}")


def check_concurrent_builtin(work: Path) -> Result:
    """Two ``mgslam run`` of the built-in sequence at once into an empty cache (renders the
    400-frame sequence once: minutes): both succeed."""
    env = {"MGSLAM_CACHE": str(work / "builtin-cache")}
    children = [
        mgslam_process(
            ["run", "--out", str(work / f"builtin-{k}"), "--quiet", "--no-map", "--no-loop"]
            + ["--max-frames", "10"],
            work / f"builtin-{k}.log",
            env,
        )
        for k in range(2)
    ]
    codes = [child.wait(timeout=1800) for child in children]
    states = [folder_state(work / f"builtin-{k}")[0] for k in range(2)]
    logs = "\n".join((work / f"builtin-{k}.log").read_text() for k in range(2))
    checks = {
        "both succeed": codes == [0, 0] and states == ["complete", "complete"],
        "no traceback": no_traceback(logs),
    }
    return _result("faults: two runs of the built-in sequence, empty cache", checks, f"{codes}")


# ----------------------------------------------------------------------------- damaged frames


def check_damaged_frames(work: Path) -> Result:
    """A damaged first frame, a truncated JPEG, a frame of another size and a listed file that
    is missing: each skipped and listed with its reason, the others tracked (exit 0)."""
    seq = write_sequence(work / "damaged", frames=14, ext=".jpg")
    damage = {
        0: ("corrupt", lambda f: f.write_bytes(b"not a jpeg")),
        5: ("truncated JPEG", lambda f: f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])),
        9: ("expected 160x120", lambda f: cv2.imwrite(str(f), np.zeros((60, 80, 3), np.uint8))),
        12: ("does not exist", lambda f: f.unlink()),
    }
    for index, (_, hurt) in damage.items():
        hurt(frame_file(seq, index))
    out = work / "damaged-run"
    call = call_cli(_run_args(seq, out))
    state, summary = folder_state(out)
    skipped = {s["frame"]: s["reason"] for s in summary.get("skipped_frames", [])}
    total = 2 * 14 - 2  # 14 poses there and back
    checks = {
        "exit 0": call.code == 0,
        "whole run": state == "complete",
        "skipped and listed": sorted(skipped) == sorted(damage)
        and all(reason in skipped[i] for i, (reason, _) in damage.items()),
        "others tracked": summary.get("frames") == total - len(damage),
        "no traceback": call.crash is None and no_traceback(call.err),
    }
    return _result("faults: damaged frames mid-sequence", checks, f"skipped {sorted(skipped)}")


def check_too_many_damaged(work: Path) -> Result:
    """More than data.max_skipped of the frames damaged: the run ends with one error line
    (exit 2) after the outputs of what was tracked."""
    seq = write_sequence(work / "mostly-damaged", frames=14)
    for index in range(3, 26, 2):
        frame_file(seq, index).write_bytes(b"")
    out = work / "mostly-damaged-run"
    call = call_cli(_run_args(seq, out, "--set", "data.max_skipped=0.3"))
    errors = [line for line in call.err_lines if not line.startswith("warning: skipping")]
    state, summary = folder_state(out)
    checks = {
        "exit 2": call.code == 2,
        "one error line": len(errors) == 1 and "data.max_skipped" in errors[0],
        "names the sequence": str(seq) in (errors or [""])[0],
        "tracked part written": state == "interrupted" and "error" in summary,
        "no traceback": call.crash is None and no_traceback(call.err),
    }
    return _result("faults: too many damaged frames", checks, (errors or [""])[0][-90:])


# ----------------------------------------------------------------------------- threads


def check_threads_before_workers(work: Path) -> Result:
    """``run.threads`` pins torch in the main thread before the pipeline's threads start (no
    thread is importing torch meanwhile: the race of a partially initialized module)."""
    code = (
        "import sys\n"
        f"sys.path.insert(0, {str(ROOT)!r})\n"
        "from mgslam.config import load_config\n"
        "from mgslam.slam import _pin_threads_and_seed\n"
        "config = load_config('default')\n"
        "assert 'torch' not in sys.modules\n"
        "_pin_threads_and_seed(config, 1, 0)\n"
        "import torch\n"
        "print(torch.get_num_threads())\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    checks = {"torch pinned up front": proc.returncode == 0 and proc.stdout.split()[-1:] == ["1"]}
    return _result("faults: run.threads before worker threads", checks, proc.stderr[-80:])
