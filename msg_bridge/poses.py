"""``geometry_msgs/PoseArray`` <-> (M, 4, 4) camera-from-object poses (metres), and ``tf2_msgs/TFMessage``.

Quaternions are ROS order (x, y, z, w). Slightly off-unit quaternions (|norm - 1| <= :data:`QUAT_NORM_TOL`,
as produced by float32 pipelines) are normalised; anything further off is an error rather than a silent
rescaling, because it usually means a wrong field order or garbage.
"""

from __future__ import annotations

import re
from typing import Any

import numpy as np

from msg_bridge.types import MsgTypes
from spore_core.geometry import make_pose, matrix_to_quaternion, quaternion_to_matrix
from spore_core.refiner_api import RejectReason

QUAT_NORM_TOL = 1e-3


class PoseError(ValueError):
    """A pose that cannot be used.

    Attributes:
        code: :class:`RejectReason` non_finite_pose (NaN/inf position or orientation) or bad_quaternion (zero
            or non-unit norm).
        index: index of the offending pose in the array.
    """

    def __init__(self, code: RejectReason, index: int, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.index = index


def pose_to_matrix(pose: Any, index: int = 0) -> np.ndarray:
    """``geometry_msgs/Pose`` -> (4, 4) float64; ``index`` only names the pose in errors."""
    t = np.array([pose.position.x, pose.position.y, pose.position.z], dtype=np.float64)
    q = np.array([pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w], dtype=np.float64)
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q))):
        raise PoseError(
            RejectReason.NON_FINITE_POSE, index, f"pose {index} has non-finite values: t={t.tolist()} q={q.tolist()}"
        )
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > QUAT_NORM_TOL:
        raise PoseError(
            RejectReason.BAD_QUATERNION,
            index,
            f"pose {index} quaternion {q.tolist()} has norm {norm:.6g}, expected 1 +- {QUAT_NORM_TOL}",
        )
    return make_pose(quaternion_to_matrix(q / norm), t)


def pose_array_to_matrices(msg: Any) -> np.ndarray:
    """PoseArray -> (M, 4, 4) float64 (M may be 0)."""
    poses = [pose_to_matrix(p, i) for i, p in enumerate(msg.poses)]
    return np.stack(poses) if poses else np.zeros((0, 4, 4))


def _check_poses(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.ndim == 2:
        T = T[None]
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"poses must be (M, 4, 4), got {T.shape}")
    if not np.all(np.isfinite(T)):
        bad = int(np.nonzero(~np.all(np.isfinite(T), axis=(1, 2)))[0][0])
        raise ValueError(f"pose {bad} has non-finite values")
    return T


def vector3(types: MsgTypes, xyz: Any) -> Any:
    """(3,) -> ``geometry_msgs/Vector3``."""
    x, y, z = (float(v) for v in xyz)
    return types.new("geometry_msgs/msg/Vector3", x=x, y=y, z=z)


def _quaternion(types: MsgTypes, R: np.ndarray) -> Any:
    """(3, 3) rotation -> ``geometry_msgs/Quaternion`` (x, y, z, w)."""
    q = matrix_to_quaternion(R)
    return types.new("geometry_msgs/msg/Quaternion", x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))


def matrix_to_pose(types: MsgTypes, T: np.ndarray) -> Any:
    """(4, 4) rigid transform -> ``geometry_msgs/Pose``."""
    T = _check_poses(T)[0]
    return types.new(
        "geometry_msgs/msg/Pose",
        position=types.new("geometry_msgs/msg/Point", x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
        orientation=_quaternion(types, T[:3, :3]),
    )


def matrices_to_pose_array(types: MsgTypes, T: np.ndarray, header: Any) -> Any:
    """(M, 4, 4) poses -> PoseArray with ``header`` (order preserved)."""
    T = _check_poses(T) if len(np.asarray(T)) else np.zeros((0, 4, 4))
    return types.new("geometry_msgs/msg/PoseArray", header=header, poses=[matrix_to_pose(types, t) for t in T])


def transforms_message(types: MsgTypes, header: Any, child_frame_ids: list[str], T_parent_child: np.ndarray) -> Any:
    """``tf2_msgs/TFMessage`` with one transform ``header.frame_id`` <- ``child_frame_ids[i]`` per (M, 4, 4) pose,
    each stamped with ``header``."""
    T = _check_poses(T_parent_child) if len(child_frame_ids) else np.zeros((0, 4, 4))
    if len(T) != len(child_frame_ids):
        raise ValueError(f"{len(child_frame_ids)} child frames for {len(T)} poses")
    transforms = [
        types.new(
            "geometry_msgs/msg/TransformStamped",
            header=header,
            child_frame_id=child,
            transform=types.new(
                "geometry_msgs/msg/Transform",
                translation=vector3(types, pose[:3, 3]),
                rotation=_quaternion(types, pose[:3, :3]),
            ),
        )
        for child, pose in zip(child_frame_ids, T)
    ]
    return types.new("tf2_msgs/msg/TFMessage", transforms=transforms)


def make_static_transform(types: MsgTypes, header: Any, child_frame_id: str, T_parent_child: np.ndarray) -> Any:
    """``tf2_msgs/TFMessage`` with one transform ``header.frame_id`` <- ``child_frame_id`` (for /tf_static)."""
    return transforms_message(types, header, [child_frame_id], T_parent_child)


def object_frame(class_name: str, obj_id: int) -> str:
    """The TF frame of an object: ``<class>_<id>`` (``002_master_chef_can_1001``), characters other than letters,
    digits, ``_``, ``-`` and ``.`` in the class replaced by ``_``."""
    return f"{re.sub(r'[^A-Za-z0-9_.-]', '_', str(class_name))[:64]}_{int(obj_id)}"
