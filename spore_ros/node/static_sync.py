""":class:`StaticInputSync`: all inputs but one matched by stamp
(:class:`spore_ros.node.approx_sync.ApproximateTimeSync`), the newest message of that one (per frame_id,
:class:`LatestPerKey`) attached to each set: ``sync.camera_info: latest``, for drivers that publish camera_info
latched or slower. :func:`make_input_sync` builds the node's synchroniser, this one or the plain one, from its
parameters.
"""

from __future__ import annotations

import collections
import threading
from collections.abc import Callable, Sequence
from typing import Any

from spore_ros.node.approx_sync import ApproximateTimeSync, MatchedSet, SyncStats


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
        callback, on_discard, **kwargs: as :class:`ApproximateTimeSync` (``queue_ns``, ``slop_ns``, ...;
            ``period_input``, default ``key``, in this class's index space).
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
        kwargs["period_input"] = self._others.index(kwargs.get("period_input", key))
        self._sync = ApproximateTimeSync(n_inputs - 1, callback=self._on_set, on_discard=self._discarded, **kwargs)

    @property
    def slop_ns(self) -> int:
        """The current slop, ns (:attr:`ApproximateTimeSync.slop_ns`)."""
        return self._sync.slop_ns

    def set_slop(self, slop_ns: int | None) -> None:
        """:meth:`ApproximateTimeSync.set_slop` of the inputs matched by stamp."""
        self._sync.set_slop(slop_ns)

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


def slop_of(slop_s: float) -> int | None:
    """The synchroniser's ``slop_ns`` of the parameter ``sync.slop_s``: nanoseconds, or None for 0 (automatic)."""
    return int(round(slop_s * 1e9)) if slop_s > 0 else None


def make_input_sync(
    p: Any,
    n_inputs: int,
    static: int,
    key: int,
    *,
    callback: Callable[..., None],
    on_discard: Callable[[int, Any, str, tuple[int, ...]], None],
) -> ApproximateTimeSync | StaticInputSync:
    """The node's synchroniser from its parameters ``p`` (``queue_s``, ``queue_max_messages``, ``slop_s`` (0:
    automatic, from the stamp period of ``key``), ``reset_backwards_s`` and ``camera_info``: ``latest`` ->
    :class:`StaticInputSync` with ``static`` (camera_info) picked by the frame_id of ``key`` (depth); ``stamp`` ->
    :class:`ApproximateTimeSync` over all inputs)."""
    kwargs = dict(
        queue_ns=int(round(p.queue_s * 1e9)),
        max_messages=p.queue_max_messages,
        slop_ns=slop_of(p.slop_s),
        period_input=key,
        reset_backwards_ns=int(round(p.reset_backwards_s * 1e9)),
        callback=callback,
        on_discard=on_discard,
    )
    if p.camera_info == "latest":
        return StaticInputSync(n_inputs, static=static, key=key, **kwargs)
    return ApproximateTimeSync(n_inputs, **kwargs)
