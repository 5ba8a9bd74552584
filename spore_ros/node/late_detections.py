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
    of order), tracking on: paired by stamp within ``slop_ns``, the newest pair goes with the next processed frame
    as a late detection (:meth:`attach`; :meth:`spore_core.tracking.tracker.Tracker.late_detection`).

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
