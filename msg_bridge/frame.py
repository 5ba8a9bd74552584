"""Step 1 of a frame's path: the four synchronised input messages -> a checked :class:`spore_core.frame.Frame`.

Every check of the input contract is here, and each failure is one :class:`spore_core.refine.api.FrameError`
with a stable reason code (missing_*, bad_stamp, stamp_out_of_order, the image / camera-info / pose codes of
:mod:`msg_bridge.images`, :mod:`msg_bridge.camera_info` and :mod:`msg_bridge.poses`, size_mismatch, no_objects,
pose_count_mismatch, unknown_ids). Messages are read by attribute only: rclpy, ``rosbags`` and ``mcap_ros2``
messages alike.
"""
from __future__ import annotations

from typing import Any, Container

import numpy as np

from msg_bridge.camera_info import CameraInfoError, camera_info_to_K, validate_intrinsics
from msg_bridge.headers import stamp_to_ns
from msg_bridge.images import MAX_PIXELS, ImageError, image_to_depth, image_to_labels
from msg_bridge.poses import PoseError, pose_array_to_matrices
from spore_core.frame import Frame
from spore_core.refine.api import FrameError

#: builtin_interfaces/Time.sec is int32: a stamp must fit it for the outputs to be stampable
MAX_STAMP_NS = (2**31) * 1_000_000_000


def output_header(depth_msg: Any, info_msg: Any, mask_msg: Any, poses_msg: Any) -> Any:
    """The header the outputs copy: initial_poses', else that of any input present (so that a rejection can
    still be published); None without any message."""
    present = [m for m in (poses_msg, depth_msg, mask_msg, info_msg) if m is not None]
    return getattr(present[0], "header", None) if present else None


def checked_stamp_ns(header: Any, what: str) -> int:
    """Header stamp in ns, or a ``bad_stamp`` FrameError (nanosec outside [0, 1e9), negative or past 2^31 s)."""
    try:
        ns = stamp_to_ns(header.stamp)
    except (ValueError, TypeError, AttributeError) as err:
        raise FrameError("bad_stamp", f"{what} header stamp is unusable: {err}") from err
    if not 0 <= ns < MAX_STAMP_NS:
        raise FrameError("bad_stamp", f"{what} header stamp {ns} ns is outside [0, 2^31) seconds")
    return ns


def _require(depth_msg: Any, info_msg: Any, mask_msg: Any, poses_msg: Any) -> None:
    for msg, reason, what in ((depth_msg, "missing_depth", "depth image"),
                              (info_msg, "missing_camera_info", "camera info"),
                              (mask_msg, "missing_mask", "mask image"),
                              (poses_msg, "missing_poses", "initial_poses")):
        if msg is None:
            raise FrameError(reason, f"no {what} message for this frame")


def _decode_images(depth_msg: Any, info_msg: Any, mask_msg: Any, max_pixels: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(depth (H, W) metres, labels (H, W), K (3, 3)) checked against each other."""
    try:
        depth = image_to_depth(depth_msg, max_pixels)
        labels = image_to_labels(mask_msg, max_pixels)
        K, info_size = camera_info_to_K(info_msg)
    except (ImageError, CameraInfoError) as err:
        raise FrameError(err.code, str(err)) from err
    if depth.shape != labels.shape or depth.shape != info_size:
        raise FrameError(
            "size_mismatch",
            f"depth is {depth.shape[1]} x {depth.shape[0]}, mask is {labels.shape[1]} x {labels.shape[0]}, "
            f"camera_info is {info_size[1]} x {info_size[0]}",
        )
    try:
        validate_intrinsics(K, info_size, depth.shape)
    except CameraInfoError as err:
        raise FrameError(err.code, str(err)) from err
    return depth, labels, K


def mask_ids(labels: np.ndarray) -> np.ndarray:
    """(M,) ascending non-zero ids of a label image, int64."""
    ids = np.unique(labels)
    return ids[ids != 0].astype(np.int64)


def _check_ids(ids: np.ndarray, n_poses: int, known: Container[int]) -> None:
    """The mask ids against the pose count and the known ids."""
    if len(ids) == 0:
        raise FrameError("no_objects", f"mask has no object ids (initial_poses has {n_poses} poses)")
    if n_poses != len(ids):
        raise FrameError("pose_count_mismatch",
                         f"mask has {len(ids)} object ids {ids.tolist()} but initial_poses has {n_poses} poses")
    unknown = [int(i) for i in ids if int(i) not in known]
    if unknown:
        raise FrameError("unknown_ids", f"mask ids {unknown} are not in the object registry (known {list(known)})")


def frame_from_messages(depth_msg: Any, info_msg: Any, mask_msg: Any, poses_msg: Any, *, known_ids: Container[int],
                        max_pixels: int = MAX_PIXELS, not_before_ns: int | None = None) -> Frame:
    """Decode and check one synchronised input set.

    Args:
        depth_msg: sensor_msgs/Image 16UC1 (millimetres) or 32FC1 (metres); info_msg: sensor_msgs/CameraInfo;
        mask_msg: sensor_msgs/Image label image (pixel value = object id, 0 = background);
        poses_msg: geometry_msgs/PoseArray of camera-from-object poses, one per mask id in ascending id order.
        known_ids: the object ids the registry holds.
        max_pixels: largest accepted width x height of an image.
        not_before_ns: reject a depth stamp older than this (``stamp_out_of_order``); None = no check.
    Returns:
        The :class:`Frame` (depth metres, K, labels, ascending object ids, init poses (M, 4, 4) T_cam_obj).
    Raises:
        FrameError: the reason code and a message naming the inputs and numbers; ``stamp_ns`` / ``object_ids``
        set as far as they were decoded.
    """
    _require(depth_msg, info_msg, mask_msg, poses_msg)
    stamp_ns = checked_stamp_ns(depth_msg.header, "depth")
    ids = None
    try:
        checked_stamp_ns(poses_msg.header, "initial_poses")
        if not_before_ns is not None and stamp_ns < not_before_ns:
            raise FrameError("stamp_out_of_order",
                             f"depth stamp {stamp_ns} ns is older than the last processed {not_before_ns} ns")
        depth, labels, K = _decode_images(depth_msg, info_msg, mask_msg, max_pixels)
        ids = mask_ids(labels)
        _check_ids(ids, len(poses_msg.poses), known_ids)
        try:
            init = pose_array_to_matrices(poses_msg)
        except PoseError as err:
            raise FrameError(err.code, f"initial_poses: {err}") from err
    except FrameError as err:
        err.stamp_ns = stamp_ns
        if ids is not None:
            err.object_ids = ids
        raise
    return Frame(depth=depth, K=K, labels=labels, object_ids=ids, init_poses=init, stamp_ns=stamp_ns,
                 frame_id=str(depth_msg.header.frame_id), meta={"source": "ros"})
