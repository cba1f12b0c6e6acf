"""The learned patch network (DPVO's architecture, pure torch) and its ``PatchFlow`` adapter."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from mgslam.errors import MgslamError

# the checkpoint ``--flow learned`` uses when the config names none (shipped only if it beats LK)
DEFAULT_WEIGHTS = Path(__file__).resolve().parents[1] / "weights" / "patchnet.pt"

__all__ = ["DEFAULT_WEIGHTS", "make_learned_flow", "runs_on_torch"]


def runs_on_torch(kind: str, config: Mapping) -> bool:
    """Whether the flow ``kind`` with this flow config runs the torch patch network ('learned'
    with the shipped LK head or an ``.npz`` head is numpy and OpenCV only)."""
    if kind == "lk":
        return False
    weights = str(config.get("weights") or "")
    head = str(config.get("head") or "")
    head_weights = not weights or weights.endswith(".npz")
    return not (kind == "learned" and head != "patchnet" and head_weights)


def make_learned_flow(kind: str, config: Mapping, device: Any = "cpu"):
    """The flow ``kind`` 'learned' or 'dpvo'.

    'learned' is the LK head (``head.LKHeadFlow``) with the shipped weights named by the config's
    ``head``, or with ``weights`` where that is an ``.npz`` file; with any other ``weights`` file
    (or ``head: patchnet``) it is the patch network of that checkpoint. 'dpvo' needs DPVO's
    released checkpoint as ``weights``.
    """
    weights = str(config.get("weights") or "")
    if not runs_on_torch(kind, config):
        from mgslam.frontend.patchnet.head import make_head_flow

        return make_head_flow(config, weights)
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
    return LearnedFlow(net, iterations=int(meta.get("iterations", 1)), device=device)
