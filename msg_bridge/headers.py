"""``std_msgs/Header`` and ``builtin_interfaces/Time`` <-> integer nanoseconds; the bound on frame ids."""

from __future__ import annotations

from typing import Any

from msg_bridge.types import MsgTypes

_NS = 1_000_000_000
_INT32_MAX = 2**31 - 1
#: longest header frame_id accepted from an input (:mod:`msg_bridge.frame` rejects a longer one ``bad_frame_id``):
#: the outputs copy it, and TF frame names are short
MAX_FRAME_ID_CHARS = 64


def stamp_to_ns(stamp: Any) -> int:
    """``builtin_interfaces/Time`` (sec, nanosec) -> nanoseconds since the epoch."""
    sec, nanosec = int(stamp.sec), int(stamp.nanosec)
    if not 0 <= nanosec < _NS:
        raise ValueError(f"stamp nanosec must be in [0, 1e9), got {nanosec}")
    return sec * _NS + nanosec


def ns_to_stamp(types: MsgTypes, stamp_ns: int) -> Any:
    """Nanoseconds (>= 0, seconds fitting int32) -> ``builtin_interfaces/Time``."""
    stamp_ns = int(stamp_ns)
    sec, nanosec = divmod(stamp_ns, _NS)
    if stamp_ns < 0 or sec > _INT32_MAX:
        raise ValueError(f"stamp {stamp_ns} ns is outside [0, 2^31) seconds")
    return types.new("builtin_interfaces/msg/Time", sec=sec, nanosec=nanosec)


def make_header(types: MsgTypes, stamp_ns: int, frame_id: str) -> Any:
    """A ``std_msgs/Header`` with the given stamp (ns) and frame id; a frame id longer than
    :data:`MAX_FRAME_ID_CHARS` becomes "" (only a rejected frame's diagnostics can still carry one, and a cut one
    would name another frame)."""
    frame_id = str(frame_id)
    frame_id = frame_id if len(frame_id) <= MAX_FRAME_ID_CHARS else ""
    return types.new("std_msgs/msg/Header", stamp=ns_to_stamp(types, stamp_ns), frame_id=frame_id)


def copy_header(types: MsgTypes, header: Any) -> Any:
    """A header of ``types`` with the same stamp and frame id as ``header`` (of any message flavour)."""
    return make_header(types, stamp_to_ns(header.stamp), header.frame_id)
