"""``vision_msgs/Detection3DArray`` of the refined objects (the ``refined_detections`` output), as peers publish
it (the FoundationPose node): one detection per object with its class, score, pose and mesh bounding box.

vision_msgs has no wheel: rosbags stores get the types from :mod:`msg_bridge.vision_msgs_defs` (always
available); rclpy needs ``ros-jazzy-vision-msgs`` installed, so callers ask :func:`available` first.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from msg_bridge.poses import matrix_to_pose
from msg_bridge.types import MsgTypes
from msg_bridge.vision_msgs_defs import MSG_DEFINITIONS, registered

DETECTION3D_ARRAY = "vision_msgs/msg/Detection3DArray"
_BASE, _NAME = 1, 2  # rosbags Nodetype.BASE / NAME (compared by value, as in msg_bridge.types)


def available(types: MsgTypes, typename: str = DETECTION3D_ARRAY) -> bool:
    """Whether ``types`` can build ``typename``: for rclpy, whether its message package imports (vision_msgs is
    often missing); for rosbags, whether the store defines it and every type it contains, the vision_msgs ones
    as :mod:`msg_bridge.vision_msgs_defs` does (not, say, a bag's vision_msgs 3.x)."""
    if types.kind == "rclpy":
        try:
            types.cls(typename)
        except (ImportError, AttributeError, ValueError):
            return False
        return True
    if typename in MSG_DEFINITIONS and not registered(types.typestore):
        return False
    fielddefs = getattr(types.typestore, "fielddefs", {})
    todo, seen = [typename], set()
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        if name not in fielddefs or name not in types.typestore.types:
            return False
        for _, desc in fielddefs[name][1]:
            nodetype, spec = int(desc[0]), desc[1]
            if nodetype == _NAME:
                todo.append(spec)
            elif nodetype != _BASE and int(spec[0][0]) == _NAME:  # array / sequence of messages
                todo.append(spec[0][1])
    return True


def _rows(name: str, values: Any, m: int, width: int) -> np.ndarray:
    arr = np.asarray(values, dtype=np.float64)
    if arr.shape != (m, width) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite ({m}, {width}), got shape {arr.shape}")
    return arr


def detections_message(
    types: MsgTypes,
    header: Any,
    object_ids: Sequence[int],
    names: Sequence[str],
    T_cam_obj: np.ndarray,
    scores: np.ndarray | None,
    bbox_center_obj: np.ndarray,
    bbox_size: np.ndarray,
) -> Any:
    """``vision_msgs/Detection3DArray`` with one ``Detection3D`` per object, in the given order.

    Args:
        types: where the message classes come from (check :func:`available` first for rclpy).
        header: ``std_msgs/Header`` of the array and of every detection (the input header: camera frame).
        object_ids: (M,) object ids; each detection's ``id`` is ``str(object_id)``.
        names: (M,) class ids, ``results[0].hypothesis.class_id`` (the registry name, e.g.
            "002_master_chef_can", or ``str(id)`` for an id the registry does not know).
        T_cam_obj: (M, 4, 4) refined camera-from-object poses, metres: ``results[0].pose.pose`` (a
            PoseWithCovariance whose covariance is all zeros: no uncertainty is estimated).
        scores: (M,) rendering scores in [0, 1] (``results[0].hypothesis.score``), or None; a missing score
            (None, NaN) is published as 0.0, so 0.0 means "not scored" as much as "bad".
        bbox_center_obj: (M, 3) centre of the mesh's axis-aligned bounding box in the object frame, metres; the
            box's ``center`` is the refined pose composed with it (orientation = the object's).
        bbox_size: (M, 3) extents of that box along the object axes, metres (``bbox.size``; 0 when unknown).

    Raises:
        ValueError: lengths or shapes that do not match, non-finite values.
    """
    m = len(object_ids)
    if len(names) != m:
        raise ValueError(f"{len(names)} names for {m} objects")
    T = np.asarray(T_cam_obj, dtype=np.float64).reshape(-1, 4, 4) if m else np.zeros((0, 4, 4))
    if T.shape != (m, 4, 4):
        raise ValueError(f"T_cam_obj must be ({m}, 4, 4), got {np.shape(T_cam_obj)}")
    centres = _rows("bbox_center_obj", bbox_center_obj, m, 3) if m else np.zeros((0, 3))
    sizes = _rows("bbox_size", bbox_size, m, 3) if m else np.zeros((0, 3))
    s = np.full(m, np.nan) if scores is None else np.asarray(scores, dtype=np.float64).ravel()
    if s.shape != (m,):
        raise ValueError(f"scores must be ({m},), got {s.shape}")
    detections = []
    for i in range(m):
        T_box = T[i].copy()
        T_box[:3, 3] = T[i, :3, :3] @ centres[i] + T[i, :3, 3]
        hypothesis = types.new(
            "vision_msgs/msg/ObjectHypothesis", class_id=str(names[i]), score=0.0 if np.isnan(s[i]) else float(s[i])
        )
        pose = types.new(
            "geometry_msgs/msg/PoseWithCovariance",
            pose=matrix_to_pose(types, T[i]),
            covariance=types.float64_array(np.zeros(36)),
        )
        bbox = types.new(
            "vision_msgs/msg/BoundingBox3D",
            center=matrix_to_pose(types, T_box),
            size=types.new(
                "geometry_msgs/msg/Vector3", x=float(sizes[i, 0]), y=float(sizes[i, 1]), z=float(sizes[i, 2])
            ),
        )
        detections.append(
            types.new(
                "vision_msgs/msg/Detection3D",
                header=header,
                id=str(int(object_ids[i])),
                bbox=bbox,
                results=[types.new("vision_msgs/msg/ObjectHypothesisWithPose", hypothesis=hypothesis, pose=pose)],
            )
        )
    return types.new(DETECTION3D_ARRAY, header=header, detections=detections)
