"""The stamp period of one stream, measured from its stamps: the synchroniser's automatic slop
(``sync.slop_s: 0``, :class:`spore_ros.node.approx_sync.ApproximateTimeSync`) is a fraction of the depth period.
"""

from __future__ import annotations

import collections
import statistics

#: stamp steps (ns) the period is the median of
PERIOD_STEPS = 15
#: the period assumed before two stamps came: a 30 Hz camera, ns
DEFAULT_PERIOD_NS = 33_333_333


class StampPeriod:
    """Median step between successive increasing stamps of one stream, over the last :data:`PERIOD_STEPS`.

    A step backwards (a reset, a bad stamp) is not a step; a skipped frame (two periods) or a stray stamp moves
    the median little. Not thread-safe (the synchroniser calls it under its lock).
    """

    def __init__(self, default_ns: int = DEFAULT_PERIOD_NS) -> None:
        self.default_ns = int(default_ns)
        self._last: int | None = None
        self._steps: collections.deque[int] = collections.deque(maxlen=PERIOD_STEPS)

    def add(self, stamp_ns: int) -> None:
        """Note one stamp (ns) of the stream, in arrival order."""
        if self._last is not None and stamp_ns > self._last:
            self._steps.append(stamp_ns - self._last)
        self._last = stamp_ns

    def period_ns(self) -> int:
        """The median step, ns (``default_ns`` before the first step)."""
        return int(statistics.median(self._steps)) if self._steps else self.default_ns
