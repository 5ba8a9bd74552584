"""Approximate-time synchroniser for N input streams, middleware-free (message_filters has no wheel).

Policy (close to message_filters' ApproximateTime, with the failure modes of its Python version fixed):

- each input keeps a queue of at most ``queue_size`` messages ordered by stamp (nanoseconds); overflow evicts
  the oldest, counted as ``dropped`` for that input;
- matching is tried on every arrival, over sets that contain the arriving message: among all sets with one
  message per input and spread ``max(stamp) - min(stamp) <= slop_ns`` (inclusive, so that equal slop matches),
  the one with the smallest spread wins (ties: the earliest set). At most one set is emitted per arrival;
- an emitted set removes its messages and every older message of every queue (those can only match worse
  later), counted as ``dropped``;
- a message with the same stamp as one already queued on its input replaces it (``duplicates``: a double
  publish yields one set, with the newer message);
- a message further back than ``reset_backwards_ns`` behind the newest stamp seen on its input clears all
  buffers and histories (looped bag replay, simulated clock reset; counted in ``resets``) and is queued afresh;
- otherwise a message not newer than the last stamp its input contributed to a set can never be matched
  without publishing stamps out of order: it is rejected (``out_of_order``). Late messages newer than that are
  queued normally, so arrival order within an input does not matter inside the queue window;
- the user callback runs after the lock is released, so a slow consumer never blocks producers; so does the
  optional ``on_discard(index, msg, why, missing)`` hook, told about every message that leaves without a set
  (``why`` in :data:`DISCARD_REASONS`), so that the owner can classify lost frames instead of losing them.

:class:`KeepLatestWorker` is the consumer side: one worker thread, one pending slot; a newer item replaces the
pending one and the replaced item is counted and handed to a hook, never dropped silently.
"""
from __future__ import annotations

import bisect
import threading
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

#: One emitted set: the messages in input order.
MatchedSet = tuple[Any, ...]

#: why a message left the synchroniser without being part of a set
DISCARD_REASONS = ("overflow", "passed_over", "out_of_order", "duplicate", "reset")


@dataclass
class SyncStats:
    """Counters of one synchroniser; per-input lists are in input order.

    Attributes:
        matched: number of emitted sets.
        dropped: (N,) messages that left a queue without being part of a set (overflow or passed over).
        duplicates: (N,) messages that replaced a queued message with the same stamp.
        out_of_order: (N,) messages rejected because their stamp is not newer than the last one their input
            contributed to a set.
        resets: times the buffers were cleared because stamps jumped backwards.
    """

    matched: int = 0
    dropped: list[int] = field(default_factory=list)
    duplicates: list[int] = field(default_factory=list)
    out_of_order: list[int] = field(default_factory=list)
    resets: int = 0


class ApproximateTimeSync:
    """Groups messages of ``n_inputs`` streams whose stamps lie within ``slop_ns`` of each other.

    Thread-safe: :meth:`add` may be called from several executor threads at once.
    """

    def __init__(
        self,
        n_inputs: int,
        *,
        queue_size: int = 5,
        slop_ns: int = 50_000_000,
        reset_backwards_ns: int = 1_000_000_000,
        callback: Callable[..., None] | None = None,
        on_discard: Callable[[int, Any, str, tuple[int, ...]], None] | None = None,
    ) -> None:
        """Args:
        n_inputs: number of streams (>= 2).
        queue_size: per-input queue length (>= 1).
        slop_ns: largest accepted spread of a set, nanoseconds (>= 0).
        reset_backwards_ns: a stamp further back than this (ns, >= 0) on any input resets all buffers;
            smaller backward steps are rejected as out of order.
        callback: called as ``callback(*messages)`` for each emitted set, outside the lock.
        on_discard: called as ``on_discard(index, msg, why, missing)`` for each message leaving without a set,
            outside the lock, before ``callback`` of the same arrival; ``missing`` are the inputs that had no
            queued message within ``slop_ns`` of it (what kept it from matching).
        """
        if n_inputs < 2:
            raise ValueError(f"n_inputs must be >= 2, got {n_inputs}")
        if queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size}")
        if slop_ns < 0:
            raise ValueError(f"slop_ns must be >= 0, got {slop_ns}")
        if reset_backwards_ns < 0:
            raise ValueError(f"reset_backwards_ns must be >= 0, got {reset_backwards_ns}")
        self.n_inputs = int(n_inputs)
        self.queue_size = int(queue_size)
        self.slop_ns = int(slop_ns)
        self.reset_backwards_ns = int(reset_backwards_ns)
        self.callback = callback
        self.on_discard = on_discard
        self._discarded: list[tuple[int, Any, str, tuple[int, ...]]] = []  # filled under the lock, emptied by add()
        self._lock = threading.Lock()
        # per input: sorted stamps and the stamp -> message map
        self._stamps: list[list[int]] = [[] for _ in range(n_inputs)]
        self._msgs: list[dict[int, Any]] = [{} for _ in range(n_inputs)]
        self._newest: list[int | None] = [None] * n_inputs  # newest stamp seen per input (reset detection)
        self._floor: list[int | None] = [None] * n_inputs  # last stamp per input that left in a set
        self._stats = SyncStats(
            dropped=[0] * n_inputs, duplicates=[0] * n_inputs, out_of_order=[0] * n_inputs
        )

    def stats(self) -> SyncStats:
        """A consistent copy of the counters."""
        with self._lock:
            s = self._stats
            return SyncStats(s.matched, list(s.dropped), list(s.duplicates), list(s.out_of_order), s.resets)

    def pending(self) -> list[int]:
        """(N,) number of queued messages per input."""
        with self._lock:
            return [len(s) for s in self._stamps]

    def reset(self) -> None:
        """Clear all queues and stamp histories (counters are kept)."""
        with self._lock:
            self._clear()

    def _discard(self, index: int, stamp: int, msg: Any, why: str) -> None:
        """Queue the ``on_discard`` report of one message (lock held), naming the inputs without a partner."""
        missing = tuple(
            j for j, q in enumerate(self._stamps)
            if j != index and bisect.bisect_right(q, stamp + self.slop_ns) == bisect.bisect_left(q, stamp - self.slop_ns)
        )
        self._discarded.append((index, msg, why, missing))

    def _clear(self, why: str | None = None) -> None:
        if why is not None:
            for i in range(self.n_inputs):
                for t in self._stamps[i]:
                    self._discard(i, t, self._msgs[i][t], why)
        for i in range(self.n_inputs):
            self._stamps[i].clear()
            self._msgs[i].clear()
            self._newest[i] = None
            self._floor[i] = None

    def add(self, index: int, stamp_ns: int, msg: Any) -> MatchedSet | None:
        """Offer one message of input ``index`` stamped ``stamp_ns`` (nanoseconds).

        Returns the emitted set (also passed to the callback) or None.
        """
        if not 0 <= index < self.n_inputs:
            raise ValueError(f"input index {index} out of range [0, {self.n_inputs})")
        stamp_ns = int(stamp_ns)
        with self._lock:
            matched = self._add_locked(index, stamp_ns, msg)
            discarded, self._discarded = self._discarded, []
        if self.on_discard is not None:
            for d in discarded:
                self.on_discard(*d)
        if matched is not None and self.callback is not None:
            self.callback(*matched)  # outside the lock: the consumer may be slow
        return matched

    def _add_locked(self, index: int, stamp: int, msg: Any) -> MatchedSet | None:
        newest = self._newest[index]
        if newest is not None and newest - stamp > self.reset_backwards_ns:
            self._clear("reset")
            self._stats.resets += 1
        floor = self._floor[index]
        if floor is not None and stamp <= floor:
            self._stats.out_of_order[index] += 1
            self._discard(index, stamp, msg, "out_of_order")
            return None
        self._newest[index] = stamp if self._newest[index] is None else max(self._newest[index], stamp)
        stamps, msgs = self._stamps[index], self._msgs[index]
        if stamp in msgs:
            self._stats.duplicates[index] += 1
            self._discard(index, stamp, msgs[stamp], "duplicate")
            msgs[stamp] = msg
        else:
            bisect.insort(stamps, stamp)
            msgs[stamp] = msg
            if len(stamps) > self.queue_size:
                oldest = stamps[0]
                self._discard(index, oldest, msgs[oldest], "overflow")
                del stamps[0], msgs[oldest]
                self._stats.dropped[index] += 1
                if oldest == stamp:  # the new message itself was the oldest
                    return None
        chosen = self._best_set(index, stamp)
        if chosen is None:
            return None
        out = tuple(self._msgs[i][t] for i, t in enumerate(chosen))
        cut = [bisect.bisect_right(q, t) for q, t in zip(self._stamps, chosen)]  # matched and older ones leave
        for i, (t, k) in enumerate(zip(chosen, cut)):
            for old in self._stamps[i][:k]:
                if old != t:
                    self._discard(i, old, self._msgs[i][old], "passed_over")
        for i, (t, k) in enumerate(zip(chosen, cut)):
            q = self._stamps[i]
            for old in q[:k]:
                del self._msgs[i][old]
            self._stats.dropped[i] += k - 1
            del q[:k]
            self._floor[i] = t
        self._stats.matched += 1
        return out

    def _best_set(self, index: int, stamp: int) -> list[int] | None:
        """Stamps (one per input) of the smallest-spread set containing ``stamp`` on ``index``, or None.

        For a fixed set minimum ``lo <= stamp`` the best choice per input is its first stamp >= ``lo``, so
        trying every queued stamp in ``[stamp - slop, stamp]`` as ``lo`` finds the optimum in O(N q log q).
        """
        lows = {stamp}
        for q in self._stamps:
            a = bisect.bisect_left(q, stamp - self.slop_ns)
            b = bisect.bisect_right(q, stamp)
            lows.update(q[a:b])
        best: tuple[int, int, list[int]] | None = None
        for lo in sorted(lows):
            chosen: list[int] = []
            for i, q in enumerate(self._stamps):
                if i == index:
                    chosen.append(stamp)
                    continue
                k = bisect.bisect_left(q, lo)
                if k == len(q):
                    break
                chosen.append(q[k])
            else:
                if min(chosen) != lo:
                    continue  # lo is not the minimum of this set; the set is tried with its real minimum
                spread = max(chosen) - lo
                if spread <= self.slop_ns and (best is None or spread < best[0]):
                    best = (spread, lo, chosen)
        return None if best is None else best[2]


def stamp_to_ns(stamp: Any) -> int:
    """builtin_interfaces/Time-like object (``sec``, ``nanosec``) -> int nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def describe_stats(stats: SyncStats, names: Sequence[str]) -> dict[str, int]:
    """Flatten counters into ``{"matched": .., "dropped.depth": .., ...}`` for diagnostics."""
    if len(names) != len(stats.dropped):
        raise ValueError(f"{len(names)} names for {len(stats.dropped)} inputs")
    out = {"matched": stats.matched, "resets": stats.resets}
    for key in ("dropped", "duplicates", "out_of_order"):
        for name, n in zip(names, getattr(stats, key)):
            out[f"{key}.{name}"] = int(n)
    return out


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
