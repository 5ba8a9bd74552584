"""Where message classes come from when the bridge *builds* messages: rclpy or a ``rosbags`` typestore.

Reading never needs this module: every reader in :mod:`msg_bridge` only reads attributes, so rclpy messages,
``rosbags`` messages and ``mcap_ros2`` decoded objects all work alike (duck typing).

Building differs between the two worlds, and :class:`MsgTypes` hides the differences:

- rosbags message classes are dataclasses that need *every* field as a constructor keyword; rclpy classes
  default every field. :meth:`MsgTypes.new` fills the missing fields of rosbags classes with defaults derived
  from the typestore's field definitions.
- ``uint8[]`` / ``float64[]`` fields are numpy arrays for rosbags (its CDR serialiser requires them) but
  bytes / sequences for rclpy; ``byte`` fields (``DiagnosticStatus.level``) are ``int`` in rosbags and
  length-1 ``bytes`` in rclpy. :meth:`MsgTypes.uint8_array`, :meth:`MsgTypes.float64_array` and
  :meth:`MsgTypes.byte` convert.
"""

from __future__ import annotations

import importlib
from typing import Any

import numpy as np

# rosbags field-definition node types (rosbags.typesys.base.Nodetype); compared by value so that the bridge
# does not depend on where rosbags keeps that enum.
_BASE, _NAME, _ARRAY, _SEQUENCE = 1, 2, 3, 4

_NUMPY_OF_ROS = {
    "bool": np.bool_,
    "byte": np.uint8,
    "char": np.uint8,
    "octet": np.uint8,
    "int8": np.int8,
    "uint8": np.uint8,
    "int16": np.int16,
    "uint16": np.uint16,
    "int32": np.int32,
    "uint32": np.uint32,
    "int64": np.int64,
    "uint64": np.uint64,
    "float32": np.float32,
    "float64": np.float64,
}


def _split(typename: str) -> tuple[str, str]:
    """ "sensor_msgs/msg/Image" -> ("sensor_msgs.msg", "Image")."""
    parts = typename.split("/")
    if len(parts) != 3 or parts[1] != "msg":
        raise ValueError(f"message type must look like 'pkg/msg/Name', got {typename!r}")
    return f"{parts[0]}.msg", parts[2]


class MsgTypes:
    """A source of ROS 2 message classes: ``kind`` is ``"rclpy"`` or ``"rosbags"``.

    Use :data:`RCLPY_TYPES` (imports rclpy message packages lazily, on first use) or
    :func:`rosbags_types` (a ``rosbags`` typestore, e.g. ``get_typestore(Stores.ROS2_JAZZY)``).
    """

    def __init__(self, kind: str, typestore: Any = None) -> None:
        if kind not in ("rclpy", "rosbags"):
            raise ValueError(f"kind must be 'rclpy' or 'rosbags', got {kind!r}")
        if kind == "rosbags" and typestore is None:
            raise ValueError("kind 'rosbags' needs a typestore")
        self.kind = kind
        self.typestore = typestore
        self._classes: dict[str, type] = {}

    def __repr__(self) -> str:
        return f"MsgTypes({self.kind!r})"

    def cls(self, typename: str) -> type:
        """The message class of ``typename`` ("pkg/msg/Name")."""
        if typename not in self._classes:
            if self.kind == "rclpy":
                module, name = _split(typename)
                self._classes[typename] = getattr(importlib.import_module(module), name)
            else:
                try:
                    self._classes[typename] = self.typestore.types[typename]
                except KeyError:
                    raise ValueError(f"message type {typename} is not in the rosbags typestore") from None
        return self._classes[typename]

    def new(self, typename: str, **fields: Any) -> Any:
        """Build a ``typename`` message from ``fields``; unspecified fields get their ROS defaults."""
        cls = self.cls(typename)
        if self.kind == "rclpy":
            return cls(**fields)
        _, defs = self.typestore.fielddefs[typename]
        known = {name for name, _ in defs}
        unknown = set(fields) - known
        if unknown:
            raise ValueError(f"{typename} has no field(s) {sorted(unknown)}")
        for name, desc in defs:
            if name not in fields:
                fields[name] = self._default(desc)
        return cls(**fields)

    def _default(self, desc: tuple) -> Any:
        nodetype, spec = desc
        nodetype = int(nodetype)
        if nodetype == _BASE:
            typ = spec[0]
            if typ in ("string", "wstring"):
                return ""
            if typ == "bool":
                return False
            return 0.0 if typ.startswith("float") else 0
        if nodetype == _NAME:
            return self.new(spec)
        sub, count = spec
        if int(sub[0]) == _BASE and sub[1][0] in _NUMPY_OF_ROS:
            return np.zeros(count if nodetype == _ARRAY else 0, dtype=_NUMPY_OF_ROS[sub[1][0]])
        return [self._default(sub) for _ in range(count if nodetype == _ARRAY else 0)]

    def uint8_array(self, data: bytes | np.ndarray) -> Any:
        """A ``uint8[]`` field value from raw bytes."""
        raw = data.tobytes() if isinstance(data, np.ndarray) else bytes(data)
        return np.frombuffer(raw, dtype=np.uint8).copy() if self.kind == "rosbags" else raw

    def float64_array(self, values: Any) -> Any:
        """A ``float64[]`` / ``float64[N]`` field value."""
        arr = np.asarray(values, dtype=np.float64).ravel()
        return arr.copy() if self.kind == "rosbags" else [float(v) for v in arr]

    def byte(self, value: int) -> Any:
        """A ROS ``byte`` field value (e.g. ``DiagnosticStatus.level``)."""
        return int(value) if self.kind == "rosbags" else bytes([int(value)])


def byte_value(value: Any) -> int:
    """Read a ROS ``byte`` field as int, whether it arrives as int (rosbags) or bytes (rclpy)."""
    if isinstance(value, (bytes, bytearray)):
        if len(value) != 1:
            raise ValueError(f"a byte field must hold exactly one byte, got {len(value)}")
        return value[0]
    return int(value)


def uint8_buffer(data: Any) -> np.ndarray:
    """(N,) uint8 view of a ``uint8[]`` field: numpy (rosbags), array.array / bytes (rclpy, mcap_ros2), list."""
    if isinstance(data, np.ndarray):
        return np.ascontiguousarray(data).view(np.uint8).ravel()
    try:
        return np.frombuffer(memoryview(data).cast("B"), dtype=np.uint8)
    except TypeError:  # plain lists of ints
        return np.asarray(data, dtype=np.uint8)


#: rclpy message classes (rclpy packages imported on first use, so importing the bridge needs no ROS).
RCLPY_TYPES = MsgTypes("rclpy")

_ROSBAGS_CACHE: dict[int, MsgTypes] = {}


def rosbags_types(typestore: Any = None) -> MsgTypes:
    """Message classes of a rosbags typestore (default: ``Stores.ROS2_JAZZY``), one :class:`MsgTypes` per store.

    The vision_msgs 4.1 types of the detections output (:mod:`msg_bridge.vision_msgs_defs`) are registered in
    the store first, so bags written with it carry ``vision_msgs/msg/Detection3DArray`` with its ``ros2msg``
    schema; a store that already holds a different vision_msgs definition keeps it (no detections are built).
    """
    from msg_bridge.vision_msgs_defs import register

    if typestore is None:
        from rosbags.typesys import Stores, get_typestore

        key = -1
        if key not in _ROSBAGS_CACHE:
            store = get_typestore(Stores.ROS2_JAZZY)
            register(store)
            _ROSBAGS_CACHE[key] = MsgTypes("rosbags", store)
        return _ROSBAGS_CACHE[key]
    key = id(typestore)
    if key not in _ROSBAGS_CACHE or _ROSBAGS_CACHE[key].typestore is not typestore:
        register(typestore)
        _ROSBAGS_CACHE[key] = MsgTypes("rosbags", typestore)
    return _ROSBAGS_CACHE[key]
