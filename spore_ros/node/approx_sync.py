"""Approximate-time synchroniser for N input streams, middleware-free (message_filters has no wheel).

Policy (close to message_filters' ApproximateTime, with the failure modes of its Python version fixed):

- each input keeps a queue ordered by stamp (nanoseconds) that spans ``queue_ns`` of stamps: an arrival evicts
  the queued messages of its input stamped more than ``queue_ns`` before it (a detector 300 ms late still finds
  its depth frame, whatever the camera's rate). ``max_messages`` caps a queue (memory): beyond it the message that
  arrived first leaves (as a KEEP_LAST history does), so that a stray far-future stamp leaves the queue after
  ``max_messages`` arrivals instead of crowding out real frames. Both are ``overflow``, counted as ``dropped``;
- ``slop_ns`` None is automatic: :data:`AUTO_SLOP_FRACTION` of the median stamp period of input
  ``period_input`` (:class:`spore_ros.node.stamp_period.StampPeriod`), at most :data:`AUTO_SLOP_MAX_NS`, so that
  a stamp lies within the slop of one frame of that input at most (a slop over the frame period pairs a late
  message with the wrong frame);
- matching is tried on every arrival, over sets that contain the arriving message: among all sets with one
  message per input and spread ``max(stamp) - min(stamp) <= slop_ns`` (inclusive, so that equal slop matches),
  the one with the smallest spread wins (ties: the earliest set). At most one set is emitted per arrival;
- an emitted set removes its messages and every older message of every queue (those can only match worse
  later), counted as ``dropped``;
- a message with the same stamp as one already queued on its input replaces it (``duplicates``: a double
  publish yields one set, with the newer message);
- a message not newer than the last stamp its input contributed to a set (its floor) can never be matched
  without publishing stamps out of order: it is rejected (``out_of_order``). Late messages newer than that are
  queued normally, so arrival order within an input does not matter inside the queue window;
- a message further than ``reset_backwards_ns`` behind its floor is *backwards*. One frame alone is rejected as out
  of order (a single bad stamp must not throw away the frames queued around it, nor be published after newer
  ones); a run of backwards arrivals with no forward one between, holding :data:`RESET_RUN` of one input, or
  lasting ``reset_backwards_ns`` of wall time, clears all buffers and
  histories (looped bag replay, simulated clock reset; counted in ``resets``) and the run's messages are queued
  afresh. The reference is the floor, i.e. stamps that made a set, never the newest stamp seen: an unmatched
  far-future stamp cannot make the real stream look backwards;
- :meth:`ApproximateTimeSync.release` (tracking on) emits the queued messages of one input that no full set took
  once they are old enough, as partial sets with None for the optional inputs (depth frames without masks /
  initial_poses), moving the floors as a matched set does;
- the user callback runs after the lock is released, so a slow consumer never blocks producers; so does the
  optional ``on_discard(index, msg, why, missing)`` hook, told about every message that leaves without a set
  (``why`` in :data:`DISCARD_REASONS`), so that the owner can classify lost frames instead of losing them.

The other sides of the node's input matching: :mod:`spore_ros.node.static_sync` (camera_info the newest per
frame_id, :func:`~spore_ros.node.static_sync.make_input_sync`), :mod:`spore_ros.node.late_detections` (masks and
initial_poses after their frame) and :mod:`spore_ros.node.keep_latest` (the consumer's one pending slot).
"""

from __future__ import annotations

import bisect
import collections
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from spore_ros.node.stamp_period import StampPeriod

#: One emitted set: the messages in input order.
MatchedSet = tuple[Any, ...]

#: why a message left the synchroniser without being part of a set
#: (``no_static``: :class:`spore_ros.node.static_sync.StaticInputSync` matched a set but holds no message of the
#: static input for it)
#: (``late_unpaired``: :class:`spore_ros.node.late_detections.LateDetections` let a late mask or initial_poses go
#: without its partner; ``late_superseded``: with its partner, but a newer late pair went to the tracker)
#: (``late_frame_lost``: the worker died with the frame a late pair went with,
#: :meth:`spore_ros.node.late_detections.LateDetections.lost_with`)
DISCARD_REASONS = (
    "overflow",
    "passed_over",
    "out_of_order",
    "duplicate",
    "reset",
    "no_static",
    "late_unpaired",
    "late_superseded",
    "late_frame_lost",
)
#: backwards arrivals of one input in a run (no forward arrival between) that reset the synchroniser: one frame
#: of every input stamped far back is a bad frame, rejected; three frames back are a clock that jumped
RESET_RUN = 3
#: automatic slop (``slop_ns`` None): this fraction of the measured stamp period of ``period_input``
AUTO_SLOP_FRACTION = 0.5
#: automatic slop at most this, ns (a slow camera's half period would pair frames seconds apart)
AUTO_SLOP_MAX_NS = 50_000_000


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
        released: partial sets emitted by :meth:`ApproximateTimeSync.release`.
    """

    matched: int = 0
    dropped: list[int] = field(default_factory=list)
    duplicates: list[int] = field(default_factory=list)
    out_of_order: list[int] = field(default_factory=list)
    resets: int = 0
    released: int = 0


class ApproximateTimeSync:
    """Groups messages of ``n_inputs`` streams whose stamps lie within ``slop_ns`` of each other.

    Thread-safe: :meth:`add` may be called from several executor threads at once.
    """

    def __init__(
        self,
        n_inputs: int,
        *,
        queue_ns: int = 1_000_000_000,
        max_messages: int = 50,
        slop_ns: int | None = 50_000_000,
        period_input: int = 0,
        reset_backwards_ns: int = 1_000_000_000,
        callback: Callable[..., None] | None = None,
        on_discard: Callable[[int, Any, str, tuple[int, ...]], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        """Args:
        n_inputs: number of streams (>= 2).
        queue_ns: stamps each queue spans, nanoseconds (>= 0): an arrival evicts the messages of its input stamped
            further back than this.
        max_messages: most messages per queue (>= 1), a memory cap.
        slop_ns: largest accepted spread of a set, nanoseconds (>= 0); None: automatic, from the stamp period of
            ``period_input`` (:attr:`slop_ns` is the current value).
        period_input: the input whose stamp period sets the automatic slop (the depth images).
        reset_backwards_ns: stamps further back than this (ns, >= 0) behind their input's floor are backwards: a
            run of them resets all buffers (:data:`RESET_RUN` of one input, or lasting this long in seconds of
            ``clock``); smaller backward steps, and a lone backwards frame, are rejected as out of order.
        callback: called as ``callback(*messages)`` for each emitted set, outside the lock.
        on_discard: called as ``on_discard(index, msg, why, missing)`` for each message leaving without a set,
            outside the lock, before ``callback`` of the same arrival; ``missing`` are the inputs that had no
            queued message within ``slop_ns`` of it (what kept it from matching).
        clock: monotonic seconds (wall time of a run of backwards stamps; tests pass a fake one).
        """
        if n_inputs < 2:
            raise ValueError(f"n_inputs must be >= 2, got {n_inputs}")
        if max_messages < 1:
            raise ValueError(f"max_messages must be >= 1, got {max_messages}")
        if queue_ns < 0:
            raise ValueError(f"queue_ns must be >= 0, got {queue_ns}")
        if slop_ns is not None and slop_ns < 0:
            raise ValueError(f"slop_ns must be >= 0 or None (automatic), got {slop_ns}")
        if not 0 <= period_input < n_inputs:
            raise ValueError(f"period_input {period_input} out of range [0, {n_inputs})")
        if reset_backwards_ns < 0:
            raise ValueError(f"reset_backwards_ns must be >= 0, got {reset_backwards_ns}")
        self.n_inputs = int(n_inputs)
        self.queue_ns, self.max_messages = int(queue_ns), int(max_messages)
        self.auto_slop = slop_ns is None
        self.period_input = int(period_input)
        self._period = StampPeriod()
        self.slop_ns = self._auto_slop_ns() if slop_ns is None else int(slop_ns)  # the current value
        self.reset_backwards_ns = int(reset_backwards_ns)
        self.callback = callback
        self.on_discard = on_discard
        self._clock = clock
        self._discarded: list[tuple[int, Any, str, tuple[int, ...]]] = []  # filled under the lock, emptied by add()
        self._lock = threading.Lock()
        # per input: sorted stamps and the stamp -> message map
        self._stamps: list[list[int]] = [[] for _ in range(n_inputs)]
        self._msgs: list[dict[int, Any]] = [{} for _ in range(n_inputs)]
        # arrival order per input: (arrival number, stamp); entries whose number is not _seq[i][stamp] are stale
        self._arrivals: list[collections.deque[tuple[int, int]]] = [collections.deque() for _ in range(n_inputs)]
        self._seq: list[dict[int, int]] = [{} for _ in range(n_inputs)]
        self._arrived_at: list[dict[int, float]] = [{} for _ in range(n_inputs)]  # stamp -> clock time of arrival
        self._n_arrivals = 0
        self._floor: list[int | None] = [None] * n_inputs  # last stamp per input that left in a set
        self._run: list[tuple[int, int, Any]] = []  # the current run of backwards arrivals (index, stamp, msg)
        self._run_start = 0.0  # clock time of the run's first arrival
        self._stats = SyncStats(dropped=[0] * n_inputs, duplicates=[0] * n_inputs, out_of_order=[0] * n_inputs)

    def _auto_slop_ns(self) -> int:
        return min(AUTO_SLOP_MAX_NS, int(AUTO_SLOP_FRACTION * self._period.period_ns()))

    def set_slop(self, slop_ns: int | None) -> None:
        """A new slop from the next arrival on: ``slop_ns`` >= 0, or None for the automatic one (a parameter change
        at run time)."""
        if slop_ns is not None and slop_ns < 0:
            raise ValueError(f"slop_ns must be >= 0 or None (automatic), got {slop_ns}")
        with self._lock:
            self.auto_slop = slop_ns is None
            self.slop_ns = self._auto_slop_ns() if slop_ns is None else int(slop_ns)

    def stats(self) -> SyncStats:
        """A consistent copy of the counters."""
        with self._lock:
            s = self._stats
            return SyncStats(s.matched, list(s.dropped), list(s.duplicates), list(s.out_of_order), s.resets, s.released)

    def pending(self) -> list[int]:
        """(N,) number of queued messages per input."""
        with self._lock:
            return [len(s) for s in self._stamps]

    def reset(self) -> None:
        """Clear all queues and stamp histories (counters are kept)."""
        with self._lock:
            self._clear()
            self._run = []

    def _discard(self, index: int, stamp: int, msg: Any, why: str) -> None:
        """Queue the ``on_discard`` report of one message (lock held), naming the inputs without a partner."""
        missing = tuple(
            j
            for j, q in enumerate(self._stamps)
            if j != index
            and bisect.bisect_right(q, stamp + self.slop_ns) == bisect.bisect_left(q, stamp - self.slop_ns)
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
            self._arrivals[i].clear()
            self._seq[i].clear()
            self._arrived_at[i].clear()
            self._floor[i] = None

    def add(self, index: int, stamp_ns: int, msg: Any) -> MatchedSet | None:
        """Offer one message of input ``index`` stamped ``stamp_ns`` (nanoseconds).

        Returns the (last) emitted set, also passed to the callback, or None. Only the arrival that completes a
        run of backwards stamps can emit more than one set (the run's messages are queued afresh).
        """
        if not 0 <= index < self.n_inputs:
            raise ValueError(f"input index {index} out of range [0, {self.n_inputs})")
        stamp_ns = int(stamp_ns)
        with self._lock:
            matched = self._add_locked(index, stamp_ns, msg)
            discarded, self._discarded = self._discarded, []
        self._dispatch(discarded, matched)
        return matched[-1] if matched else None

    def _dispatch(self, discarded: list, matched: list[MatchedSet]) -> None:
        if self.on_discard is not None:
            for d in discarded:
                self.on_discard(*d)
        if self.callback is not None:
            for m in matched:
                self.callback(*m)  # outside the lock: the consumer may be slow

    def release(self, index: int, up_to_ns: int, optional: Sequence[int]) -> list[MatchedSet]:
        """Emit the queued messages of input ``index`` stamped at most ``up_to_ns`` as partial sets: each with the
        closest queued message within ``slop_ns`` of every input not in ``optional`` (without one it stays queued)
        and None for the ``optional`` inputs. A released set leaves like a matched one (older messages of every
        input are passed over, all floors move to it), so a late message of an optional input for it is out of
        order. Returns the sets, also passed to the callback (counted in ``released``)."""
        with self._lock:
            sets = []
            for stamp in [t for t in self._stamps[index] if t <= up_to_ns]:
                chosen: list[int | None] = []
                for i, q in enumerate(self._stamps):
                    near = [t for t in q if abs(t - stamp) <= self.slop_ns] if i not in optional else []
                    if i == index or i in optional:
                        chosen.append(stamp if i == index else None)
                    elif near:
                        chosen.append(min(near, key=lambda t: (abs(t - stamp), t)))
                    else:
                        break
                else:
                    sets.append(self._take(chosen, at=stamp))
                    self._stats.released += 1
            discarded, self._discarded = self._discarded, []
        self._dispatch(discarded, sets)
        return sets

    def release_waited(self, index: int, wait_s: float, optional: Sequence[int]) -> list[MatchedSet]:
        """:meth:`release` of the queued messages of ``index`` that arrived at least ``wait_s`` seconds of
        ``clock`` ago (and of every older stamp): a stream that pauses, or ends, still gets its last frames out
        (stamp-based release needs a newer message to arrive). Called from a timer."""
        with self._lock:
            now = self._clock()
            waited = [t for t, at in self._arrived_at[index].items() if now - at >= wait_s]
        return self.release(index, max(waited), optional) if waited else []

    def _add_locked(self, index: int, stamp: int, msg: Any) -> list[MatchedSet]:
        floor = self._floor[index]
        if floor is not None and floor - stamp > self.reset_backwards_ns:
            return self._backwards(index, stamp, msg)
        self._end_run()
        if floor is not None and stamp <= floor:
            self._stats.out_of_order[index] += 1
            self._discard(index, stamp, msg, "out_of_order")
            return []
        matched = self._insert(index, stamp, msg)
        return [] if matched is None else [matched]

    def _backwards(self, index: int, stamp: int, msg: Any) -> list[MatchedSet]:
        """A backwards arrival: held until the run is long enough to mean a clock jump, then a reset."""
        now = self._clock()
        if not self._run:
            self._run_start = now
        self._run.append((index, stamp, msg))
        longest = max(collections.Counter(i for i, _, _ in self._run).values())
        if longest < RESET_RUN and now - self._run_start < self.reset_backwards_ns * 1e-9:
            return []
        run, self._run = self._run, []
        self._clear("reset")
        self._stats.resets += 1
        sets = [self._insert(i, t, m) for i, t, m in run]
        return [m for m in sets if m is not None]

    def _end_run(self) -> None:
        """A forward arrival ends a run of backwards ones: those were a lone bad frame, rejected out of order."""
        for i, t, m in self._run:
            self._stats.out_of_order[i] += 1
            self._discard(i, t, m, "out_of_order")
        self._run = []

    def _insert(self, index: int, stamp: int, msg: Any) -> MatchedSet | None:
        stamps, msgs = self._stamps[index], self._msgs[index]
        self._n_arrivals += 1
        self._seq[index][stamp] = self._n_arrivals
        self._arrivals[index].append((self._n_arrivals, stamp))
        self._arrived_at[index][stamp] = self._clock()
        if index == self.period_input:
            self._period.add(stamp)
            if self.auto_slop:
                self.slop_ns = self._auto_slop_ns()
        if stamp in msgs:
            self._stats.duplicates[index] += 1
            self._discard(index, stamp, msgs[stamp], "duplicate")
            msgs[stamp] = msg
        else:
            bisect.insort(stamps, stamp)
            msgs[stamp] = msg
            self._evict(index, stamp)
        chosen = self._best_set(index, stamp)
        if chosen is None:
            return None
        self._stats.matched += 1
        return self._take(chosen)

    def _evict(self, index: int, stamp: int) -> None:
        """Overflow of input ``index`` after ``stamp`` arrived: its messages stamped more than ``queue_ns`` before
        ``stamp``, then, beyond ``max_messages``, the ones that arrived first (never ``stamp`` itself: it is the
        newest arrival)."""
        stamps = self._stamps[index]
        for t in stamps[: bisect.bisect_left(stamps, stamp - self.queue_ns)]:
            self._overflow(index, t)
        while len(stamps) > self.max_messages:
            self._overflow(index, self._first_arrival(index))

    def _overflow(self, index: int, stamp: int) -> None:
        self._discard(index, stamp, self._msgs[index][stamp], "overflow")
        self._remove(index, stamp)
        self._stats.dropped[index] += 1

    def _take(self, chosen: Sequence[int | None], at: int | None = None) -> MatchedSet:
        """The set of stamps ``chosen`` (None: that input left out, cut at ``at`` instead); its messages and every
        older one of the same inputs leave (the older ones passed over), and every input's floor moves to it."""
        out = tuple(None if t is None else self._msgs[i][t] for i, t in enumerate(chosen))
        upto = [at if t is None else t for t in chosen]
        cut = [bisect.bisect_right(q, t) for q, t in zip(self._stamps, upto)]
        for i, (t, k) in enumerate(zip(chosen, cut)):
            for old in self._stamps[i][:k]:
                if old != t:
                    self._discard(i, old, self._msgs[i][old], "passed_over")
        for i, (t, k) in enumerate(zip(upto, cut)):
            for old in list(self._stamps[i][:k]):
                self._remove(i, old)
            self._stats.dropped[i] += k - (chosen[i] is not None)
            self._floor[i] = t
        return out

    def _first_arrival(self, index: int) -> int:
        """Stamp of the queued message of ``index`` that arrived first (stale arrival entries are skipped)."""
        order, seq = self._arrivals[index], self._seq[index]
        while order and seq.get(order[0][1]) != order[0][0]:
            order.popleft()
        return order[0][1]

    def _remove(self, index: int, stamp: int) -> None:
        q = self._stamps[index]
        del q[bisect.bisect_left(q, stamp)]
        del self._msgs[index][stamp]
        del self._seq[index][stamp]
        self._arrived_at[index].pop(stamp, None)
        if len(self._arrivals[index]) > 4 * self.max_messages + 16:  # drop stale entries now and then
            self._arrivals[index] = collections.deque(
                (n, t) for n, t in self._arrivals[index] if self._seq[index].get(t) == n
            )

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
