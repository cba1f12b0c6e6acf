"""Reading ahead: frames are decoded on a worker thread while the tracker works on the last one.

Image decoding and resizing release the GIL, so on two cores reading costs the tracker little;
``hold`` keeps the worker from starting a read while the consumer needs both cores. Errors raised
by the reader reach the consumer at the position they occurred.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterable, Iterator
from typing import Generic, TypeVar

T = TypeVar("T")
_END = object()


class Prefetcher(Iterator[T], Generic[T]):
    """Iterates ``source`` on a daemon thread, at most ``depth`` items ahead."""

    def __init__(self, source: Iterable[T], depth: int = 4):
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._go = threading.Event()  # cleared by hold: no new read starts
        self._go.set()
        self._finished = False
        self._thread = threading.Thread(
            target=self._run, args=(iter(source),), name="reader", daemon=True
        )
        self._thread.start()

    def _put(self, item: object) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _run(self, source: Iterator[T]) -> None:
        try:
            while not self._stop.is_set():
                if not self._go.wait(timeout=0.1):
                    continue
                item = next(source, _END)
                if item is _END:
                    break
                if not self._put((item, None)):
                    return
            self._put((_END, None))
        except BaseException as exc:  # noqa: BLE001 - handed to the consumer
            self._put((_END, exc))

    def hold(self) -> None:
        """Start no new read until ``release``, or until the consumer waits for an item."""
        self._go.clear()

    def release(self) -> None:
        self._go.set()

    def __next__(self) -> T:
        if self._finished:
            raise StopIteration
        if self._queue.empty():
            self._go.set()  # a held reader would never fill it
        item, error = self._queue.get()
        if item is _END:
            self._finished = True
            if error is not None:
                raise error
            raise StopIteration
        return item

    def close(self) -> None:
        """Stop reading ahead (the worker ends at its next item)."""
        self._stop.set()
        self._go.set()
        self._finished = True
