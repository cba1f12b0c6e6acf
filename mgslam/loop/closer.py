"""The loop closer: a keyframe listener of the tracker with an embedding/verification worker.

On the tracking thread the listener only queues the keyframe (image, patch centres) and applies
the loops verified for older keyframes: loop batches in both directions for every verified
candidate of a keyframe (at most ``max_loops``), the global optimization, then the back-end
graph measured anew at the corrected poses (the loop batches and the frozen batches the
correction moved, at most ``remeasure_edges`` edges) and optimized again. The worker embeds
queued keyframes in fixed batches of ``batch_size``, searches candidates among the older
keyframes and verifies them (flow magnitude, pycolmap two-view geometry).

The schedule does not depend on thread timing, so runs repeat exactly: the loops of the keyframe
at position ``p`` are applied when the keyframe at ``p + batch_size`` arrives (the tracking thread
waits for the worker if it is behind), the rest at ``finish``.
"""

from __future__ import annotations

import math
import queue
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from mgslam.camera import Intrinsics
from mgslam.frontend.flow import to_grey
from mgslam.geometry import rotation_angle
from mgslam.loop.detection import LoopVerifier, Verification, find_candidates
from mgslam.loop.embedding import ImageEmbedder, make_embedder
from mgslam.loop.index import KeyframeIndex, thumbnail

if TYPE_CHECKING:
    from mgslam.frontend.tracker import Keyframe, Tracker


@dataclass
class _Entry:
    """A keyframe as the worker keeps it."""

    frame: int
    timestamp: float
    path: str
    image: np.ndarray | None  # RGB until embedded
    grey: np.ndarray
    thumb: np.ndarray
    patch_ids: np.ndarray
    centres: np.ndarray
    embedding: np.ndarray | None = None


@dataclass
class LoopProposal:
    """A verified loop, waiting for the tracking thread to add it to the graph."""

    new: _Entry
    old: _Entry
    similarity: float
    forward: Verification
    reverse_targets: np.ndarray
    reverse_confidences: np.ndarray


JOIN_ITERATIONS = 3  # more relinearize-and-solve rounds when a loop joins two maps


def _stderr(message: str) -> None:
    print(message, file=sys.stderr)


def rotation_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle (degrees) of the rotation between the rotation parts of poses ``a`` and ``b``."""
    return math.degrees(float(rotation_angle(a[:3, :3].T @ b[:3, :3])))


class LoopCloser:
    """Detects loops among the tracker's keyframes and closes them in its factor graph."""

    def __init__(
        self,
        config: Mapping[str, Any],
        intrinsics: Intrinsics,
        embedder: ImageEmbedder | None = None,
        warn: Callable[[str], None] = _stderr,
    ):
        # the descriptor model (open_clip and torch: seconds) is built on the worker thread, so
        # that tracking starts at once; every use of it comes after the worker began
        self._config, self._warn = config, warn
        self.embedder: ImageEmbedder | None = embedder
        self.tau_sim = float(config["tau_sim"])
        self.r_recent = int(config["r_recent"])
        self.max_candidates = int(config["max_candidates"])
        self.cooldown = int(config["cooldown"])
        self.max_loops = int(config["max_loops"])
        self.remeasure_edges = int(config["remeasure_edges"])
        self.remeasure_threshold = float(config["remeasure_threshold"])
        self.batch_size = max(int(config["batch_size"]), 1)
        self.iterations = int(config["iterations"])
        self.verifier = LoopVerifier(
            intrinsics, config["tau_flow"], config["min_inliers"], config["max_error"]
        )
        self.loops: list[dict[str, Any]] = []
        self.counts: Counter[str] = Counter()
        self._entries: list[_Entry] = []
        self._greys: dict[int, np.ndarray] = {}  # every keyframe's grey image, by frame
        self._matrix = np.zeros((0, 0), dtype=np.float32)
        self._last_loop: int | None = None  # entry position of the last verified new keyframe
        self._queue: queue.Queue[_Entry | None] = queue.Queue()
        self._queued = 0  # keyframes handed to the worker
        self._done = 0  # keyframes the worker has searched (guarded by _progress)
        self._progress = threading.Condition()
        self._proposals: list[tuple[int, LoopProposal]] = []  # (position, proposal), in order
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._work, name="loop-closer", daemon=True)
        self._thread.start()

    # tracking thread ------------------------------------------------------------------------
    def on_keyframe(self, tracker: Tracker, keyframe: Keyframe) -> None:
        """Keyframe listener: queue the keyframe, close the loops verified meanwhile."""
        self._check_worker()
        ids = np.asarray(keyframe.patches, dtype=np.int64)
        grey = self._greys[keyframe.frame] = to_grey(keyframe.image)
        self._queue.put(
            _Entry(
                keyframe.frame,
                float(keyframe.timestamp),
                keyframe.path or "",
                keyframe.image,
                grey,
                thumbnail(keyframe.image),
                ids,
                tracker.graph.centre[ids].copy(),
            )
        )
        self._queued += 1
        self._apply_ready(tracker, self._queued - self.batch_size)

    def finish(self, tracker: Tracker | None) -> None:
        """Wait for the worker to handle every queued keyframe and close the remaining loops."""
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join()
        self._check_worker()
        if tracker is not None:
            self._apply_ready(tracker, self._queued)

    def close(self) -> None:
        """Stop the worker without closing further loops (after an error elsewhere)."""
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join()

    def index(self, tracker: Tracker | None) -> KeyframeIndex:
        """The keyframe index with the current pose estimates (call after ``finish``)."""
        entries = [e for e in self._entries if e.embedding is not None]
        poses = (
            tracker.backend.poses([e.frame for e in entries])
            if tracker is not None and entries
            else np.zeros((0, 4, 4))
        )
        dim = self._matrix.shape[1] if len(self._matrix) else 0
        return KeyframeIndex(
            descriptor=self.descriptor,
            frames=np.array([e.frame for e in entries], dtype=np.int64),
            timestamps=np.array([e.timestamp for e in entries], dtype=np.float64),
            poses=poses,
            paths=[e.path for e in entries],
            embeddings=self._matrix[: len(entries)] if entries else np.zeros((0, dim), np.float32),
            thumbnails=np.stack([e.thumb for e in entries])
            if entries
            else KeyframeIndex(descriptor="").thumbnails,
        )

    @property
    def descriptor(self) -> str:
        """The descriptor's name ("" until the worker has built it)."""
        return self.embedder.descriptor if self.embedder is not None else ""

    def write_index(self, path: str | Path, tracker: Tracker | None) -> None:
        self.index(tracker).write(path)

    def stats(self) -> dict[str, Any]:
        """What detection did: descriptor, keyframes, candidates and rejections by reason."""
        return {
            "descriptor": self.descriptor,
            "tau_sim": self.tau_sim,
            "keyframes": len(self._entries),
            **{k: int(v) for k, v in sorted(self.counts.items())},
            "loops": len(self.loops),
        }

    def _check_worker(self) -> None:
        if self._error is not None:
            error, self._error = self._error, None
            raise error

    def _apply_ready(self, tracker: Tracker, searched: int) -> None:
        """Apply the loops of the first ``searched`` keyframes, waiting for the worker to have
        searched them (their batches are complete by then: see the module docstring)."""
        if searched <= 0:
            return
        with self._progress:
            while self._done < searched and self._error is None and self._thread.is_alive():
                self._progress.wait(timeout=0.5)
            ready = [(pos, p) for pos, p in self._proposals if pos < searched]
            self._proposals = [(pos, p) for pos, p in self._proposals if pos >= searched]
        self._check_worker()
        for position in dict.fromkeys(pos for pos, _ in ready):
            self._apply(tracker, [p for pos, p in ready if pos == position])

    def _apply(self, tracker: Tracker, proposals: list[LoopProposal]) -> None:
        """Add the loop batches of one keyframe's verified loops, optimize globally, measure the
        back-end graph anew at the corrected poses and optimize again; record each loop."""
        start = time.perf_counter()
        frame = proposals[0].new.frame
        before = tracker.backend.pose(frame)
        added = [(p, *self._add(tracker, p)) for p in proposals]
        added = [(p, names, joined) for p, names, joined in added if names]
        if not added:
            return
        joined = any(j for _, _, j in added)
        tracker.optimize_global(self.iterations + (JOIN_ITERATIONS if joined else 0))
        remeasured: dict[str, float] = {}
        if self.remeasure_edges > 0:
            names = [name for _, batch_names, _ in added for name in batch_names]
            done = tracker.remeasure_graph(
                self._greys, names, self.remeasure_edges, self.remeasure_threshold
            )
            if done.batches:
                tracker.optimize_global(self.iterations)
            remeasured = {
                "batches": done.batches,
                "edges": done.edges,
                "seconds": done.seconds,
                "select_seconds": done.select_seconds,
            }
        seconds = time.perf_counter() - start
        after = tracker.backend.pose(frame)
        for p, names, _ in added:
            self.loops.append(
                {
                    "frames": [int(p.new.frame), int(p.old.frame)],
                    "timestamps": [p.new.timestamp, p.old.timestamp],
                    "similarity": round(p.similarity, 4),
                    "inliers": int(p.forward.inliers),
                    "flow_px": round(p.forward.flow_px, 2),
                    "edges": int(
                        np.count_nonzero(p.forward.confidences > 0)
                        + np.count_nonzero(p.reverse_confidences > 0)
                    ),
                    "batches": names,
                    "correction_m": float(np.linalg.norm(after[:3, 3] - before[:3, 3])),
                    "correction_deg": rotation_angle_deg(before, after),
                    "correction_s": seconds,  # of all loops of the keyframe together
                    "remeasured": remeasured,
                }
            )

    def _add(self, tracker: Tracker, p: LoopProposal) -> tuple[list[str], bool]:
        """Both directions' loop batches of a verified loop, and whether it joined two maps; none
        where a loop between two maps keeps only one direction (it cannot place one map onto
        the other)."""
        new, old = p.new, p.old
        joining = tracker.map_of(new.frame) != tracker.map_of(old.frame)
        batches = []
        for host, target, ids, targets, conf in (
            (new, old, new.patch_ids, p.forward.targets, p.forward.confidences),
            (old, new, old.patch_ids, p.reverse_targets, p.reverse_confidences),
        ):
            try:
                batches.append(tracker.add_loop_edges(host.frame, target.frame, ids, targets, conf))
            except ValueError:  # too few confident edges in this direction
                self.counts["directions_dropped"] += 1
        if joining and len(batches) < 2:
            for name in batches:
                tracker.remove_loop_edges(name)
            self.counts["rejected_segments"] += 1
            return [], False
        if joining:
            tracker.join_maps(new.frame, old.frame)
            self.counts["joins"] += 1
        return batches, joining

    # worker thread --------------------------------------------------------------------------
    def _work(self) -> None:
        try:
            if self.embedder is None:
                self.embedder = make_embedder(self._config, self._warn)
            if not self.embedder.supports_text:
                self.tau_sim = float(self._config["tau_sim_fallback"])
            stop = False
            while not stop:
                batch: list[_Entry] = []
                while len(batch) < self.batch_size:  # a full batch, or what is left at the end
                    item = self._queue.get()
                    if item is None:
                        stop = True
                        break
                    batch.append(item)
                if not batch:
                    break
                vectors = self.embedder.embed_images([e.image for e in batch])
                for entry, vector in zip(batch, vectors, strict=True):
                    entry.image = None
                    entry.embedding = vector
                    proposals = self._detect(entry)
                    self._append(entry)
                    with self._progress:
                        position = len(self._entries) - 1
                        self._proposals.extend((position, p) for p in proposals)
                        self._done = len(self._entries)
                        self._progress.notify_all()
        except BaseException as exc:  # noqa: BLE001 - handed to the tracking thread
            with self._progress:
                self._error = exc
                self._progress.notify_all()

    def _append(self, entry: _Entry) -> None:
        self._entries.append(entry)
        row = entry.embedding[None].astype(np.float32)
        self._matrix = row if len(self._matrix) == 0 else np.concatenate([self._matrix, row])

    def _detect(self, entry: _Entry) -> list[LoopProposal]:
        """Search and verify candidates of ``entry`` among the entries before it: every one
        that passes, best first, at most ``max_loops``."""
        position = len(self._entries)
        if self._last_loop is not None and position - self._last_loop <= self.cooldown:
            return []
        candidates = find_candidates(
            self._matrix, entry.embedding, self.r_recent, self.tau_sim, self.max_candidates
        )
        proposals = []
        for row, similarity in candidates:
            if len(proposals) >= self.max_loops:
                break
            self.counts["candidates"] += 1
            old = self._entries[row]
            result = self.verifier.verify(entry.grey, old.grey, entry.centres)
            if not result.accepted:
                self.counts[f"rejected_{result.stage}"] += 1
                continue
            assert result.essential is not None
            targets, conf = self.verifier.reverse(
                old.grey, entry.grey, old.centres, result.essential
            )
            self.counts["verified"] += 1
            self._last_loop = position
            proposals.append(LoopProposal(entry, old, similarity, result, targets, conf))
        return proposals
