"""The learned patch network (DPVO's architecture, pure torch) and its ``PatchFlow`` adapter."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from mgslam.errors import MgslamError

# the checkpoint ``--flow learned`` uses when the config names none (shipped only if it beats LK)
DEFAULT_WEIGHTS = Path(__file__).resolve().parents[1] / "weights" / "patchnet.pt"

__all__ = ["DEFAULT_WEIGHTS", "make_learned_flow"]


def make_learned_flow(kind: str, config: Mapping):
    """The ``LearnedFlow`` for flow ``kind`` 'learned' or 'dpvo' from the config's ``weights``."""
    weights = str(config.get("weights") or "")
    if not weights:
        if kind == "dpvo":
            raise MgslamError(
                "flow 'dpvo' needs DPVO's released checkpoint: pass --weights dpvo.pth"
            )
        if not DEFAULT_WEIGHTS.is_file():
            raise MgslamError(
                "flow 'learned' has no shipped checkpoint: train one with "
                "tools/train_patchnet.py, or pass --weights FILE"
            )
        weights = str(DEFAULT_WEIGHTS)
    from mgslam.frontend.patchnet.checkpoint import load_checkpoint
    from mgslam.frontend.patchnet.learned_flow import LearnedFlow
    from mgslam.frontend.patchnet.network import PatchNetConfig

    net, meta = load_checkpoint(weights)
    if kind == "dpvo" and net.cfg != PatchNetConfig():
        raise MgslamError(
            "checkpoint is a smaller patch network, not DPVO's (use --flow learned)", weights
        )
    return LearnedFlow(net, iterations=int(meta.get("iterations", 1)))
