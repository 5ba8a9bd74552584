"""``vision_msgs/Detection3DArray`` both ways: the ``detections`` input (:func:`detections_to_instances`: instance
ids, classes, scores and starting poses) and the ``refined_detections`` output (:func:`detections_message`), as peers
publish it (the FoundationPose node): one detection per object with its class, score, pose and mesh bounding box.

vision_msgs has no wheel: rosbags stores get the types from :mod:`msg_bridge.vision_msgs_defs` (always
available); rclpy needs the package, ``ros-jazzy-vision-msgs`` or the venv's build (``make install``:
:mod:`msg_bridge.interfaces.build`), so callers ask :func:`available` first.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from msg_bridge.poses import PoseError, matrix_to_pose, pose_to_matrix, vector3
from msg_bridge.types import MsgTypes
from msg_bridge.vision_msgs_defs import MSG_DEFINITIONS, registered
from spore_core.frame import CLUTTER_LABEL_BASE
from spore_core.refine.hypotheses import MAX_HYPOTHESES
from spore_core.refiner_api import FrameError, RejectReason
from spore_core.text import bounded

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
            size=vector3(types, sizes[i]),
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


@dataclass(frozen=True)
class Detections:
    """The objects of a ``vision_msgs/Detection3DArray`` input, ascending by instance id.

    Attributes:
        instance_ids: (M,) int64 instance ids (``Detection3D.id``, the object's label in the mask).
        class_ids: (M,) int64 registry id of each instance's class, -1 for a class the registry does not know.
        class_names: (M,) the ``class_id`` strings as sent.
        scores: (M,) the detector's score of each instance's chosen result.
        poses: (M, 4, 4) camera-from-object pose of each instance's best-scoring result, metres.
        alternatives: (M, J, 4, 4) the poses of its further results of the same class, best first, NaN where an
            instance has fewer; None when no instance has any.
    """

    instance_ids: np.ndarray
    class_ids: np.ndarray
    class_names: tuple[str, ...]
    scores: np.ndarray
    poses: np.ndarray
    alternatives: np.ndarray | None


def _instance_id(detection: Any, index: int) -> int:
    text = str(detection.id).strip()
    if not (text.isdigit() and 0 < int(text) < CLUTTER_LABEL_BASE):
        raise FrameError(
            RejectReason.BAD_DETECTION,
            f"detection {index} has id {bounded(text, 32)!r}: expected its integer label in the mask, "
            f"1..{CLUTTER_LABEL_BASE - 1}",
        )
    return int(text)


def _ranked_results(detection: Any, index: int) -> list[tuple[str, float, np.ndarray]]:
    """(class_id, score, pose (4, 4)) of a detection's results, best score first (ties keep their order)."""
    out = []
    for j, result in enumerate(detection.results):
        try:
            T = pose_to_matrix(result.pose.pose, j)
        except PoseError as err:
            raise FrameError(err.code, f"detection {index} result {j}: {err}") from err
        score = float(result.hypothesis.score)
        out.append((str(result.hypothesis.class_id), score if np.isfinite(score) else 0.0, T))
    if not out:
        raise FrameError(RejectReason.BAD_DETECTION, f"detection {index} (id {detection.id}) has no results")
    return sorted(out, key=lambda r: -r[1])


def detections_to_instances(
    msg: Any, resolve_class: Callable[[str], int | None], max_objects: int, max_alternatives: int = MAX_HYPOTHESES - 1
) -> Detections:
    """Decode a ``vision_msgs/Detection3DArray`` input: one object per ``Detection3D`` (``id`` = its mask label),
    its class and pose from its best-scoring result; further results of that class are alternatives (at most
    ``max_alternatives``); ``resolve_class`` maps a ``class_id`` string to a registry id (None: unknown).

    Raises:
        FrameError: bad_detection (an id that is not a mask label, a repeated id, no results), too_many_objects,
        the pose codes of :mod:`msg_bridge.poses`.
    """
    detections = list(msg.detections)
    if len(detections) > max_objects:
        raise FrameError(
            RejectReason.TOO_MANY_OBJECTS,
            f"{len(detections)} detections, more than limits.max_objects {max_objects}",
        )
    rows = []
    for i, d in enumerate(detections):
        inst = _instance_id(d, i)
        ranked = _ranked_results(d, i)
        name = ranked[0][0]
        alts = [T for c, _, T in ranked[1:] if c == name][:max_alternatives]
        rows.append((inst, name, ranked[0][1], ranked[0][2], alts))
    rows.sort(key=lambda r: r[0])
    ids = np.array([r[0] for r in rows], dtype=np.int64)
    repeated = ids[1:][ids[1:] == ids[:-1]]
    if len(repeated):
        raise FrameError(RejectReason.BAD_DETECTION, f"detection id {int(repeated[0])} is given more than once")
    width = max((len(r[4]) for r in rows), default=0)
    alternatives = None
    if width:
        alternatives = np.full((len(rows), width, 4, 4), np.nan)
        for i, r in enumerate(rows):
            if r[4]:
                alternatives[i, : len(r[4])] = np.stack(r[4])
    classes = [resolve_class(r[1]) for r in rows]
    return Detections(
        instance_ids=ids,
        class_ids=np.array([-1 if c is None else c for c in classes], dtype=np.int64),
        class_names=tuple(r[1] for r in rows),
        scores=np.array([r[2] for r in rows], dtype=np.float64),
        poses=np.stack([r[3] for r in rows]) if rows else np.zeros((0, 4, 4)),
        alternatives=alternatives,
    )
