"""DSO (Engel et al., direct sparse odometry) as a peer: its ``dso_dataset`` binary on our frames.

The frames our readers produce (undistorted, resized) are written as grey PNGs into a folder
with a ``times.txt`` and a pinhole ``camera.txt`` of their exact resolution (``none``: DSO
rectifies nothing; its radial-tangential model lacks k3, so distortion is removed beforehand).
DSO builds an image pyramid by halving while both sides are even, and needs at least three
levels: frames are cropped (centred, the principal point shifted) to sides that are multiples of
``DSO_MULTIPLE``, which leaves the pinhole model exact. It runs headless with ``preset=0 mode=1``
(no photometric calibration here) and ``logallposes=1`` (a patch of ours: every tracked frame,
not only the marginalized keyframes), and its ``result.txt`` (``timestamp tx ty tz qx qy qz qw``,
camera-to-world) is matched to our frames by timestamp. DSO is odometry (no loop closure) and
non-deterministic (its threads): compare several trials. Build it with tools/peers/build_dso.sh.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import tempfile
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from mgslam.bench.peers import PeerResult, materialize, peer_ate
from mgslam.camera import Intrinsics
from mgslam.data.frame import Frame
from mgslam.errors import MgslamError
from mgslam.geometry import quat_to_rot
from mgslam.trajectory import Trajectory

__all__ = [
    "DsoError",
    "DsoInput",
    "crop_box",
    "dso_binary",
    "dso_trial",
    "match_frames",
    "read_result",
    "run_dso",
    "write_camera",
    "write_inputs",
]

BINARY_ENV = "MGSLAM_DSO"  # path of dso_dataset, where not in the default place
DEFAULT_BINARY = Path("~/.cache/mgslam/peers/bin/dso_dataset")
DSO_MULTIPLE = 8  # sides cropped to multiples of this: 3 halvings, 4 pyramid levels
# logallposes=1 (tools/peers/dso-log-all-frames.patch): every tracked frame in result.txt, where
# DSO alone writes only the keyframes it has marginalized (not the last active window)
DSO_OPTIONS = ("preset=0", "mode=1", "nogui=1", "quiet=1", "nolog=1", "logallposes=1")
MATCH_TOLERANCE = 1e-3  # s: a result timestamp names the frame within this
LOG_TAIL = 20  # lines of DSO's output kept with a failure


class DsoError(MgslamError):
    """DSO did not run or gave no poses; ``log_tail`` holds the end of its output."""

    def __init__(self, message: str, log_tail: str = ""):
        super().__init__(message)
        self.log_tail = log_tail


@dataclass
class DsoInput:
    """A sequence written for DSO: image folder, calibration, times and our frame timestamps."""

    images: Path
    camera: Path
    times: Path
    timestamps: np.ndarray
    intrinsics: Intrinsics  # of the written (cropped) images


def dso_binary(binary: str | Path | None = None) -> Path:
    """The ``dso_dataset`` executable: ``binary``, else ``$MGSLAM_DSO``, else the build cache."""
    chosen = binary or os.environ.get(BINARY_ENV) or DEFAULT_BINARY
    path = Path(chosen).expanduser()
    if not (path.is_file() and os.access(path, os.X_OK)):
        raise DsoError(
            f"DSO binary not found: {path} (build it with tools/peers/build_dso.sh"
            f" or set ${BINARY_ENV})"
        )
    return path


def crop_box(width: int, height: int, multiple: int = DSO_MULTIPLE) -> tuple[int, int, int, int]:
    """(x0, y0, w, h): the centred crop whose sides are the largest multiples of ``multiple``."""
    w, h = width // multiple * multiple, height // multiple * multiple
    if w < multiple or h < multiple:
        raise MgslamError(f"a {width}x{height} image is too small for DSO")
    return (width - w) // 2, (height - h) // 2, w, h


def write_camera(path: str | Path, k: Intrinsics) -> Path:
    """DSO's ``camera.txt`` for undistorted images: pinhole ``k`` in pixels, no rectification."""
    if k.is_distorted:
        raise MgslamError("DSO gets undistorted images: the intrinsics still have distortion")
    path = Path(path)
    path.write_text(
        f"Pinhole {k.fx:.6f} {k.fy:.6f} {k.cx:.6f} {k.cy:.6f} 0\n"
        f"{k.width} {k.height}\nnone\n{k.width} {k.height}\n"
    )
    return path


def write_inputs(
    frames: Iterable[Frame], folder: str | Path, multiple: int = DSO_MULTIPLE
) -> DsoInput:
    """Write ``frames`` (grey, cropped for DSO's pyramid) with camera.txt and times.txt."""
    frames = materialize(frames)
    folder = Path(folder)
    images = folder / "images"
    if images.exists():
        shutil.rmtree(images)
    images.mkdir(parents=True)
    k = frames[0].intrinsics
    x0, y0, w, h = crop_box(k.width, k.height, multiple)
    lines = []
    for i, frame in enumerate(frames):
        grey = (
            frame.image if frame.image.ndim == 2 else cv2.cvtColor(frame.image, cv2.COLOR_RGB2GRAY)
        )
        if grey.shape != (k.height, k.width):
            raise MgslamError(f"frame {frame.index} is not {k.width}x{k.height} like the first")
        name = images / f"{i:06d}.png"
        if not cv2.imwrite(str(name), np.ascontiguousarray(grey[y0 : y0 + h, x0 : x0 + w])):
            raise MgslamError("cannot write image", name)
        lines.append(f"{i} {frame.timestamp:.6f}\n")
    times = folder / "times.txt"  # DSO reads it next to the image folder
    times.write_text("".join(lines))
    cropped = Intrinsics(k.fx, k.fy, k.cx - x0, k.cy - y0, w, h)
    camera = write_camera(folder / "camera.txt", cropped)
    stamps = np.array([round(f.timestamp, 6) for f in frames])
    return DsoInput(images, camera, times, stamps, cropped)


def read_result(path: str | Path) -> tuple[Trajectory, int]:
    """DSO's ``result.txt`` (TUM layout, camera-to-world) and the count of non-finite poses.

    DSO writes ``nan`` for a frame whose tracking diverged; such rows are dropped (that frame
    has no pose). An empty file is no poses.
    """
    path = Path(path)
    if not path.is_file():
        raise DsoError(f"DSO wrote no result file {path}")
    rows, dropped = [], 0
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip() or line.startswith("#"):
            continue
        parts = line.split()
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise MgslamError(f"not a number in {line[:80]!r}", path, number) from None
        if len(values) != 8:
            raise MgslamError(f"expected 8 numbers, found {len(values)}", path, number)
        if not np.all(np.isfinite(values)) or np.linalg.norm(values[4:]) < 1e-6:
            dropped += 1
            continue
        rows.append(values)
    table = np.array(rows).reshape(-1, 8)
    poses = np.tile(np.eye(4), (len(table), 1, 1))
    if len(table):
        poses[:, :3, :3] = quat_to_rot(
            table[:, 4:8] / np.linalg.norm(table[:, 4:8], axis=1)[:, None]
        )
        poses[:, :3, 3] = table[:, 1:4]
    return Trajectory(table[:, 0], poses), dropped


def match_frames(
    stamps: Sequence[float] | np.ndarray, result: Trajectory, tolerance: float = MATCH_TOLERANCE
) -> Trajectory:
    """The result's poses at our frames' ``stamps`` (nearest within ``tolerance``), in order.

    A frame posed more than once (DSO re-posts none, but be safe) keeps its last pose.
    """
    stamps = np.asarray(stamps, dtype=np.float64)
    chosen: dict[int, np.ndarray] = {}
    if len(stamps):
        for t, pose in zip(result.timestamps, result.poses, strict=True):
            i = int(np.argmin(np.abs(stamps - t)))
            if abs(stamps[i] - t) <= tolerance:
                chosen[i] = pose
    order = sorted(chosen)
    return Trajectory(stamps[order], np.array([chosen[i] for i in order]).reshape(-1, 4, 4))


def _tail(text: str, lines: int = LOG_TAIL) -> str:
    kept = [line for line in text.splitlines() if line.strip()]
    return "\n".join(kept[-lines:])


def _hwm_mb(pid: int) -> float | None:
    """The peak resident memory (VmHWM) of process ``pid`` in MiB, None where unreadable."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return None


def _run_child(
    command: list[str], cwd: Path, log: Path, timeout_s: float, poll_s: float = 0.05
) -> tuple[int | None, float, float | None]:
    """Run ``command``: (exit status or None on timeout, wall seconds, peak RSS MiB).

    The peak is the child's own: its VmHWM, polled every ``poll_s`` (exec starts it afresh;
    getrusage of a child would count the memory of this Python process it was forked from).
    """
    peak: float | None = None
    with log.open("wb") as out:
        started = time.perf_counter()
        proc = subprocess.Popen(command, cwd=cwd, stdout=out, stderr=subprocess.STDOUT)
        status: int | None = None
        while True:
            hwm = _hwm_mb(proc.pid)
            if hwm is not None:
                peak = hwm if peak is None else max(peak, hwm)
            pid, code, _ = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                status = os.waitstatus_to_exitcode(code)
                break
            if time.perf_counter() - started > timeout_s:
                proc.kill()
                os.wait4(proc.pid, 0)
                break
            time.sleep(poll_s)
        seconds = time.perf_counter() - started
        proc.returncode = status if status is not None else -9  # reaped: keep Popen quiet
    return status, seconds, peak


def _log_stats(text: str) -> dict[str, Any]:
    """Resets, loss and DSO's own timing from its output."""
    stats: dict[str, Any] = {
        "resets": text.count("RESETTING!"),
        "lost": "LOST!!" in text,
        "all_frames": "LOGGING ALL FRAME POSES!" in text,  # else keyframes only
    }
    multi = re.search(r"([\d.]+)ms per frame \(multi core\)", text)
    if multi:
        stats["dso_ms_per_frame"] = float(multi.group(1))
    return stats


def run_dso(
    frames: Iterable[Frame],
    *,
    binary: str | Path | None = None,
    work_dir: str | Path | None = None,
    timeout_s: float = 900.0,
    options: Sequence[str] = DSO_OPTIONS,
    multiple: int = DSO_MULTIPLE,
) -> PeerResult:
    """Run ``dso_dataset`` on ``frames``; its poses matched to our frames' timestamps.

    ``seconds`` is the wall time of the DSO process (start to exit, reading the images
    included); ``stats`` holds its peak memory (``peak_memory_mb``: the DSO process's own
    VmHWM, polled), resets,
    whether it reported losing track, and the crop. Raises ``DsoError`` (with the log's tail)
    where it crashes, times out or poses nothing. ``work_dir`` (a temporary folder when None,
    removed afterwards) keeps the inputs, ``result.txt`` and ``dso.log``.
    """
    exe = dso_binary(binary)
    frames = materialize(frames)
    own = work_dir is None
    root = Path(tempfile.mkdtemp(prefix="mgslam-dso-")) if own else Path(work_dir)
    root.mkdir(parents=True, exist_ok=True)
    try:
        given = write_inputs(frames, root, multiple)
        result_file = root / "result.txt"
        result_file.unlink(missing_ok=True)
        log = root / "dso.log"
        command = [str(exe), f"files={given.images}", f"calib={given.camera}", *options]
        status, seconds, peak = _run_child(command, root, log, timeout_s)
        text = log.read_text(errors="replace")
        tail = _tail(text)
        if status is None:
            raise DsoError(f"DSO timed out after {timeout_s:g} s", tail)
        if status != 0:
            why = f"signal {-status}" if status < 0 else f"exit status {status}"
            raise DsoError(f"DSO failed ({why})", tail)
        estimate, dropped = read_result(result_file)
        posed = match_frames(given.timestamps, estimate)
        if len(posed) == 0:
            resets = _log_stats(text)["resets"]
            why = f" ({resets} resets: its initialization failed)" if resets else ""
            raise DsoError(f"DSO posed no frame{why}", tail)
        last = int(np.argmin(np.abs(given.timestamps - posed.timestamps[-1])))
        stats = {
            "peak_memory_mb": peak,
            "last_posed": last,  # index of the last frame posed (its track lost after it)
            "nan_poses": dropped,  # frames DSO wrote as nan (tracking diverged), left out
            "size": [given.intrinsics.width, given.intrinsics.height],
            "command": " ".join(command[:1] + list(options)),
            **_log_stats(text),
        }
        return PeerResult("dso", posed, seconds, len(frames), stats)
    finally:
        if own:
            shutil.rmtree(root, ignore_errors=True)


def dso_trial(
    frames: list[Frame], gt: Trajectory | None, timeout_s: float = 900.0, **kwargs: Any
) -> dict[str, Any]:
    """One benchmark trial of DSO: the record's figures (``error`` and ``log_tail`` on failure)."""
    try:
        result = run_dso(frames, timeout_s=timeout_s, **kwargs)
    except MgslamError as exc:  # DsoError, or a result file that does not read
        tail = exc.log_tail if isinstance(exc, DsoError) else ""
        return {"error": str(exc), "log_tail": tail, "frames": len(frames)}
    # DSO stops where it loses track: its rate is over the frames it processed
    processed = result.stats["last_posed"] + 1 if result.stats["lost"] else len(frames)
    return {
        "ate": None if gt is None else peer_ate(gt, result),
        "fps": processed / result.seconds if result.seconds > 0 else None,
        "processed": processed,
        "posed_timestamps": [float(t) for t in result.trajectory.timestamps],
        "time_s": result.seconds,
        "frames": len(frames),
        "registered": result.registered,
        "peak_memory_mb": result.stats["peak_memory_mb"],
        "resets": result.stats["resets"],
        "lost": result.stats["lost"],
        "size": result.stats["size"],
        "all_frames": result.stats["all_frames"],
        "last_posed": result.stats["last_posed"],
        "nan_poses": result.stats["nan_poses"],
    }
