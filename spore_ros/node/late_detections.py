"""Late detections (tracking on): the masks and initial_poses the synchroniser refused out of order because their
depth frame was already tracked, held and handed as the newest pair to the next processed frame instead of lost.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

from spore_ros.node.approx_sync import stamp_to_ns


class LateDetections:
    """Masks and initial_poses that came after their depth frame was processed (the synchroniser refused them out
    of order), tracking on: paired by stamp within ``slop_ns()``, the newest pair goes with the next processed frame
    as a late detection (:meth:`attach`; :meth:`spore_core.tracking.tracker.Tracker.late_detection`).

    It sits between the synchroniser's ``on_discard`` and the owner's (:meth:`filter`): every message it does not
    hold goes on to ``on_discard``, and so does a held one that leaves unused: ``late_superseded`` when it had its
    partner but a newer pair went to the tracker instead (a detector faster than the worker: the tracker takes one
    detection per frame, the newest one, which knows everything an older one knew), ``late_unpaired`` when its
    partner never came (pushed out of the ``keep`` held per input, or older than the pair taken). ``enabled`` False
    (tracking off) holds nothing. Thread-safe.

    Args:
        mask_index, poses_index: the input indices of masks and initial_poses.
        slop_ns: the largest stamp difference of a pair, ns: a number, or a callable giving the current one (the
            synchroniser's automatic slop).
    """

    def __init__(
        self,
        mask_index: int,
        poses_index: int,
        slop_ns: int | Callable[[], int],
        *,
        on_discard: Callable[[int, Any, str, tuple[int, ...]], None],
        enabled: bool = True,
        keep: int = 4,
    ) -> None:
        self.indices = (int(mask_index), int(poses_index))
        self.slop_ns = slop_ns if callable(slop_ns) else (lambda n=int(slop_ns): n)
        self.keep, self.enabled, self.on_discard = int(keep), bool(enabled), on_discard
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
            out = []
            if len(held) > self.keep:  # the oldest leaves, and whatever of the other input could pair only with it
                other = self.indices[1 - self.indices.index(index)]
                out = self._leave_locked({index: min(held), other: min(held) + self.slop_ns()})
        self._report(out)

    def take(self) -> tuple[Any, Any] | None:
        """The newest held (mask, initial_poses) pair, or None; held messages older than it leave unused."""
        masks, poses = (self._held[i] for i in self.indices)
        with self._lock:
            tp, tm = self._newest_pair_locked()
            if tp is None:
                return None
            pair = (masks.pop(tm), poses.pop(tp))
            out = self._leave_locked({self.indices[0]: tm - 1, self.indices[1]: tp - 1})
        self._report(out)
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

    def _newest_pair_locked(self) -> tuple[int | None, int | None]:
        """(poses stamp, mask stamp) of the newest held pair, (None, None) without one."""
        masks, poses = (self._held[i] for i in self.indices)
        slop = self.slop_ns()
        pairs = [(tp, tm) for tp in poses for tm in masks if abs(tp - tm) <= slop]
        return max(pairs) if pairs else (None, None)

    def _leave_locked(self, upto: dict[int, int]) -> list[tuple[int, Any, str]]:
        """The held messages of each input stamped at most ``upto[input]`` leave: (input, message, why) each, why
        ``late_superseded`` for one with its partner among those leaving (or held), else ``late_unpaired``."""
        slop = self.slop_ns()
        leaving = {i: [t for t in sorted(self._held[i]) if t <= upto.get(i, -1)] for i in self.indices}
        out = []
        for i, other in (self.indices, self.indices[::-1]):
            partners = set(leaving[other]) | set(self._held[other])
            for t in leaving[i]:
                why = "late_superseded" if any(abs(t - u) <= slop for u in partners) else "late_unpaired"
                out.append((i, t, why))
        return [(i, self._held[i].pop(t), why) for i, t, why in out]

    def _report(self, out: list[tuple[int, Any, str]]) -> None:
        for index, msg, why in out:
            self.on_discard(index, msg, why, ())
