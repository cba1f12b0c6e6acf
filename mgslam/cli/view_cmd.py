"""``mgslam view``: a run's trajectory, keyframes, patch points and loop edges in rerun."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from mgslam.cli.arguments import add_command, add_output_flags, add_run_folder, new_output, wrote


def register(subparsers: Any) -> None:
    """Add the ``view`` subcommand."""
    p = add_command(
        subparsers,
        "view",
        help="interactive 3D view of a run in rerun (optional: pip install 'mgslam[view]')",
        description="Log a run's keyframes (camera frusta and images), trajectory, patch points "
        "and loop edges to rerun: spawn the viewer, or save a .rrd recording.",
    )
    add_run_folder(p, snapshot=True)
    p.add_argument(
        "--out",
        "--save",
        dest="out",
        metavar="FILE",
        help="write a .rrd recording instead of viewing",
    )
    p.add_argument("--no-images", action="store_true", help="leave the keyframe images out")
    add_output_flags(p, quiet="no 'wrote' line", overwrite="replace an existing recording")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    import os
    import tempfile

    from mgslam.errors import MgslamError
    from mgslam.inspect.graph import GraphSnapshot
    from mgslam.inspect.view import import_rerun, log_snapshot

    rr = import_rerun()
    snap = GraphSnapshot.load(Path(args.run))
    rec = rr.RecordingStream("mgslam")
    if not args.out:
        rec.spawn()
        log_snapshot(snap, rec, images=not args.no_images)
        rec.flush()
        return 0
    save = new_output(args.out, args.overwrite)
    if not save.parent.is_dir():
        raise MgslamError("the folder of the recording does not exist", save)
    fd, tmp = tempfile.mkstemp(dir=save.parent, prefix=f".{save.name}.", suffix=".rrd")
    os.close(fd)
    try:
        rec.save(tmp)
        log_snapshot(snap, rec, images=not args.no_images)
        rec.flush()
        rec.disconnect()
        os.chmod(tmp, 0o644)
        os.replace(tmp, save)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    wrote(args, str(save))
    return 0
