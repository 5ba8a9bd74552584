"""The ``vision_msgs`` 4.x message definitions the node publishes, for ``rosbags`` typestores.

``vision_msgs`` has no wheel (a ROS install has ``ros-jazzy-vision-msgs``; ``make install`` builds it into the
venv otherwise), and rosbags' bundled stores do not carry it. The definitions are the ``.msg`` files of
:mod:`msg_bridge.interfaces` (vision_msgs 4.1, all 16 messages), the same files the venv's build uses, so bags and
the rclpy messages share one definition and one type hash. Everything else they use (``std_msgs/Header``,
``geometry_msgs/Pose``, ``PoseWithCovariance``, ``Vector3``) is in every ROS 2 store.

:func:`register` adds them to a typestore (:func:`msg_bridge.types.rosbags_types` does so for every store it
hands out), after which ``typestore.generate_msgdef(name, ros_version=2)`` gives the ``ros2msg`` schema text that
bags carry and ``mcap_ros2`` / Foxglove parse.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

from msg_bridge.interfaces import PACKAGES, msg_definitions

#: vision_msgs version of the definitions
VISION_MSGS_VERSION = PACKAGES["vision_msgs"].version.rsplit(".", 1)[0]

#: message type -> its ``.msg`` text (vision_msgs 4.1), read from ``msg_bridge/interfaces/vision_msgs/msg``
MSG_DEFINITIONS: dict[str, str] = msg_definitions("vision_msgs")


def parsed_definitions() -> dict[str, Any]:
    """message type -> rosbags parse tree (``(constants, fields)``) of every type in :data:`MSG_DEFINITIONS`."""
    return dict(_parsed())


@lru_cache(maxsize=1)
def _parsed() -> dict[str, Any]:
    from rosbags.typesys import get_types_from_msg

    types: dict[str, Any] = {}
    for name, text in MSG_DEFINITIONS.items():
        types.update(get_types_from_msg(text, name))
    return types


def register(typestore: Any) -> bool:
    """Add the vision_msgs types to a rosbags ``typestore`` (idempotent); False, and the store left as it is,
    when it already holds a *different* definition of one of them (e.g. a bag's own vision_msgs 3.x)."""
    from rosbags.typesys import TypesysError

    try:
        typestore.register(parsed_definitions())
    except TypesysError:
        return False
    return True


def registered(typestore: Any) -> bool:
    """Whether ``typestore`` holds every type of :data:`MSG_DEFINITIONS` with exactly these definitions."""
    fielddefs = getattr(typestore, "fielddefs", {})
    wanted = parsed_definitions()
    return all(name in fielddefs and _same(fielddefs[name], wanted[name]) for name in wanted)


def _same(have: Any, want: Any) -> bool:
    """Parse trees equal up to rosbags' enum / tuple spelling (field names and types)."""
    return _plain(have) == _plain(want)


def _plain(node: Any) -> Any:
    if isinstance(node, (list, tuple)):
        return tuple(_plain(n) for n in node)
    return int(node) if hasattr(node, "value") and isinstance(node.value, int) else node
