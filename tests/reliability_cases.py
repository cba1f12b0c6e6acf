"""The reliability cases of mgslam: bad input to every command, tracking failures, crash safety,
a long sequence and reproducibility. tests/test_reliability.py runs them one test each;
tools/robustness.py runs them all and prints a table.

Bad input goes through the real command line in this process (``mgslam.cli.main.main``): a case
passes when the command returns exit status 2 and writes exactly one line to stderr, naming the
offending file.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import signal
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from shared_data import SHARED_DATA

from mgslam.data.memory import FrameList

EUROC_MICRO = SHARED_DATA / "euroc_v101_micro"

SMALL = (160, 120)  # synthetic tracking cases: image size
BASE_FRAMES = 34  # frames of the synthetic tracking cases


# ----------------------------------------------------------------------------- harness


@dataclass
class Result:
    """One row of the table."""

    case: str
    passed: bool
    outcome: str
    figure: str = ""


@dataclass
class CliCall:
    """What one in-process ``mgslam`` call did."""

    code: int | None
    out: str
    err: str
    crash: str | None = None  # an exception that escaped the command

    @property
    def err_lines(self) -> list[str]:
        return [line for line in self.err.splitlines() if line.strip()]


def call_cli(argv: list[str]) -> CliCall:
    """Run ``mgslam argv`` in this process, capturing its output and exit status."""
    from mgslam.cli.main import main

    out, err = io.StringIO(), io.StringIO()
    crash = None
    code: int | None
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(argv)
        except SystemExit as exc:  # argparse
            code = exc.code if isinstance(exc.code, int) else 1
        except Exception as exc:  # noqa: BLE001 - exactly what this check looks for
            code, crash = None, f"{type(exc).__name__}: {exc}"
    return CliCall(code, out.getvalue(), err.getvalue(), crash)


def judge_error(call: CliCall, needle: str) -> tuple[bool, str]:
    """Exit status 2 with one stderr line that names ``needle``; the verdict and what happened."""
    if call.crash is not None:
        return False, f"crash: {call.crash}"[:160]
    lines = call.err_lines
    text = lines[-1] if lines else ""
    if call.code != 2:
        return False, f"exit {call.code}: {text}"[:160]
    if len(lines) != 1:
        return False, f"{len(lines)} stderr lines: {' | '.join(lines)}"[:160]
    if needle not in text:
        return False, f"error does not name {needle!r}: {text}"[:160]
    return True, text


# ----------------------------------------------------------------------------- inputs


def textured(seed: int, width: int = 64, height: int = 48) -> np.ndarray:
    """A smooth random BGR texture."""
    rng = np.random.default_rng(seed)
    coarse = rng.integers(0, 200, size=(height // 8 + 1, width // 8 + 1, 3)).astype(np.uint8)
    return cv2.resize(coarse, (width, height), interpolation=cv2.INTER_LINEAR)


def unwritable_folder(root: Path) -> Path:
    """An existing folder this process cannot create files in.

    Non-root: a folder under ``root`` with mode 0555. Root ignores modes, so there /sys/fs (sysfs
    refuses new files) stands in; nothing is created there.
    """
    if os.geteuid() != 0:
        folder = root / "read-only"
        folder.mkdir(exist_ok=True)
        folder.chmod(0o555)
        return folder
    return Path("/sys/fs")


class Inputs:
    """Small input files for the bad-input cases, built under ``root`` on demand."""

    def __init__(self, root: Path, run_dir: Path | None = None):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self._run_dir = run_dir
        self._count = 0

    def path(self, name: str) -> Path:
        """A fresh path ``root/<n>-name`` (nothing there yet)."""
        self._count += 1
        return self.root / f"{self._count:02d}-{name}"

    def text(self, name: str, content: str | bytes) -> Path:
        path = self.path(name)
        if isinstance(content, bytes):
            path.write_bytes(content)
        else:
            path.write_text(content)
        return path

    def tum(self, frames: int = 6, name: str = "seq") -> Path:
        """A TUM folder of ``frames`` 64x48 images with calibration.txt and groundtruth.txt."""
        root = self.path(name)
        (root / "rgb").mkdir(parents=True)
        lines = ["# timestamp filename"]
        for i in range(frames):
            stamp = f"{100.0 + i / 30:.6f}"
            cv2.imwrite(str(root / "rgb" / f"{stamp}.png"), textured(i))
            lines.append(f"{stamp} rgb/{stamp}.png")
        (root / "rgb.txt").write_text("\n".join(lines) + "\n")
        (root / "calibration.txt").write_text("40 40 31.5 23.5\n")
        gt = [f"{100.0 + i / 30:.6f} {0.01 * i} 0 0 0 0 0 1" for i in range(frames)]
        (root / "groundtruth.txt").write_text("\n".join(gt) + "\n")
        return root

    def tum_frame(self, root: Path, index: int) -> Path:
        """The image file of frame ``index`` of a folder made by ``tum``."""
        return root / "rgb" / f"{100.0 + index / 30:.6f}.png"

    def trajectory(self, stamps: list[float], name: str = "traj.tum") -> Path:
        """A TUM file of poses on a circle (not a line: Sim(3) alignment needs that)."""
        lines = [
            f"{t:.6f} {math.cos(i):.6f} {math.sin(i):.6f} {0.1 * i:.6f} 0 0 0 1"
            for i, t in enumerate(stamps)
        ]
        return self.text(name, "\n".join(lines) + "\n")

    def run_dir(self) -> Path:
        """A real run folder (a short synthetic run with loop detection, mapping off)."""
        if self._run_dir is None:
            self._run_dir = synthetic_run(self.path("run"), frames=16)
        return self._run_dir

    def run_copy(self, drop: tuple[str, ...] = ()) -> Path:
        """A copy of ``run_dir`` without the files ``drop``."""
        import shutil

        target = self.path("run-copy")
        shutil.copytree(self.run_dir(), target)
        for name in drop:
            (target / name).unlink()
        return target

    def unwritable(self) -> Path:
        return unwritable_folder(self.root)


# ----------------------------------------------------------------------------- bad input


@dataclass
class BadInput:
    """A bad-input case: ``build`` makes the inputs and returns (argv, text the error names)."""

    name: str
    build: Callable[[Inputs], tuple[list[str], str]]

    def check(self, inputs: Inputs) -> Result:
        argv, needle = self.build(inputs)
        passed, outcome = judge_error(call_cli(argv), needle)
        return Result(self.name, passed, outcome, f"mgslam {' '.join(argv[:2])} ... -> exit 2")


def _run(inputs: Inputs, seq: Path, *extra: str) -> list[str]:
    out = inputs.path("out")
    return ["run", str(seq), "--out", str(out), "--quiet", "--no-loop", "--no-map", *extra]


def _outside_principal_point(inputs: Inputs) -> tuple[list[str], str]:
    seq = inputs.tum()
    (seq / "calibration.txt").write_text("40 40 31.5 60\n")  # cy below the 48-row image
    return _run(inputs, seq), "calibration.txt"


def _stamps(inputs: Inputs, second: str) -> tuple[list[str], str]:
    seq = inputs.tum()
    lines = (seq / "rgb.txt").read_text().splitlines()
    name = lines[2].split()[1]
    lines[2] = f"{second if second != 'same' else lines[1].split()[0]} {name}"
    (seq / "rgb.txt").write_text("\n".join(lines) + "\n")
    return _run(inputs, seq), "rgb.txt:3"


def _holds_run(inputs: Inputs) -> tuple[list[str], str]:
    seq = inputs.tum()
    out = inputs.path("out")
    out.mkdir()
    (out / "summary.json").write_text("{}\n")
    argv = ["run", str(seq), "--out", str(out), "--quiet", "--no-loop", "--no-map"]
    return argv, "--overwrite"


def _config(inputs: Inputs, text: str) -> tuple[list[str], str]:
    config = inputs.text("config.yaml", text)
    return _run(inputs, inputs.tum(), "--config", str(config)), config.name


def _eval(inputs: Inputs, est_text: str) -> tuple[list[str], str]:
    gt = inputs.trajectory([1.0, 2.0, 3.0, 4.0], "gt.tum")
    est = inputs.text("est.tum", est_text)
    return ["eval", "--gt", str(gt), "--est", str(est)], est.name


def _npz_garbage(inputs: Inputs, truncate: bool) -> Path:
    run = inputs.run_copy()
    npz = run / "graph.npz"
    data = npz.read_bytes()
    npz.write_bytes(data[: len(data) // 3] if truncate else b"PK\x03\x04 garbage")
    return run


def _summary(inputs: Inputs, text: str) -> Path:
    run = inputs.run_copy()
    (run / "summary.json").write_text(text)
    return run


BAD_INPUT: list[BadInput] = [
    # mgslam run: dataset paths and images
    BadInput("run: nonexistent path", lambda i: (_run(i, i.path("missing")), "missing")),
    BadInput("run: empty folder", lambda i: (_run(i, _mkdir(i.path("empty"))), "empty")),
    BadInput(
        "run: unknown layout",
        lambda i: (_run(i, _mkdir(i.path("odd"), {"notes.txt": "x"})), "unknown dataset layout"),
    ),
    BadInput("run: empty rgb.txt", lambda i: (_run(i, _empty_rgb(i)), "rgb.txt")),
    BadInput(
        "run: unknown --dataset",
        lambda i: (_run(i, i.tum(), "--dataset", "nuscenes"), "unknown dataset kind"),
    ),
    # (a corrupt, truncated, missing or resized frame is skipped: tests/fault_cases.py)
    BadInput("run: principal point outside the image", _outside_principal_point),
    BadInput("run: non-monotonic timestamps", lambda i: _stamps(i, "50.0")),
    BadInput("run: duplicated timestamps", lambda i: _stamps(i, "same")),
    BadInput("run: corrupt video", lambda i: _video(i)),
    # calibration, trajectory and config files
    BadInput("run: malformed --calib", lambda i: _calib(i, "525 525 x 240\n")),
    BadInput("run: empty --calib", lambda i: _calib(i, "")),
    BadInput("run: missing --calib", lambda i: _calib(i, None)),
    BadInput("run: malformed --gt", lambda i: _gt(i, "100.0 1 2 3\n")),
    BadInput("run: non-monotonic --gt", lambda i: _gt(i, _tum_lines([100.1, 100.0]))),
    BadInput("run: config that does not parse", lambda i: _config(i, "data: [unclosed\n")),
    BadInput("run: config with unknown key", lambda i: _config(i, "data:\n  widht: 320\n")),
    BadInput("run: config with wrong type", lambda i: _config(i, "data:\n  width: wide\n")),
    BadInput("run: config not a mapping", lambda i: _config(i, "- a\n- b\n")),
    BadInput("run: missing --config", lambda i: _run_missing_config(i)),
    BadInput(
        "run: --set wrong type",
        lambda i: (
            _run(i, i.tum(), "--set", "frontend.patch_lifetime=big"),
            "frontend.patch_lifetime",
        ),
    ),
    BadInput(
        "run: --set unknown key",
        lambda i: (_run(i, i.tum(), "--set", "nope.key=1"), "unknown key 'nope'"),
    ),
    BadInput("run: --stride 0", lambda i: (_run(i, i.tum(), "--stride", "0"), "--stride")),
    # output folders
    BadInput("run: output folder holds a run", _holds_run),
    BadInput(
        "run: unwritable output folder",
        lambda i: (_run_out(i, i.unwritable()), str(i.unwritable())),
    ),
    BadInput(
        "run: output below a file",
        lambda i: (_run_out(i, i.text("file", "x") / "out"), "file"),
    ),
    # mgslam synth
    BadInput(
        "synth: output folder not empty",
        lambda i: (
            ["synth", "--out", str(_mkdir(i.path("full"), {"x.txt": "x"})), "--quiet"],
            "full",
        ),
    ),
    BadInput(
        "synth: unwritable output folder",
        lambda i: (["synth", "--out", str(i.unwritable() / "seq"), "--quiet"], str(i.unwritable())),
    ),
    BadInput(
        "synth: nonexistent --path file",
        lambda i: (
            ["synth", "--out", str(i.path("s")), "--path", str(i.path("nope.tum"))],
            "nope.tum",
        ),
    ),
    BadInput(
        "synth: malformed --path file",
        lambda i: (
            ["synth", "--out", str(i.path("s")), "--path", str(i.text("p.tum", "1 2\n"))],
            "p.tum",
        ),
    ),
    BadInput(
        "synth: --frames 1", lambda i: (["synth", "--out", str(i.path("s")), "--frames", "1"], "1")
    ),
    BadInput(
        "synth: --frames not a number",
        lambda i: (["synth", "--out", str(i.path("s")), "--frames", "many"], "--frames"),
    ),
    BadInput(
        "synth: --rate 0", lambda i: (["synth", "--out", str(i.path("s")), "--rate", "0"], "rate")
    ),
    # mgslam eval
    BadInput(
        "eval: nonexistent file",
        lambda i: (["eval", "--gt", str(i.path("gt.tum")), "--est", "x"], "gt.tum"),
    ),
    BadInput("eval: empty file", lambda i: _eval(i, "")),
    BadInput("eval: malformed line", lambda i: _eval(i, "1.0 0 0 0 0 0 0\n")),
    BadInput("eval: non-monotonic timestamps", lambda i: _eval(i, _tum_lines([2.0, 1.0, 3.0]))),
    BadInput("eval: duplicated timestamps", lambda i: _eval(i, _tum_lines([1.0, 2.0, 2.0]))),
    BadInput("eval: non-finite value", lambda i: _eval(i, "1.0 nan 0 0 0 0 0 1\n")),
    BadInput("eval: no common timestamps", lambda i: _eval(i, _tum_lines([50.0, 51.0, 52.0]))),
    BadInput("eval: unwritable --json", lambda i: _eval_json(i)),
    # mgslam graph / export / view / query / render / eval-map on run folders
    BadInput("graph: nonexistent run", lambda i: (["graph", "summary", str(i.path("r"))], "r")),
    BadInput(
        "graph: empty folder", lambda i: (["graph", "summary", str(_mkdir(i.path("e")))], "e")
    ),
    BadInput(
        "graph: corrupt graph.npz",
        lambda i: (["graph", "summary", str(_npz_garbage(i, False))], "graph.npz"),
    ),
    BadInput(
        "graph: truncated graph.npz",
        lambda i: (["graph", "dot", str(_npz_garbage(i, True))], "graph.npz"),
    ),
    BadInput(
        "graph: npz of other arrays",
        lambda i: (["graph", "summary", str(_other_npz(i))], "graph.npz"),
    ),
    BadInput(
        "graph: plot into unwritable folder",
        lambda i: (
            ["graph", "plot", str(i.run_dir()), "--out", str(i.unwritable())],
            str(i.unwritable()),
        ),
    ),
    BadInput(
        "graph: residuals of unknown frame",
        lambda i: (
            ["graph", "residuals", str(i.run_dir()), "99999", "--out", str(i.path("r.png"))],
            "99999",
        ),
    ),
    BadInput(
        "export: nonexistent run",
        lambda i: (["export", "tum", str(i.path("r")), "--out", str(i.path("t"))], "r"),
    ),
    BadInput(
        "export: corrupt graph.npz",
        lambda i: (
            ["export", "ply", str(_npz_garbage(i, False)), "--out", str(i.path("p"))],
            "graph.npz",
        ),
    ),
    BadInput(
        "export: colmap into a non-empty folder",
        lambda i: (
            ["export", "colmap", str(i.run_dir()), "--out", str(_mkdir(i.path("c"), {"x": "x"}))],
            "c",
        ),
    ),
    BadInput(
        "export: ply into unwritable folder",
        lambda i: (
            ["export", "ply", str(i.run_dir()), "--out", str(i.unwritable() / "p.ply")],
            str(i.unwritable()),
        ),
    ),
    BadInput(
        "export: tum into unwritable folder",
        lambda i: (
            ["export", "tum", str(i.run_dir()), "--out", str(i.unwritable() / "t.tum")],
            str(i.unwritable()),
        ),
    ),
    BadInput(
        "export: run without trajectory",
        lambda i: (
            ["export", "kitti", str(i.run_copy(("trajectory.tum",))), "--out", str(i.path("k"))],
            "trajectory.tum",
        ),
    ),
    BadInput("view: nonexistent run", lambda i: (["view", str(i.path("r"))], "r")),
    BadInput("query: nonexistent run", lambda i: (["query", str(i.path("r")), "a chair"], "r")),
    BadInput(
        "query: run without keyframe index",
        lambda i: (["query", str(_mkdir(i.path("q"), {"summary.json": "{}"})), "a chair"], "q"),
    ),
    BadInput("query: corrupt keyframe index", lambda i: _query_corrupt(i)),
    BadInput("render: nonexistent run", lambda i: (["render", str(i.path("r"))], "r")),
    BadInput(
        "render: corrupt summary.json",
        lambda i: (["render", str(_summary(i, "{not json"))], "summary.json"),
    ),
    BadInput(
        "render: summary.json not a mapping",
        lambda i: (["render", str(_summary(i, "[1, 2]\n"))], "summary.json"),
    ),
    BadInput(
        "render: corrupt map.ply",
        lambda i: (["render", str(_with_map(i, b"garbage"))], "map.ply"),
    ),
    BadInput(
        "eval-map: truncated map.ply",
        lambda i: (["eval-map", str(_with_map(i, None)), "--no-lpips"], "map.ply"),
    ),
    BadInput("render: run without map", lambda i: (["render", str(i.run_dir())], "map.ply")),
    BadInput("eval-map: nonexistent run", lambda i: (["eval-map", str(i.path("r"))], "r")),
    BadInput(
        "eval-map: run without map",
        lambda i: (["eval-map", str(i.run_dir()), "--no-lpips"], "map.ply"),
    ),
]


def _mkdir(path: Path, files: dict[str, str] | None = None) -> Path:
    path.mkdir(parents=True)
    for name, text in (files or {}).items():
        (path / name).write_text(text)
    return path


def _empty_rgb(inputs: Inputs) -> Path:
    seq = inputs.tum()
    (seq / "rgb.txt").write_text("# timestamp filename\n")
    return seq


def _video(inputs: Inputs) -> tuple[list[str], str]:
    video = inputs.text("clip.mp4", b"\x00\x00\x00\x18ftypmp42 this is not a video")
    calib = inputs.text("calib.txt", "40 40 32 24\n")
    return _run(inputs, video, "--calib", str(calib)), "clip.mp4"


def _calib(inputs: Inputs, text: str | None) -> tuple[list[str], str]:
    calib = inputs.path("calib.txt") if text is None else inputs.text("calib.txt", text)
    return _run(inputs, inputs.tum(), "--calib", str(calib)), calib.name


def _tum_lines(stamps: list[float]) -> str:
    return "".join(f"{t} {0.1 * i} 0 0 0 0 0 1\n" for i, t in enumerate(stamps))


def _gt(inputs: Inputs, text: str) -> tuple[list[str], str]:
    gt = inputs.text("gt.txt", text)
    return _run(inputs, inputs.tum(), "--gt", str(gt)), gt.name


def _run_missing_config(inputs: Inputs) -> tuple[list[str], str]:
    config = inputs.path("absent.yaml")
    return _run(inputs, inputs.tum(), "--config", str(config)), config.name


def _run_out(inputs: Inputs, out: Path) -> list[str]:
    return ["run", str(inputs.tum()), "--out", str(out), "--quiet", "--no-loop", "--no-map"]


def _eval_json(inputs: Inputs) -> tuple[list[str], str]:
    gt = inputs.trajectory([1.0, 2.0, 3.0, 4.0], "gt.tum")
    est = inputs.trajectory([1.0, 2.0, 3.0, 4.0], "est.tum")
    target = inputs.unwritable() / "figures.json"
    return ["eval", "--gt", str(gt), "--est", str(est), "--json", str(target)], str(target)


def _other_npz(inputs: Inputs) -> Path:
    run = inputs.run_copy()
    np.savez(run / "graph.npz", something=np.zeros(3))
    return run


def _with_map(inputs: Inputs, content: bytes | None) -> Path:
    """A run copy with a map.ply of ``content`` (None: a valid header with the data cut off)."""
    run = inputs.run_copy()
    if content is None:
        fields = [
            "x",
            "y",
            "z",
            "f_dc_0",
            "f_dc_1",
            "f_dc_2",
            "opacity",
            "scale_0",
            "scale_1",
            "scale_2",
            "rot_0",
            "rot_1",
            "rot_2",
            "rot_3",
        ]
        header = ["ply", "format binary_little_endian 1.0", "element vertex 100"]
        header += [f"property float {f}" for f in fields] + ["end_header"]
        content = ("\n".join(header) + "\n").encode() + b"\x00" * 64
    (run / "map.ply").write_bytes(content)
    return run


def _query_corrupt(inputs: Inputs) -> tuple[list[str], str]:
    from mgslam.loop.index import INDEX_NAME

    run = inputs.run_copy()
    (run / INDEX_NAME).write_bytes(b"\x00garbage")
    return ["query", str(run), "a chair"], INDEX_NAME


def check_bad_input(inputs: Inputs) -> list[Result]:
    return [case.check(inputs) for case in BAD_INPUT]


# ----------------------------------------------------------------------------- corrupt frame


def check_corrupt_frame_skipped(inputs: Inputs) -> Result:
    """A corrupt frame inside a good sequence: one warning line, the run goes on (exit 0)."""
    seq = inputs.tum(frames=8)
    bad = inputs.tum_frame(seq, 4)
    bad.write_bytes(b"corrupt")
    out = inputs.path("out")
    call = call_cli(["run", str(seq), "--out", str(out), "--quiet", "--no-loop", "--no-map"])
    warnings = [line for line in call.err_lines if "skipping frame 4" in line]
    ok = call.code == 0 and len(warnings) == 1 and bad.name in warnings[0]
    summary = json.loads((out / "summary.json").read_text()) if ok else {}
    skipped = [s["frame"] for s in summary.get("skipped_frames", [])]
    ok = ok and skipped == [4] and summary.get("frames") == 7
    outcome = warnings[0] if warnings else f"exit {call.code}: {call.crash or call.err_lines}"
    return Result("reader: corrupt frame mid-sequence", ok, outcome[:160], "7 of 8 frames tracked")


# ----------------------------------------------------------------------------- tracking


def tracking_config(**sections: dict[str, Any]) -> Any:
    from mgslam.config import load_config

    layer: dict[str, Any] = {"loop": {"enabled": False}, "mapping": {"enabled": False}}
    for key, value in sections.items():
        layer.setdefault(key, {}).update(value)
    return load_config("synthetic", overrides=[layer])


class Scenes:
    """Rendered frames of the built-in room (loop path), the sources of the tracking cases."""

    def __init__(self, size: tuple[int, int] = SMALL, frames: int = BASE_FRAMES):
        from mgslam.data.synthetic import build_scene, camera_path, synthetic_intrinsics

        self.intrinsics = synthetic_intrinsics(*size)
        self.scene = build_scene(0)
        self.path = camera_path("loop", 400, 15.0, 0)
        self.count = frames
        self._images: dict[int, np.ndarray] = {}

    def image(self, pose_index: int, pose: np.ndarray | None = None) -> np.ndarray:
        from mgslam.data.synthetic import render_view

        key = pose_index if pose is None else -1 - pose_index
        if key not in self._images:
            p = self.path.poses[pose_index] if pose is None else pose
            self._images[key] = render_view(self.scene, p, self.intrinsics)[0]
        return self._images[key]

    def sequence(self, plan: list[tuple[int, np.ndarray | None, str]]) -> FrameList:
        """Frames from (path index or rotation key, pose or None, 'ok'|'blank') items."""
        from mgslam.data.frame import Frame
        from mgslam.trajectory import Trajectory

        frames, stamps, poses = [], [], []
        for i, (source, pose, kind) in enumerate(plan):
            true = self.path.poses[source] if pose is None else pose
            image = self.image(source, pose)
            if kind == "blank":
                image = np.zeros_like(image)
            stamp = i / 15.0
            frames.append(Frame(i, stamp, image, self.intrinsics, true))
            stamps.append(stamp)
            poses.append(true)
        return FrameList(frames, Trajectory(np.asarray(stamps), np.asarray(poses)))

    def plan(self, case: str) -> list[tuple[int, np.ndarray | None, str]]:
        n = self.count
        if case == "baseline":
            return [(i, None, "ok") for i in range(n)]
        if case == "blank frame":
            return [(i, None, "blank" if i == 20 else "ok") for i in range(n)]
        if case == "blank run (10 frames)":
            return [(i, None, "blank" if 18 <= i < 28 else "ok") for i in range(n)]
        if case == "dropped frame":
            return [(i, None, "ok") for i in range(n) if i != 20]
        if case == "sudden jump":  # 40 frames (1.3 m, 36 deg of the loop) missing at once
            return [(i, None, "ok") for i in range(18)] + [(i, None, "ok") for i in range(58, 74)]
        if case == "teleport":  # to the far side of the room: nothing old is in view
            return [(i, None, "ok") for i in range(18)] + [(i, None, "ok") for i in range(200, 216)]
        if case == "pure rotation":  # 16 frames of motion, then turning on the spot
            base = self.path.poses[16]
            rotation = []
            for k in range(1, n - 16):
                a = math.radians(1.5 * k)
                turn = np.array(
                    [[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]]
                )
                pose = base.copy()
                pose[:3, :3] = base[:3, :3] @ turn
                rotation.append((k, pose, "ok"))
            return [(i, None, "ok") for i in range(17)] + rotation
        raise KeyError(case)


TRACKING_CASES = (
    "baseline",
    "pure rotation",
    "blank frame",
    "blank run (10 frames)",
    "dropped frame",
    "sudden jump",
    "teleport",
)


def track(reader: Any, out: Path, config: Any = None) -> tuple[Any, str | None]:
    """run_slam on ``reader``; (RunResult or None, the exception it raised)."""
    from mgslam.slam import run_slam

    try:
        result = run_slam(reader, config or tracking_config(), out, progress=False)
    except Exception as exc:  # noqa: BLE001 - a crash is the outcome being checked
        return None, f"{type(exc).__name__}: {exc}"
    return result, None


def judge_tracking(case: str, reader: FrameList, result: Any, crash: str | None) -> Result:
    """No crash, no NaN pose, every frame has a pose, blank frames marked lost; ATE as figure."""
    from mgslam.eval.metrics import ate

    if crash is not None:
        return Result(f"tracking: {case}", False, f"crash: {crash}"[:160])
    s = result.summary
    poses = result.trajectory.poses
    finite = bool(np.all(np.isfinite(poses)))
    written = (result.out_dir / "trajectory.tum").read_text()
    blank = [f.index for f in reader.frames if not f.image.any()]
    marked = set(s["lost_frames"])
    problems = []
    if not finite or "nan" in written.lower():
        problems.append("non-finite pose")
    if not s["initialized"]:
        problems.append("never initialized")
    if len(poses) != len(reader):
        problems.append(f"{len(poses)} poses for {len(reader)} frames")
    if not set(blank) <= marked:
        problems.append(f"blank frames {sorted(set(blank) - marked)} not marked lost")
    figure = ""
    if s["initialized"] and len(poses) >= 3 and finite:
        # the frames marked lost carry motion-model guesses: the error is of the tracked ones,
        # per segment (a segment starts where tracking resumed after a loss)
        tracked = np.array([f.index not in marked for f in reader.frames])
        first = np.argmax(tracked) if tracked.any() else 0
        starts = [first] + [
            k for k in range(first + 1, len(tracked)) if tracked[k] and not tracked[k - 1]
        ]
        bounds = list(zip(starts, [*starts[1:], len(tracked)], strict=True))
        errors = []
        for a, b in bounds:
            keep = np.nonzero(tracked[a:b])[0] + a
            if len(keep) >= 3:
                err = ate(reader.gt.subset(keep), result.trajectory.subset(keep), "sim3", 0.01)
                errors.append((err.rmse, reader.gt.subset(keep).path_length()))
        worst = max(errors, default=(0.0, 0.0))
        every = ate(reader.gt, result.trajectory, "sim3", 0.01).rmse
        figure = (
            f"ATE {worst[0] * 100:.1f} cm over {worst[1]:.2f} m (tracked frames, worst of "
            f"{len(errors)} segment(s)); all frames {every * 100:.1f} cm; lost {_spans(s)}"
        )
        # the five tracking cases of the tests, 11 renders of the room (+-1 grey level on 2 % of
        # the pixels, as another CPU's rounding): 1.1-9.8 %; shuffled poses score 26-30 %
        if worst[0] > 0.15 * max(worst[1], 0.3):
            problems.append(f"ATE {worst[0]:.3f} m above 15% of the segment")
    outcome = "; ".join(problems) if problems else "tracked, all poses finite"
    return Result(f"tracking: {case}", not problems, outcome, figure)


def _spans(summary: dict[str, Any]) -> str:
    spans = summary.get("lost_segments") or []
    return ",".join(f"{a}-{b}" if a != b else str(a) for a, b in spans) or "none"


def check_tracking(work: Path, scenes: Scenes | None = None) -> list[Result]:
    scenes = scenes or Scenes()
    results = []
    for case in TRACKING_CASES:
        reader = scenes.sequence(scenes.plan(case))
        result, crash = track(reader, work / f"track-{case.replace(' ', '-')}")
        results.append(judge_tracking(case, reader, result, crash))
    return results


def check_stationary_euroc(work: Path) -> Result:
    """The real EuRoC V1_01 snippet: the drone stands still (about 1.5 cm of motion)."""
    from mgslam.config import load_config
    from mgslam.data.detect import open_sequence

    if not EUROC_MICRO.is_dir():
        return Result("tracking: stationary start (EuRoC)", True, f"skipped: no {EUROC_MICRO}")
    reader = open_sequence(EUROC_MICRO, width=320, height=240)
    config = load_config(
        "euroc", overrides=[{"loop": {"enabled": False}, "mapping": {"enabled": False}}]
    )
    result, crash = track(reader, work / "track-euroc", config)
    if crash is not None:
        return Result("tracking: stationary start (EuRoC)", False, f"crash: {crash}"[:160])
    s = result.summary
    poses = result.trajectory.poses
    finite = bool(np.all(np.isfinite(poses)))
    accounted = s["frames_with_pose"] + len(set(s["lost_frames"])) >= s["frames"]
    spread = float(np.ptp(poses[:, :3, 3], axis=0).max()) if len(poses) else 0.0
    ok = finite and accounted and spread < 100.0
    what = "initialized" if s["initialized"] else "waited for parallax, posed by rotation"
    figure = f"{s['frames']} frames, {s['frames_with_pose']} posed, {len(s['lost_frames'])} lost"
    return Result("tracking: stationary start (EuRoC)", ok, f"{what}, finite={finite}", figure)


# ----------------------------------------------------------------------------- crash safety


class _Stop(BaseException):
    """Stands in for a hard kill: nothing in mgslam catches it."""


class Interrupting(FrameList):
    """Yields the frames; at ``at`` it sends SIGINT, or raises ``exc`` instead of a frame."""

    def __init__(self, base: FrameList, at: int, exc: BaseException | None = None):
        super().__init__(base.frames, base.gt, "interrupting")
        self.at, self.exc = at, exc

    def __iter__(self) -> Iterator:
        for frame in self.frames:
            if frame.index == self.at:
                if self.exc is not None:
                    raise self.exc
                os.kill(os.getpid(), signal.SIGINT)
            yield frame


def _leftovers(folder: Path) -> list[str]:
    """Temporary files in ``folder`` and staging folders or a lock beside it."""
    inside = [p.name for p in folder.iterdir() if p.name.endswith(".tmp")]
    beside = [p.name for p in folder.parent.glob(f".{folder.name}.*")]
    return sorted(inside + beside)


def check_interrupt(work: Path, base: FrameList, at: int = 20) -> Result:
    """Ctrl-C mid-run: the run stops and writes a complete, consistent folder. The signal comes
    when frame ``at`` is read, which is up to a few frames ahead of tracking (frames are read
    ahead on a thread), so the run stops at frame ``at`` or a little before."""
    from mgslam.trajectory import read_tum

    out = work / "interrupt"
    reader = Interrupting(base, at)
    try:
        track_raw(reader, out)
        return Result("crash safety: Ctrl-C mid-run", False, "no KeyboardInterrupt raised")
    except KeyboardInterrupt:
        pass
    summary = json.loads((out / "summary.json").read_text())
    traj = read_tum(out / "trajectory.tum")
    ok = (
        summary["interrupted"]
        and 0 < summary["frames"] <= at + 1
        and len(traj) == summary["frames"]
        and (out / "graph.npz").is_file()
        and not _leftovers(out)
        and bool(np.all(np.isfinite(traj.poses)))
    )
    figure = f"{len(traj)} poses of {len(base)} frames written, no temp files"
    return Result(
        "crash safety: Ctrl-C mid-run", ok, f"interrupted={summary['interrupted']}", figure
    )


def check_error_mid_run(work: Path, base: FrameList, at: int = 20) -> Result:
    """A reader error mid-run (e.g. an image of another size): outputs so far, then the error."""
    from mgslam.errors import MgslamError
    from mgslam.trajectory import read_tum

    out = work / "error-mid-run"
    reader = Interrupting(base, at, MgslamError("image is 40x30, expected 160x120", "x.png"))
    try:
        track_raw(reader, out)
        return Result("crash safety: error mid-run", False, "no error raised")
    except MgslamError:
        pass
    summary = json.loads((out / "summary.json").read_text())
    traj = read_tum(out / "trajectory.tum")
    ok = "40x30" in summary.get("error", "") and len(traj) == at and not _leftovers(out)
    return Result(
        "crash safety: error mid-run",
        ok,
        summary.get("error", "no error recorded"),
        f"{len(traj)} poses written before the error",
    )


def check_hard_kill(work: Path, base: FrameList, at: int = 23, every: int = 10) -> Result:
    """A kill mid-run (nothing runs after it): the periodic checkpoint holds the poses so far."""
    import mgslam.slam as slam
    from mgslam.trajectory import read_tum

    out = work / "hard-kill"
    reader = Interrupting(base, at, _Stop())
    saved = slam.CHECKPOINT_FRAMES
    slam.CHECKPOINT_FRAMES = every
    try:
        track_raw(reader, out)
        return Result("crash safety: hard kill", False, "no kill happened")
    except _Stop:
        pass
    finally:
        slam.CHECKPOINT_FRAMES = saved
    traj = read_tum(out / "trajectory.tum")
    summary = json.loads((out / "summary.json").read_text())
    expected = (at // every) * every  # or later, where a checkpoint came after CHECKPOINT_SECONDS
    ok = (
        summary.get("partial") is True
        and expected <= summary["frames"] <= at
        and len(traj) == summary["frames"]
        and not _leftovers(out)
        and bool(np.all(np.isfinite(traj.poses)))
    )
    return Result(
        "crash safety: hard kill",
        ok,
        f"checkpoint every {every} frames",
        f"a partial run of {len(traj)} poses (killed at frame {at})",
    )


def check_atomic_write(work: Path) -> Result:
    """A write that fails halfway leaves the previous file intact and no temporary file."""
    from mgslam.atomic import atomic_open

    target = work / "atomic" / "file.txt"
    with atomic_open(target) as handle:
        handle.write("old\n")
    try:
        with atomic_open(target) as handle:
            handle.write("half of the new")
            raise _Stop
    except _Stop:
        pass
    ok = target.read_text() == "old\n" and not _leftovers(target.parent)
    return Result(
        "crash safety: atomic write",
        ok,
        "old content kept" if ok else "damaged",
        "write, fsync, rename",
    )


def track_raw(reader: Any, out: Path, config: Any = None) -> Any:
    from mgslam.slam import run_slam

    return run_slam(reader, config or tracking_config(), out, progress=False)


# ----------------------------------------------------------------------------- reproducibility


def check_reproducible(work: Path, base: FrameList) -> Result:
    """Two runs with the same seed and one thread: bit-identical trajectory files."""
    config = tracking_config(run={"seed": 3, "threads": 1})
    texts = []
    for k in range(2):
        out = work / f"repeat-{k}"
        track_raw(base, out, config)
        texts.append((out / "trajectory.tum").read_bytes())
    same = texts[0] == texts[1]
    lines = sum(1 for line in texts[0].decode().splitlines() if not line.startswith("#"))
    return Result(
        "reproducible: same seed, 1 thread",
        same,
        "bit-identical" if same else "trajectories differ",
        f"{lines} poses compared byte for byte",
    )


# ----------------------------------------------------------------------------- long sequence


def check_long(seq: Path, work: Path, frames: int = 0) -> Result:
    """Track a long sequence with mapping off; peak memory and iSAM2 update time growth."""
    import mgslam.slam as slam
    from mgslam.config import load_config
    from mgslam.data.detect import open_sequence

    raw = open_sequence(seq).raw_intrinsics  # track at the images' own size
    reader = open_sequence(seq, width=raw.width, height=raw.height)
    config = load_config(
        "synthetic",
        overrides=[
            {
                "mapping": {"enabled": False},
                "loop": {"descriptor": "gradient"},
                "data": {"width": reader.width, "height": reader.height, "max_frames": frames},
            }
        ],
    )
    backends: list[Any] = []
    made = slam.make_backend

    def capture(*args: Any, **kwargs: Any) -> Any:
        backends.append(made(*args, **kwargs))
        return backends[-1]

    per_frame: list[int] = []

    class Probe:
        """The reader, noting how many backend updates had run when each frame was read."""

        def __getattr__(self, name: str) -> Any:
            return getattr(reader, name)

        def __len__(self) -> int:
            return len(reader)

        def __iter__(self) -> Iterator:
            for frame in reader:
                per_frame.append(len(backends[0].history) if backends else 0)
                yield frame
            per_frame.append(len(backends[0].history))  # the end of tracking, before finish()

    slam.make_backend = capture
    started = time.perf_counter()
    try:
        result = slam.run_slam(Probe(), config, work / "long", progress=True)  # type: ignore[arg-type]
    finally:
        slam.make_backend = made
    wall = time.perf_counter() - started
    history = backends[0].history
    ms = np.array(
        [
            sum(u.seconds for u in history[a:b]) * 1e3
            for a, b in zip(per_frame[:-1], per_frame[1:], strict=True)
        ]
    )
    n = len(ms)
    s = result.summary
    loops = [int(loop["frames"][0]) for loop in s.get("loops", [])]
    growth = update_growth(ms, loops)
    rows = {
        "frames": n,
        "wall_s": wall,
        "peak_memory_mb": s["peak_memory_mb"],
        "ms_per_frame": ms.tolist(),
        "loops": s.get("loops", []),
        **growth,
    }
    (work / "long" / "update_times.json").write_text(json.dumps(rows))
    ok = not growth["superlinear"] and bool(np.all(np.isfinite(result.trajectory.poses)))
    figure = (
        f"{n} frames, peak {s['peak_memory_mb']:.0f} MiB; backend per frame (median): first "
        f"{growth['window']} {growth['first_ms']:.1f} ms, last {growth['window']} "
        f"{growth['last_ms']:.1f} ms; "
        f"fit ms = a + b*frame: b = {growth['slope_ms_per_1000']:.2f} ms/1000 frames; "
        f"power-law exponent {growth['exponent']:.2f}; {len(s.get('loops', []))} loops"
    )
    return Result(
        f"long sequence ({n} frames, mapping off)",
        ok,
        "growth at most linear" if ok else "grows faster than linear",
        figure,
    )


def update_growth(ms: np.ndarray, loops: list[int] | None = None) -> dict[str, float]:
    """Growth of the per-frame backend time: medians of the first and last 500 frames, a linear
    fit, and the exponent p of a power law ms ~ frame^p fitted to the medians of 10 bins."""
    n = len(ms)
    window = min(500, max(n // 4, 1))
    frames = np.arange(n, dtype=np.float64)
    slope, intercept = np.polyfit(frames, ms, 1) if n >= 2 else (0.0, float(ms.mean()))
    start = max(n // 20, 1)  # leave out the initialization
    edges = np.linspace(start, n, 11).astype(int)
    centres = np.array([(a + b) / 2 for a, b in zip(edges[:-1], edges[1:], strict=True)])
    medians = np.array([np.median(ms[a:b]) for a, b in zip(edges[:-1], edges[1:], strict=True)])
    good = medians > 0
    exponent = float(np.polyfit(np.log(centres[good]), np.log(medians[good]), 1)[0])
    first_ms = float(np.median(ms[start : start + window]))
    last_ms = float(np.median(ms[-window:]))
    first_at, last_at = start + window / 2, n - window / 2
    return {
        "window": window,
        "first_ms": first_ms,
        "last_ms": last_ms,
        # faster than linear: time per frame index grows (an affine a + b*frame, a >= 0, never
        # does); 20% slack for timing noise
        "superlinear": bool(last_ms / last_at > 1.2 * first_ms / first_at),
        "slope_ms_per_1000": float(slope * 1000),
        "intercept_ms": float(intercept),
        "exponent": exponent,
        "bin_centres": centres.tolist(),
        "bin_medians_ms": medians.tolist(),
        "loop_frames": list(loops or []),
    }


# ----------------------------------------------------------------------------- runs and table


def synthetic_run(out: Path, frames: int = 16, size: tuple[int, int] = SMALL) -> Path:
    """A short real run folder (loop detection with the weight-free descriptor, mapping off);
    its frames also lie on disk, as the graph tools read keyframe images."""
    scenes = Scenes(size, frames)
    reader = scenes.sequence(scenes.plan("baseline"))
    images = out.parent / f"{out.name}-images"
    images.mkdir(parents=True, exist_ok=True)
    for frame in reader.frames:
        frame.path = str(images / f"{frame.index:04d}.png")
        cv2.imwrite(frame.path, frame.image[:, :, ::-1])
    config = tracking_config(loop={"enabled": True, "descriptor": "gradient"})
    with contextlib.redirect_stderr(io.StringIO()):
        track_raw(reader, out, config)
    return out
