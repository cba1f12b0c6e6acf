"""What the commands read from a run folder besides its files: the input's ground truth."""

from __future__ import annotations

import json
from pathlib import Path

from mgslam.errors import MgslamError
from mgslam.trajectory import Trajectory


def run_ground_truth(run: str | Path) -> Trajectory:
    """The ground truth of the sequence a run folder's summary.json names (``run`` may also be
    the folder's graph.npz); MgslamError, asking for ``--gt FILE``, where there is none."""
    from mgslam.data.detect import reopen_input

    run = Path(run)
    folder = run.parent if run.suffix == ".npz" else run
    summary = folder / "summary.json"
    try:
        source = json.loads(summary.read_text())["input"]
        reader = reopen_input(source, with_gt=True)
    except (OSError, ValueError, KeyError, TypeError):
        raise MgslamError(
            "no readable summary.json to find the ground truth; pass --gt FILE", summary
        ) from None
    except MgslamError as exc:
        raise MgslamError(f"{exc}; pass --gt FILE") from None
    gt = reader.ground_truth()
    if gt is None:
        raise MgslamError(f"{source['path']} has no ground truth; pass --gt FILE", summary)
    return gt
