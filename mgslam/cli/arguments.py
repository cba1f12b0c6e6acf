"""What the subcommands share: argument types, the help format and the output conventions.

Every command that writes a file takes ``--quiet`` (no progress bar, no "wrote" lines) and
``--overwrite`` (replace an existing output instead of refusing it); ``--json FILE`` writes the
command's figures as JSON to FILE, or to standard output where FILE is ``-``; a command's main
output is named by ``--out``; its input run folder is the first positional argument.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from mgslam.errors import MgslamError

STDOUT = "-"


def positive_int(text: str) -> int:
    """A whole number of at least 1 (frame counts, strides)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1: {text!r}")
    return value


def positive_float(text: str) -> float:
    """A number above 0 (durations, thresholds)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be positive: {text!r}")
    return value


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Help that ends each option with its default, unless it has none or names it already."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        default = action.default
        if "default" in text or default in (None, False, [], argparse.SUPPRESS):
            return text
        if action.option_strings or action.nargs in (argparse.OPTIONAL, argparse.ZERO_OR_MORE):
            return f"{text} (default: %(default)s)"
        return text


def add_command(subparsers: Any, name: str, **kwargs: Any) -> argparse.ArgumentParser:
    """A subcommand (or an action of one) whose help shows the defaults."""
    return subparsers.add_parser(name, formatter_class=HelpFormatter, **kwargs)


def add_run_folder(p: argparse.ArgumentParser, dest: str = "run", snapshot: bool = False) -> None:
    """The positional run folder a command reads (``snapshot``: its graph.npz will do too)."""
    what = "run folder written by `mgslam run`" + (" (or its graph.npz)" if snapshot else "")
    p.add_argument(dest, metavar="RUN", help=what)


def add_output_flags(
    p: argparse.ArgumentParser,
    quiet: str = "no progress bar, no 'wrote' lines",
    overwrite: str = "replace outputs that exist instead of refusing them",
) -> None:
    """``--quiet`` and ``--overwrite``, for every command that writes."""
    p.add_argument("--quiet", action="store_true", help=quiet)
    p.add_argument("--overwrite", action="store_true", help=overwrite)


def add_overrides(p: argparse.ArgumentParser, example: str) -> None:
    """``--set KEY=VALUE`` (repeatable) into ``overrides``."""
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        dest="overrides",
        help=f"override one config key, e.g. --set {example}",
    )


def add_json(p: argparse.ArgumentParser, what: str = "the figures") -> None:
    """``--json FILE``: ``what`` as JSON in FILE (``-``: standard output)."""
    p.add_argument("--json", metavar="FILE", help=f"write {what} as JSON to FILE ('-': stdout)")


def new_output(path: str | Path, overwrite: bool) -> Path:
    """``path`` as a Path, refused where a file or a non-empty folder is there already."""
    path = Path(path)
    taken = path.is_file() or (path.is_dir() and any(path.iterdir()))
    if taken and not overwrite:
        raise MgslamError("output exists (use --overwrite to replace it)", path)
    return path


def claim_outputs(args: argparse.Namespace, *paths: str | Path | None) -> None:
    """Refuse, before any work, outputs that exist without ``--overwrite`` (None and ``-``,
    standard output, are skipped)."""
    for path in paths:
        if path is not None and str(path) != STDOUT:
            new_output(path, args.overwrite)


def write_figures(args: argparse.Namespace, figures: Any) -> None:
    """``figures`` as JSON where ``--json`` says: a file (with a "wrote" line) or stdout."""
    if args.json is None:
        return
    if str(args.json) == STDOUT:
        json.dump(figures, sys.stdout, indent=2)
        sys.stdout.write("\n")
        return
    from mgslam.atomic import write_json

    path = new_output(args.json, args.overwrite)
    try:
        write_json(path, figures)
    except OSError as exc:
        raise MgslamError(f"cannot write: {exc.strerror or exc}", path) from None
    wrote(args, str(path))


def wrote(args: argparse.Namespace, what: str) -> None:
    """A "wrote ..." line on stdout, unless ``--quiet``."""
    if not getattr(args, "quiet", False):  # beside JSON on stdout it goes to stderr
        print(f"wrote {what}", file=sys.stderr if getattr(args, "json", None) == STDOUT else None)
