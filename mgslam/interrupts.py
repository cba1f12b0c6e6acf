"""Ctrl-C and SIGTERM by phase of a run, so that an interrupt keeps what was done.

- ``immediate`` (start-up, and outside a run): the signal raises KeyboardInterrupt at once.
- ``tracking``: the frame loop ends after the current frame; training stops (``on_request``).
- ``finishing`` (last optimization, final map refinement): the first signal stops the
  refinement (the map as it stands), a second raises KeyboardInterrupt, so that the caller
  writes the trajectory alone.
- ``writing``: the signal is noted; the outputs are written whole.

SIGTERM is handled as SIGINT. ``signum`` keeps the last signal (exit status 128 + signum).
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from typing import Any

SIGNALS = (signal.SIGINT, signal.SIGTERM)
PHASES = ("immediate", "tracking", "finishing", "writing")
_MESSAGES = {
    "tracking": "stopping after this frame; the outputs of what was tracked are written",
    "finishing": "stopping the final refinement; the outputs are written with the map as it "
    "stands (interrupt again: the trajectory alone)",
    "writing": "writing the outputs, a moment",
}


class Interrupts:
    """The process's SIGINT/SIGTERM handler (``install`` from the main thread)."""

    def __init__(self) -> None:
        self.count = 0  # signals received
        self.signum: int | None = None
        self.phase = "immediate"
        self._callbacks: list[Callable[[], None]] = []
        self._previous: dict[int, Any] = {}

    @property
    def requested(self) -> bool:
        return self.count > 0

    @property
    def exit_status(self) -> int:
        return 128 + int(self.signum or signal.SIGINT)

    def install(self) -> bool:
        """Take over SIGINT and SIGTERM; False where not on the main thread."""
        if threading.current_thread() is not threading.main_thread():
            return False
        for sig in SIGNALS:
            self._previous[sig] = signal.signal(sig, self._handle)
        return True

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()

    def on_request(self, callback: Callable[[], None]) -> None:
        """Call ``callback`` at the first signal after tracking began (now if one came)."""
        self._callbacks.append(callback)
        if self.requested and self.phase != "immediate":
            callback()

    @contextlib.contextmanager
    def during(self, phase: str) -> Iterator[None]:
        """Handle signals as ``phase`` says within the block."""
        assert phase in PHASES
        previous, self.phase = self.phase, phase
        try:
            if phase == "finishing" and self.count >= 2:
                raise KeyboardInterrupt
            yield
        finally:
            self.phase = previous

    def _handle(self, signum: int, frame: Any) -> None:
        self.count += 1
        self.signum = signum
        if self.phase == "immediate" or (self.phase == "finishing" and self.count >= 2):
            raise KeyboardInterrupt
        if self.count == 1:
            for callback in self._callbacks:
                callback()
        print(f"\ninterrupt: {_MESSAGES[self.phase]}", file=sys.stderr)


_current: Interrupts | None = None


def current() -> Interrupts | None:
    """The handler the mgslam command installed (None in a library caller)."""
    return _current


@contextlib.contextmanager
def handling() -> Iterator[Interrupts]:
    """The installed handler, else a new one installed for the block (where possible)."""
    global _current
    if _current is not None:
        yield _current
        return
    handler = Interrupts()
    if not handler.install():
        yield handler
        return
    _current = handler
    try:
        yield handler
    finally:
        _current = None
        handler.restore()
