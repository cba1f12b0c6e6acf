"""The reference solver: the whole graph re-solved by Levenberg-Marquardt each update."""

from __future__ import annotations

import time

import gtsam

from mgslam.backend.solvers import GraphBackend, UpdateStats, solver_message
from mgslam.errors import MgslamError


class BatchBackend(GraphBackend):
    """The whole graph re-solved by Levenberg-Marquardt from the current estimate each update."""

    max_iterations: int = 20

    def update(self, extra_iterations: int = 0) -> UpdateStats:
        start = time.perf_counter()
        new_factors, remove = self.registry.pending()
        added = new_factors.size()
        first = getattr(self, "_next_slot", 0)
        self._next_slot = first + added
        self.registry.commit(list(range(first, first + added)))  # slots only keep the books
        values = gtsam.Values(self.estimate)
        values.insert(self._new_values)
        self._new_values = gtsam.Values()
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(self.max_iterations)
        params.setRelativeErrorTol(1e-6)
        params.setAbsoluteErrorTol(1e-9)
        try:
            self.estimate = gtsam.LevenbergMarquardtOptimizer(
                self.registry.graph(), values, params
            ).optimize()
        except RuntimeError as exc:
            raise MgslamError(f"Levenberg-Marquardt failed: {solver_message(exc)}") from None
        stats = UpdateStats(time.perf_counter() - start, added, len(remove))
        self.history.append(stats)
        return stats
