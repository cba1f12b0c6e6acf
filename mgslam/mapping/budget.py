"""A refinement's budget, in steps or seconds, split into coarse-to-fine phases."""

from __future__ import annotations

import time


class Budget:
    """A refinement's budget, steps or seconds, shared by its phases."""

    def __init__(self, steps: int, seconds: float = 0.0, densify_until: float = 0.0):
        self.steps, self.seconds = steps, seconds
        self.densify_until = densify_until
        self.start = time.perf_counter()
        self.done = 0
        self.spent = 0.0  # share of the budget given to the phases so far

    def progress(self) -> float:
        if self.seconds > 0:
            return (time.perf_counter() - self.start) / self.seconds
        return self.done / max(self.steps, 1)

    def phase(self, share: float) -> Phase:
        self.spent += share
        return Phase(self, self.spent - share, self.spent)


class Phase:
    """The part of a budget from ``start`` to ``end`` (shares of the whole)."""

    def __init__(self, budget: Budget, start: float, end: float):
        self.budget, self.start, self.end = budget, start, end
        self.seconds = budget.seconds
        self.densify = budget.densify_until > 0
        self.first_step = budget.done
        self.last_step = round(budget.steps * end)  # steps budgets: this phase's end

    @property
    def done(self) -> int:
        return self.budget.done

    def local_progress(self) -> float:
        """How far through this phase, 0 to 1."""
        if self.seconds > 0:
            span = max(self.end - self.start, 1e-9)
            return min(max((self.budget.progress() - self.start) / span, 0.0), 1.0)
        steps = max(self.last_step - self.first_step, 1)
        return min((self.budget.done - self.first_step) / steps, 1.0)

    def over(self) -> bool:
        if self.seconds > 0:
            return self.budget.progress() >= self.end - 1e-9
        return self.budget.done >= self.last_step

    def count(self) -> None:
        self.budget.done += 1

    def densifying(self) -> bool:
        return self.budget.progress() < self.budget.densify_until
