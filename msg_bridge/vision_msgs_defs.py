"""The ``vision_msgs`` 4.x message definitions the node publishes, for ``rosbags`` typestores.

``vision_msgs`` has no wheel (a ROS install has ``ros-jazzy-vision-msgs``), and rosbags' bundled stores do not
carry it, so the ``.msg`` texts below are those of the vision_msgs 4.1 ROS 2 package
(https://github.com/ros-perception/vision_msgs, ``vision_msgs/msg/``, Apache-2.0), comments included. Only the
types ``vision_msgs/msg/Detection3DArray`` needs are here; everything else they use (``std_msgs/Header``,
``geometry_msgs/Pose``, ``PoseWithCovariance``, ``Vector3``) is in every ROS 2 store.

:func:`register` adds them to a typestore (:func:`msg_bridge.types.rosbags_types` does so for every store it
hands out), after which ``typestore.generate_msgdef(name, ros_version=2)`` gives the ``ros2msg`` schema text that
bags carry and ``mcap_ros2`` / Foxglove parse.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

#: vision_msgs 4.1 version these texts are copied from
VISION_MSGS_VERSION = "4.1"

OBJECT_HYPOTHESIS_MSG = """\
# An object hypothesis that contains no pose information.
# If you would like to define an array of ObjectHypothesis messages,
#   please see the Classification message type.

# The unique ID of the object class. To get additional information about
#   this ID, such as its human-readable class name, listeners should perform a
#   lookup in a metadata database. See vision_msgs/VisionInfo.msg for more detail.
string class_id

# The probability or confidence value of the detected object. By convention,
#   this value should lie in the range [0-1].
float64 score
"""

OBJECT_HYPOTHESIS_WITH_POSE_MSG = """\
# An object hypothesis that contains pose information.
# If you would like to define an array of ObjectHypothesisWithPose messages,
#   please see the Detection2D or Detection3D message types.

# The object hypothesis (ID and score).
ObjectHypothesis hypothesis

# The 6D pose of the object hypothesis. This pose should be
#   defined as the pose of some fixed reference point on the object, such as
#   the geometric center of the bounding box, the center of mass of the
#   object or the origin of a reference mesh of the object.
# Note that this pose is not stamped; frame information can be defined by
#   parent messages.
# Also note that different classes predicted for the same input data may have
#   different predicted 6D poses.
geometry_msgs/PoseWithCovariance pose
"""

BOUNDING_BOX_3D_MSG = """\
# A 3D bounding box that can be positioned and rotated about its center (6 DOF)
# Dimensions of this box are in meters, and as such, it may be migrated to
#   another package, such as geometry_msgs, in the future.

# The 3D position and orientation of the bounding box center
geometry_msgs/Pose center

# The total size of the bounding box, in meters, surrounding the object's center
#   pose.
geometry_msgs/Vector3 size
"""

DETECTION_3D_MSG = """\
# Defines a 3D detection result.
#
# This extends a basic 3D classification by including the pose of the
# detected object.

std_msgs/Header header

# Class probabilities. Does not have to include hypotheses for all possible
#   object ids, the scores for any ids not listed are assumed to be 0.
ObjectHypothesisWithPose[] results

# 3D bounding box surrounding the object.
BoundingBox3D bbox

# ID used for consistency across multiple detection messages. Detections
# of the same object in different detection messages should have the same id.
# This field may be empty.
string id

# Source data that generated this classification are not a part of the message.
# If you need to access them, use an exact or approximate time synchronizer in
# your code, as this message's header should match the header of the source
# data.
"""

DETECTION_3D_ARRAY_MSG = """\
# A list of 3D detections, for a multi-object 3D detector.

std_msgs/Header header

# A list of the detected proposals. A multi-proposal detector might generate
#   this list with many candidate detections generated from a single input.
Detection3D[] detections
"""

#: message type -> its ``.msg`` text (vision_msgs 4.1), dependencies first
MSG_DEFINITIONS: dict[str, str] = {
    "vision_msgs/msg/ObjectHypothesis": OBJECT_HYPOTHESIS_MSG,
    "vision_msgs/msg/ObjectHypothesisWithPose": OBJECT_HYPOTHESIS_WITH_POSE_MSG,
    "vision_msgs/msg/BoundingBox3D": BOUNDING_BOX_3D_MSG,
    "vision_msgs/msg/Detection3D": DETECTION_3D_MSG,
    "vision_msgs/msg/Detection3DArray": DETECTION_3D_ARRAY_MSG,
}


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
