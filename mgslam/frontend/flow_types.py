"""The patch-flow interface shared by the Lucas-Kanade flow and the learned patch network.

It sits below both (``mgslam.frontend.flow`` and ``mgslam.frontend.patchnet``), so neither has
to import the other for its result type.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass
class FlowResult:
    """Per edge: ``targets`` (E, 2) pixels and ``confidence`` (E,) in [0, 1].

    ``weights`` (E, 2), where a flow has them, are per image axis factor weights (relative
    inverse variances); None: the factors weigh both axes by ``confidence``.
    """

    targets: np.ndarray
    confidence: np.ndarray
    weights: np.ndarray | None = None


class PatchFlow(Protocol):
    """Predicts flow targets and confidences for edges (host frame, target frame, patch centre)."""

    def predict(
        self,
        images: Mapping[int, np.ndarray],
        hosts: np.ndarray,
        targets: np.ndarray,
        centres: np.ndarray,
        reprojections: np.ndarray,
    ) -> FlowResult: ...
