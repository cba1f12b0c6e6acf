"""Named factor batches for ISAM2: sets of factors that are added, replaced or frozen as a unit.

The registry only schedules changes; ``pending()`` gives what the next ``ISAM2.update`` must add
and remove, and ``commit()`` records the slots ISAM2 assigned (``getNewFactorsIndices()``). The
registry must not change between ``pending()`` and ``commit()``; ``update()`` does all three.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import gtsam


class BatchKind(StrEnum):
    """Role of a batch in the graph (a ``str`` enum)."""

    WINDOW = "window"  # active window: replaced whenever its edges are re-predicted
    FROZEN = "frozen"  # left the window: kept with its last measurements, never replaced
    LOOP = "loop"  # verified loop closure edges
    PRIOR = "prior"  # gauge and other priors


@dataclass
class FactorBatch:
    """A named set of factors; ``indices`` are their ISAM2 slots once committed."""

    name: str
    kind: BatchKind
    factors: list[gtsam.NonlinearFactor]
    indices: list[int] = field(default_factory=list)
    meta: dict[str, Any] = field(default_factory=dict)


class BatchRegistry:
    """Book-keeping of factor batches and their ISAM2 slots."""

    def __init__(self) -> None:
        self._batches: dict[str, FactorBatch] = {}
        # batches whose factors await addition, in scheduling order (keyed by identity)
        self._scheduled: dict[int, FactorBatch] = {}
        self._remove: list[int] = []  # committed slots awaiting removal

    # -- changes -------------------------------------------------------------------------------

    def add(
        self,
        name: str,
        kind: BatchKind,
        factors: Iterable[gtsam.NonlinearFactor],
        meta: dict[str, Any] | None = None,
    ) -> FactorBatch:
        """Schedule a new batch ``name`` (which must not exist yet)."""
        if name in self._batches:
            raise ValueError(f"factor batch {name!r} exists already")
        batch = FactorBatch(name, BatchKind(kind), list(factors), [], dict(meta or {}))
        self._batches[name] = batch
        self._scheduled[id(batch)] = batch
        return batch

    def replace(
        self,
        name: str,
        factors: Iterable[gtsam.NonlinearFactor],
        meta: dict[str, Any] | None = None,
    ) -> FactorBatch:
        """Schedule the swap of batch ``name``'s factors for ``factors`` (meta kept if None)."""
        batch = self._get(name)
        if batch.kind is BatchKind.FROZEN:
            raise ValueError(f"factor batch {name!r} is frozen and cannot be replaced")
        self._unschedule(batch)
        batch.factors = list(factors)
        if meta is not None:
            batch.meta = dict(meta)
        self._scheduled[id(batch)] = batch
        return batch

    def relinearize(self, name: str, factors: Iterable[gtsam.NonlinearFactor]) -> FactorBatch:
        """Schedule the swap of batch ``name``'s factors for the same measurements linearized
        anew; unlike ``replace`` this is allowed for frozen batches too."""
        batch = self._get(name)
        self._unschedule(batch)
        batch.factors = list(factors)
        self._scheduled[id(batch)] = batch
        return batch

    def freeze(self, name: str) -> FactorBatch:
        """Mark batch ``name`` frozen: it stays in the graph but can no longer be replaced."""
        batch = self._get(name)
        batch.kind = BatchKind.FROZEN
        return batch

    def remove(self, name: str) -> FactorBatch:
        """Schedule the removal of batch ``name`` from the graph and forget it."""
        batch = self._get(name)
        self._unschedule(batch)
        del self._batches[name]
        return batch

    # -- ISAM2 interface -----------------------------------------------------------------------

    def pending(self) -> tuple[gtsam.NonlinearFactorGraph, list[int]]:
        """``(new_factors, remove_indices)`` for the next ``isam.update``."""
        graph = gtsam.NonlinearFactorGraph()
        for batch in self._scheduled.values():
            for factor in batch.factors:
                graph.add(factor)
        return graph, sorted(self._remove)

    def commit(self, new_factor_indices: Iterable[int]) -> None:
        """Record the slots of the factors from ``pending()``, in the order they were given."""
        slots = [int(i) for i in new_factor_indices]
        expected = sum(len(b.factors) for b in self._scheduled.values())
        if len(slots) != expected:
            raise ValueError(f"commit got {len(slots)} factor indices, {expected} were pending")
        start = 0
        for batch in self._scheduled.values():
            batch.indices = slots[start : start + len(batch.factors)]
            start += len(batch.factors)
        self._scheduled.clear()
        self._remove.clear()

    def update(
        self, isam: gtsam.ISAM2, new_values: gtsam.Values | None = None
    ) -> gtsam.ISAM2Result:
        """Apply the pending changes to ``isam`` in one ``update`` and commit the new slots."""
        graph, remove = self.pending()
        values = new_values if new_values is not None else gtsam.Values()
        result = isam.update(graph, values, remove)
        self.commit(result.getNewFactorsIndices())
        return result

    def reschedule_all(self) -> None:
        """Schedule every batch anew, for a solver rebuilt from scratch (no slots to remove)."""
        self._scheduled = {id(b): b for b in self._batches.values()}
        self._remove.clear()
        for batch in self._batches.values():
            batch.indices = []

    def is_pending(self, name: str) -> bool:
        """Whether batch ``name``'s current factors still await the next update."""
        batch = self._get(name)
        return id(batch) in self._scheduled

    @property
    def has_pending(self) -> bool:
        """Whether any addition or removal awaits the next update."""
        return bool(self._remove) or any(b.factors for b in self._scheduled.values())

    # -- queries -------------------------------------------------------------------------------

    def batches(self, kind: BatchKind | None = None) -> list[FactorBatch]:
        """All batches in creation order, or only those of ``kind``."""
        if kind is None:
            return list(self._batches.values())
        kind = BatchKind(kind)
        return [b for b in self._batches.values() if b.kind is kind]

    def graph(self) -> gtsam.NonlinearFactorGraph:
        """All current factors (committed or pending) of all batches, in creation order."""
        graph = gtsam.NonlinearFactorGraph()
        for batch in self._batches.values():
            for factor in batch.factors:
                graph.add(factor)
        return graph

    def num_factors(self) -> int:
        """Number of current factors over all batches."""
        return sum(len(b.factors) for b in self._batches.values())

    def __getitem__(self, name: str) -> FactorBatch:
        return self._get(name)

    def __contains__(self, name: object) -> bool:
        return name in self._batches

    def __len__(self) -> int:
        return len(self._batches)

    def __iter__(self) -> Iterator[FactorBatch]:
        return iter(list(self._batches.values()))

    # -- internals -----------------------------------------------------------------------------

    def _get(self, name: str) -> FactorBatch:
        try:
            return self._batches[name]
        except KeyError:
            raise KeyError(f"no factor batch named {name!r}") from None

    def _unschedule(self, batch: FactorBatch) -> None:
        """Drop the batch's current factors: from the schedule if pending, else from ISAM2."""
        if self._scheduled.pop(id(batch), None) is None:
            self._remove.extend(batch.indices)
        batch.indices = []
