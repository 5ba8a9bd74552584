"""The consumer side of the node's input matching: one worker thread, one pending slot; a newer item replaces the
pending one and the replaced item is counted and handed to a hook, never dropped silently.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any


class KeepLatestWorker:
    """Runs ``process(item)`` on one background thread, keeping at most one item pending.

    :meth:`submit` never blocks on ``process``: while an item is being processed, a newer submission replaces
    the pending one, and the replaced item is counted (:attr:`replaced`) and handed to ``on_replaced`` (called
    on the submitting thread, outside the lock). Exceptions from ``process`` are handed to ``on_error`` and
    the worker keeps going: one bad frame must not stop the node.
    """

    def __init__(
        self,
        process: Callable[[Any], None],
        *,
        on_replaced: Callable[[Any], None] | None = None,
        on_error: Callable[[Any, BaseException], None] | None = None,
        name: str = "keep-latest-worker",
    ) -> None:
        self._process = process
        self._on_replaced = on_replaced
        self._on_error = on_error
        self._cv = threading.Condition()
        self._pending: list[Any] = []  # zero or one item
        self._busy = False
        self._stop = False
        self.submitted = 0
        self.processed = 0
        self.replaced = 0
        self.failed = 0
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    def submit(self, item: Any) -> None:
        """Make ``item`` the pending one (replacing, and reporting, any older pending item)."""
        with self._cv:
            if self._stop:
                raise RuntimeError("worker is stopped")
            old = self._pending[:]
            self._pending[:] = [item]
            self.submitted += 1
            self.replaced += len(old)
            self._cv.notify()
        if old and self._on_replaced is not None:
            self._on_replaced(old[0])

    def idle(self) -> bool:
        """True when nothing is pending or being processed."""
        with self._cv:
            return not self._pending and not self._busy

    def wait_idle(self, timeout_s: float) -> bool:
        """Block until :meth:`idle` or ``timeout_s`` seconds pass; returns :meth:`idle`."""
        with self._cv:
            return self._cv.wait_for(lambda: not self._pending and not self._busy, timeout=timeout_s)

    def stop(self, timeout_s: float = 5.0) -> None:
        """Finish the item in progress, discard the pending one (reported as replaced) and join the thread."""
        with self._cv:
            self._stop = True
            old = self._pending[:]
            self._pending.clear()
            self.replaced += len(old)
            self._cv.notify_all()
        if old and self._on_replaced is not None:
            self._on_replaced(old[0])
        self._thread.join(timeout_s)

    def _loop(self) -> None:
        while True:
            with self._cv:
                self._cv.wait_for(lambda: self._pending or self._stop)
                if self._stop:
                    self._busy = False
                    self._cv.notify_all()
                    return
                item = self._pending.pop()
                self._busy = True
            try:
                self._process(item)  # no lock held: submit() keeps working meanwhile
                with self._cv:
                    self.processed += 1
            except Exception as err:  # noqa: BLE001 - reported, and the worker must survive it
                with self._cv:
                    self.failed += 1
                if self._on_error is not None:
                    self._on_error(item, err)
            finally:
                with self._cv:
                    self._busy = False
                    self._cv.notify_all()
