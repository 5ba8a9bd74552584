"""Approximate-time synchroniser for N input streams, middleware-free (message_filters has no wheel).

Policy (close to message_filters' ApproximateTime, with the failure modes of its Python version fixed):

- each input keeps a queue of at most ``queue_size`` messages ordered by stamp (nanoseconds); overflow evicts
  the one that arrived first (as a KEEP_LAST history does), counted as ``dropped`` for that input, so that a
  stray far-future stamp leaves the queue after ``queue_size`` arrivals instead of crowding out real frames;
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
- a message further than ``reset_backwards_ns`` behind its floor is *backwards*. One alone is rejected as out of
  order (a single bad stamp must not throw away the frames queued around it); a run of :data:`RESET_RUN`
  backwards arrivals in a row, or a run lasting ``reset_backwards_ns`` of wall time, clears all buffers and
  histories (looped bag replay, simulated clock reset; counted in ``resets``) and the run's messages are queued
  afresh. The reference is the floor, i.e. stamps that made a set, never the newest stamp seen: an unmatched
  far-future stamp cannot make the real stream look backwards;
- :meth:`ApproximateTimeSync.release` (tracking on) emits the queued messages of one input that no full set took
  once they are old enough, as partial sets with None for the optional inputs (depth frames without masks /
  initial_poses), moving the floors as a matched set does;
- the user callback runs after the lock is released, so a slow consumer never blocks producers; so does the
  optional ``on_discard(index, msg, why, missing)`` hook, told about every message that leaves without a set
  (``why`` in :data:`DISCARD_REASONS`), so that the owner can classify lost frames instead of losing them.

:class:`StaticInputSync` matches all inputs but one by stamp and attaches the newest message of that one (per
frame_id) to each set: ``sync.camera_info: latest``, for drivers that publish camera_info latched or slower.

:class:`LateDetections` (tracking on) holds the masks and initial_poses refused out of order because their depth
frame was already tracked, and hands the newest pair to the next processed frame instead of losing them.

:class:`KeepLatestWorker` is the consumer side: one worker thread, one pending slot; a newer item replaces the
pending one and the replaced item is counted and handed to a hook, never dropped silently.
"""

from __future__ import annotations

import bisect
import collections
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

#: One emitted set: the messages in input order.
MatchedSet = tuple[Any, ...]

#: why a message left the synchroniser without being part of a set
#: (``no_static``: :class:`StaticInputSync` matched a set but holds no message of the static input for it)
#: (``late_unpaired``: :class:`LateDetections` let a late mask or initial_poses go without its partner)
#: (``late_frame_lost``: the worker died with the frame a late pair went with, :meth:`LateDetections.lost_with`)
DISCARD_REASONS = (
    "overflow",
    "passed_over",
    "out_of_order",
    "duplicate",
    "reset",
    "no_static",
    "late_unpaired",
    "late_frame_lost",
)
#: backwards arrivals in a row that reset the synchroniser
RESET_RUN = 3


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
        queue_size: int = 5,
        slop_ns: int = 50_000_000,
        reset_backwards_ns: int = 1_000_000_000,
        callback: Callable[..., None] | None = None,
        on_discard: Callable[[int, Any, str, tuple[int, ...]], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        """Args:
        n_inputs: number of streams (>= 2).
        queue_size: per-input queue length (>= 1).
        slop_ns: largest accepted spread of a set, nanoseconds (>= 0).
        reset_backwards_ns: stamps further back than this (ns, >= 0) behind their input's floor are backwards: a
            run of them resets all buffers (:data:`RESET_RUN` in a row, or lasting this long in seconds of
            ``clock``); smaller backward steps, and a lone backwards stamp, are rejected as out of order.
        callback: called as ``callback(*messages)`` for each emitted set, outside the lock.
        on_discard: called as ``on_discard(index, msg, why, missing)`` for each message leaving without a set,
            outside the lock, before ``callback`` of the same arrival; ``missing`` are the inputs that had no
            queued message within ``slop_ns`` of it (what kept it from matching).
        clock: monotonic seconds (wall time of a run of backwards stamps; tests pass a fake one).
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
        if len(self._run) < RESET_RUN and now - self._run_start < self.reset_backwards_ns * 1e-9:
            return []
        run, self._run = self._run, []
        self._clear("reset")
        self._stats.resets += 1
        sets = [self._insert(i, t, m) for i, t, m in run]
        return [m for m in sets if m is not None]

    def _end_run(self) -> None:
        """A forward arrival ends a run of backwards ones: those were lone bad stamps, rejected out of order."""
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
        if stamp in msgs:
            self._stats.duplicates[index] += 1
            self._discard(index, stamp, msgs[stamp], "duplicate")
            msgs[stamp] = msg
        else:
            bisect.insort(stamps, stamp)
            msgs[stamp] = msg
            if len(stamps) > self.queue_size:
                first = self._first_arrival(index)
                self._discard(index, first, msgs[first], "overflow")
                self._remove(index, first)
                self._stats.dropped[index] += 1
                if first == stamp:  # the new message itself arrived first (cannot happen: it is the newest)
                    return None
        chosen = self._best_set(index, stamp)
        if chosen is None:
            return None
        self._stats.matched += 1
        return self._take(chosen)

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
        if len(self._arrivals[index]) > 4 * self.queue_size + 16:  # drop stale entries now and then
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


class LatestPerKey:
    """The newest message received per key (a frame_id), for at most ``max_keys`` keys (the least recently
    updated key is forgotten first: a publisher cycling through random frame_ids cannot grow it). Thread-safe."""

    def __init__(self, max_keys: int = 16) -> None:
        if max_keys < 1:
            raise ValueError(f"max_keys must be >= 1, got {max_keys}")
        self.max_keys = int(max_keys)
        self._lock = threading.Lock()
        self._latest: collections.OrderedDict[str, Any] = collections.OrderedDict()

    def put(self, key: str, msg: Any) -> None:
        with self._lock:
            self._latest.pop(key, None)
            self._latest[key] = msg
            while len(self._latest) > self.max_keys:
                self._latest.popitem(last=False)

    def get(self, key: str) -> Any:
        """The newest message of ``key``; else the newest with an empty key (no frame_id says nothing against
        it); else, for an empty ``key``, the newest of any key; else None."""
        with self._lock:
            if key in self._latest:
                return self._latest[key]
            if "" in self._latest:
                return self._latest[""]
            if key == "" and self._latest:
                return next(reversed(self._latest.values()))
            return None

    def __len__(self) -> int:
        with self._lock:
            return len(self._latest)


class StaticInputSync:
    """:class:`ApproximateTimeSync` over every input but ``static`` (camera_info with ``sync.camera_info:
    latest``), whose newest message for the frame_id of input ``key``'s message (depth) is attached to each
    matched set instead of one matched by stamp. Same interface and index space as :class:`ApproximateTimeSync`
    (``n_inputs`` inputs; counters of ``static`` stay 0). A set for which no ``static`` message has been
    received is not emitted: ``on_discard(key, msg, "no_static", (static,))`` reports its ``key`` message.

    Args:
        n_inputs, static, key: number of inputs, the static input, the input whose frame_id picks it.
        frame_id: ``frame_id(msg)`` of a message (default ``msg.header.frame_id``).
        max_frame_ids: frame_ids remembered (:class:`LatestPerKey`).
        callback, on_discard, **kwargs: as :class:`ApproximateTimeSync` (``queue_size``, ``slop_ns``, ...).
    """

    def __init__(
        self,
        n_inputs: int,
        *,
        static: int,
        key: int,
        frame_id: Callable[[Any], str] | None = None,
        max_frame_ids: int = 16,
        callback: Callable[..., None] | None = None,
        on_discard: Callable[[int, Any, str, tuple[int, ...]], None] | None = None,
        **kwargs: Any,
    ) -> None:
        if not (0 <= static < n_inputs and 0 <= key < n_inputs and static != key):
            raise ValueError(f"static {static} and key {key} must be distinct inputs of {n_inputs}")
        self.n_inputs, self.static, self.key = int(n_inputs), int(static), int(key)
        self._others = [i for i in range(n_inputs) if i != static]
        self._frame_id = frame_id or (lambda m: str(m.header.frame_id))
        self.latest = LatestPerKey(max_frame_ids)
        self.callback, self.on_discard = callback, on_discard
        self._local = threading.local()  # the set add() returns, per calling thread
        self._sync = ApproximateTimeSync(n_inputs - 1, callback=self._on_set, on_discard=self._discarded, **kwargs)

    def add(self, index: int, stamp_ns: int, msg: Any) -> MatchedSet | None:
        """As :meth:`ApproximateTimeSync.add`; a ``static`` message is only remembered."""
        if not 0 <= index < self.n_inputs:
            raise ValueError(f"input index {index} out of range [0, {self.n_inputs})")
        if index == self.static:
            self.latest.put(self._frame_id(msg), msg)
            return None
        self._local.last = None
        self._sync.add(self._others.index(index), stamp_ns, msg)
        return self._local.last

    def release(self, index: int, up_to_ns: int, optional: Sequence[int]) -> list[MatchedSet]:
        """As :meth:`ApproximateTimeSync.release` (``static`` attached as for a matched set)."""
        return self._released(self._sync.release, index, up_to_ns, optional)

    def release_waited(self, index: int, wait_s: float, optional: Sequence[int]) -> list[MatchedSet]:
        """As :meth:`ApproximateTimeSync.release_waited` (``static`` attached as for a matched set)."""
        return self._released(self._sync.release_waited, index, wait_s, optional)

    def _released(self, how: Callable[..., list], index: int, arg: Any, optional: Sequence[int]) -> list[MatchedSet]:
        self._local.last = None
        inner = [self._others.index(i) for i in optional if i != self.static]
        n = len(how(self._others.index(index), arg, inner))
        return [self._local.last] if n and self._local.last is not None else []

    def _on_set(self, *part: Any) -> None:
        key_msg = part[self._others.index(self.key)]
        info = self.latest.get(self._frame_id(key_msg))
        if info is None:
            if self.on_discard is not None:
                self.on_discard(self.key, key_msg, "no_static", (self.static,))
            return
        full = list(part)
        full.insert(self.static, info)
        self._local.last = tuple(full)
        if self.callback is not None:
            self.callback(*full)

    def _discarded(self, j: int, msg: Any, why: str, missing: tuple[int, ...]) -> None:
        if self.on_discard is not None:
            self.on_discard(self._others[j], msg, why, tuple(self._others[k] for k in missing))

    def _widen(self, values: list[int]) -> list[int]:
        out = list(values)
        out.insert(self.static, 0)
        return out

    def stats(self) -> SyncStats:
        s = self._sync.stats()
        return SyncStats(
            s.matched,
            self._widen(s.dropped),
            self._widen(s.duplicates),
            self._widen(s.out_of_order),
            s.resets,
            s.released,
        )

    def pending(self) -> list[int]:
        out = self._widen(self._sync.pending())
        out[self.static] = len(self.latest)
        return out

    def reset(self) -> None:
        self._sync.reset()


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


class LateDetections:
    """Masks and initial_poses that came after their depth frame was processed (the synchroniser refused them out
    of order), tracking on: paired by stamp within ``slop_ns``, the newest pair goes with the next processed frame
    as a late detection (:meth:`attach`; :meth:`spore_core.tracking.Tracker.late_detection`).

    It sits between the synchroniser's ``on_discard`` and the owner's (:meth:`filter`): every message it does not
    hold goes on to ``on_discard``, and so does a held one that leaves unpaired (pushed out of the ``keep`` held
    per input, or older than the pair taken), as ``late_unpaired``. ``enabled`` False (tracking off) holds
    nothing. Thread-safe.

    Args:
        mask_index, poses_index: the input indices of masks and initial_poses.
    """

    def __init__(
        self,
        mask_index: int,
        poses_index: int,
        slop_ns: int,
        *,
        on_discard: Callable[[int, Any, str, tuple[int, ...]], None],
        enabled: bool = True,
        keep: int = 4,
    ) -> None:
        self.indices = (int(mask_index), int(poses_index))
        self.slop_ns, self.keep, self.enabled, self.on_discard = int(slop_ns), int(keep), bool(enabled), on_discard
        self._held: dict[int, dict[int, Any]] = {i: {} for i in self.indices}  # index -> stamp -> msg
        self._lock = threading.Lock()

    def filter(self, index: int, msg: Any, why: str, missing: tuple[int, ...]) -> None:
        """The synchroniser's ``on_discard``: hold a late mask or initial_poses (``out_of_order``), pass on the rest."""
        if not (self.enabled and why == "out_of_order" and index in self.indices):
            self.on_discard(index, msg, why, missing)
            return
        with self._lock:
            held = self._held[index]
            held[stamp_to_ns(msg.header.stamp)] = msg
            out = [(index, held.pop(min(held)))] if len(held) > self.keep else []
        self._unpaired(out)

    def take(self) -> tuple[Any, Any] | None:
        """The newest held (mask, initial_poses) pair, or None; held messages older than it leave unpaired."""
        masks, poses = (self._held[i] for i in self.indices)
        with self._lock:
            pairs = [(tp, tm) for tp in poses for tm in masks if abs(tp - tm) <= self.slop_ns]
            if not pairs:
                return None
            tp, tm = max(pairs)
            pair = (masks.pop(tm), poses.pop(tp))
            out = [
                (i, q.pop(t)) for i, q, cut in zip(self.indices, (masks, poses), (tm, tp)) for t in sorted(q) if t < cut
            ]
        self._unpaired(out)
        return pair

    def attach(self, msgs: tuple[Any, ...]) -> tuple[Any, ...]:
        """``msgs`` (one input set) + the late (mask, initial_poses) pair of :meth:`take` or (None, None); ``msgs``
        as they are when not enabled."""
        return msgs + (self.take() or (None, None)) if self.enabled else msgs

    def lost_with(self, msgs: tuple[Any, ...]) -> None:
        """The late pair :meth:`attach` gave ``msgs`` never reached the pipeline (the worker died with the frame, or
        was killed by the frame budget): each of its messages goes on to ``on_discard`` as ``late_frame_lost``."""
        if self.enabled:
            for index, msg in zip(self.indices, msgs[-2:]):
                if msg is not None:
                    self.on_discard(index, msg, "late_frame_lost", ())

    def _unpaired(self, out: list[tuple[int, Any]]) -> None:
        for index, msg in out:
            self.on_discard(index, msg, "late_unpaired", ())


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


def make_input_sync(
    p: Any,
    n_inputs: int,
    static: int,
    key: int,
    *,
    callback: Callable[..., None],
    on_discard: Callable[[int, Any, str, tuple[int, ...]], None],
) -> ApproximateTimeSync | StaticInputSync:
    """The node's synchroniser from its parameters ``p`` (``queue_size``, ``slop_s``, ``reset_backwards_s`` and
    ``camera_info``: ``latest`` -> :class:`StaticInputSync` with ``static`` (camera_info) picked by the frame_id of
    ``key`` (depth); ``stamp`` -> :class:`ApproximateTimeSync` over all inputs)."""
    kwargs = dict(
        queue_size=p.queue_size,
        slop_ns=int(round(p.slop_s * 1e9)),
        reset_backwards_ns=int(round(p.reset_backwards_s * 1e9)),
        callback=callback,
        on_discard=on_discard,
    )
    if p.camera_info == "latest":
        return StaticInputSync(n_inputs, static=static, key=key, **kwargs)
    return ApproximateTimeSync(n_inputs, **kwargs)
