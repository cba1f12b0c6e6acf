"""Pyramidal Lucas-Kanade primitives shared by the LK flow and the learned LK head.

``lk_align`` is one OpenCV pyramidal LK call from starting guesses; ``pair_selections`` and
``PairRunner`` split the edges of a flow call into (host, target) frame pairs and run a function
per pair on OpenCV's threads (OpenCV releases the GIL).
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

import cv2
import numpy as np

T = TypeVar("T")
LK_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.01)


def lk_align(
    src: np.ndarray,
    dst: np.ndarray,
    points: np.ndarray,
    guess: np.ndarray,
    window: tuple[int, int],
    levels: int,
    criteria: tuple = LK_CRITERIA,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Targets (n, 2), status (n,) and LK's error (n,) of ``points`` of ``src`` in ``dst``."""
    p0 = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 1, 2)
    p1 = np.ascontiguousarray(guess, dtype=np.float32).reshape(-1, 1, 2).copy()
    out, status, err = cv2.calcOpticalFlowPyrLK(
        src,
        dst,
        p0,
        p1,
        winSize=window,
        maxLevel=levels,
        criteria=criteria,
        flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
    )
    with np.errstate(invalid="ignore"):  # lost points may carry garbage errors
        return (
            out.reshape(-1, 2).astype(np.float64),
            status.reshape(-1) > 0,
            err.reshape(-1).astype(np.float64),
        )


def pair_selections(hosts: np.ndarray, targets: np.ndarray) -> list[np.ndarray]:
    """The edge indices of each (host, target) pair: pairs in sorted order, edges in input order."""
    order = np.lexsort((targets, hosts))
    breaks = np.flatnonzero(np.diff(hosts[order]) | np.diff(targets[order])) + 1
    return np.split(order, breaks) if len(order) else []


class PairRunner:
    """Maps a function over frame pairs on as many threads as OpenCV is allowed; serially where
    that is one thread or there is one pair."""

    def __init__(self, name: str):
        self.name = name
        self._pool: ThreadPoolExecutor | None = None

    def map(self, fn: Callable[[np.ndarray], T], selections: list[np.ndarray]) -> list[T]:
        if cv2.getNumThreads() > 1 and len(selections) > 1:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(cv2.getNumThreads(), thread_name_prefix=self.name)
            return list(self._pool.map(fn, selections))
        return [fn(sel) for sel in selections]
