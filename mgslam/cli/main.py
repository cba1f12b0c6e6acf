"""The ``mgslam`` command: a thin layer over the library, one module per subcommand."""

from __future__ import annotations

import os

# OpenBLAS (numpy's copy and OpenCV's, behind cv2.gemm) spins its idle threads on sched_yield
# after every small product: on two cores that cost the learned flow a fifth of its speed and
# gained nothing. One thread each, set before either library loads, unless the caller chose.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
# (importing mgslam below also holds the libraries to AVX2 kernels: mgslam/simd.py)

import argparse
import importlib
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import NoReturn

from mgslam import __version__, interrupts
from mgslam.errors import MgslamError
from mgslam.runfolder import warn_partial

SUBCOMMANDS = (
    "run",
    "synth",
    "eval",
    "query",
    "graph",
    "export",
    "view",
    "render",
    "eval-map",
    "map",
)


class _Parser(argparse.ArgumentParser):
    """Usage errors as one line (exit status 2), like every other bad input."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="mgslam",
        description="Monocular Gaussian SLAM: track a camera from RGB video, close loops "
        "with CLIP, "
        "map with 3D Gaussians.",
    )
    parser.add_argument("--version", action="version", version=f"mgslam {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in SUBCOMMANDS:
        module = name.replace("-", "_")  # eval-map -> eval_map_cmd
        importlib.import_module(f"mgslam.cli.{module}_cmd").register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """The command: Ctrl-C and SIGTERM are handled from the start (``mgslam.interrupts``)."""
    with interrupts.handling() as stop:
        words = [w for w in (sys.argv[1:] if argv is None else argv) if not w.startswith("-")]
        command = f"mgslam {words[0]}" if words and words[0] in SUBCOMMANDS else "mgslam"
        try:
            if stop.requested:  # while the libraries loaded (mgslam.interrupts.defer_early)
                raise KeyboardInterrupt
            parser = build_parser()
            args = parser.parse_args(argv)
            command = f"mgslam {args.command}"
            _note_partial_runs(args)
            status = args.func(args)
        except KeyboardInterrupt:
            return _interrupted(command, stop, argv is None)
        except (MgslamError, OSError) as exc:  # OSError: a file the library did not name
            if stop.requested:
                return _interrupted(command, stop, argv is None)
            print(f"{command}: error: {exc}", file=sys.stderr)
            return 2
        except Exception:
            # an interrupt inside an import or a C extension can surface as another error
            # (open3d: ImportError "initialization failed")
            if stop.requested:
                return _interrupted(command, stop, argv is None)
            raise
    return int(status or 0)


def _interrupted(command: str, stop: interrupts.Interrupts, program: bool) -> int:
    """One line; exit status 128 + the signal (130 for Ctrl-C). As the program (not called
    in-process), it ends at once: a C++ library whose start-up the interrupt cut short can
    abort the interpreter's shutdown ("terminate called without an active exception"); every
    output is written and synced by then."""
    print(f"{command}: interrupted", file=sys.stderr)
    if program:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(stop.exit_status)
    return stop.exit_status


RUN_ARGUMENTS = ("run", "run_dir", "est")  # the arguments that name a run folder or its file


def _note_partial_runs(args: argparse.Namespace) -> None:
    """A note on stderr for each run folder (or file in one) the command reads that holds a
    partial run (``mgslam.runfolder``); ``mgslam run`` writes runs and is left out."""
    if args.command == "run":
        return
    for name in RUN_ARGUMENTS:
        values = getattr(args, name, None)
        for value in values if isinstance(values, list) else [values]:
            if isinstance(value, str | os.PathLike):
                path = Path(value)
                warn_partial(path if path.is_dir() else path.parent)


if __name__ == "__main__":
    sys.exit(main())
