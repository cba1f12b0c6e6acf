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
from pathlib import Path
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
        """Take over SIGINT and SIGTERM (and the signals ``defer_early`` kept); False where
        not on the main thread."""
        if threading.current_thread() is not threading.main_thread():
            return False
        for sig in SIGNALS:
            self._previous[sig] = signal.signal(sig, self._handle)
        if _early:
            self.count += len(_early)
            self.signum = _early[-1]
            _early.clear()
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
_early: list[int] = []  # signals received before the command installed its handler


PROGRAM_MODULES = ("mgslam", "mgslam.cli.main")  # python -m NAME runs the mgslam command


def is_program(argv: list[str] | None = None) -> bool:
    """Whether this process is the ``mgslam`` command (its script, or ``python -m`` of one of
    PROGRAM_MODULES), from the interpreter's own command line."""
    argv = list(getattr(sys, "orig_argv", sys.argv)) if argv is None else argv
    if "-m" in argv[1:]:
        at = argv.index("-m", 1)
        return at + 1 < len(argv) and argv[at + 1] in PROGRAM_MODULES
    return len(argv) > 1 and Path(argv[1]).name == "mgslam"


def defer_early() -> None:
    """In the ``mgslam`` program only (a library caller keeps its own handlers): keep SIGINT and
    SIGTERM that come while the libraries load, for ``Interrupts.install`` (the command then
    ends with one line, not a traceback)."""
    if not is_program() or threading.current_thread() is not threading.main_thread():
        return
    for sig in SIGNALS:
        signal.signal(sig, lambda signum, frame: _early.append(signum))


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
