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
from typing import NoReturn

from mgslam import __version__
from mgslam.errors import MgslamError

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
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        status = args.func(args)
    except MgslamError as exc:
        print(f"mgslam {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a file the library did not name: still one line, the file in it
        print(f"mgslam {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"mgslam {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(status or 0)


if __name__ == "__main__":
    sys.exit(main())
