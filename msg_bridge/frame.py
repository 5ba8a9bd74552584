"""Step 1 of a frame's path: the four synchronised input messages -> a checked :class:`spore_core.frame.Frame`.

Every check of the input contract is here, and each failure is one :class:`spore_core.refiner_api.FrameError`
with a stable :class:`spore_core.refiner_api.RejectReason` (missing_*, bad_stamp, bad_frame_id, stamp_out_of_order,
frame_mismatch, the image / camera-info / pose codes of :mod:`msg_bridge.images`, :mod:`msg_bridge.camera_info`
and :mod:`msg_bridge.poses`, size_mismatch, too_many_objects, pose_count_mismatch, bad_detection). Ids the object
registry does not know are not a rejection: the refinement passes those objects through, flagged. Mask values in
the clutter range (:data:`spore_core.frame.CLUTTER_LABEL_BASE` to ``CLUTTER_LABEL_MAX``, 32768..65535) are
observed clutter, objects without an initial pose: they take no pose, are not object ids and count against no
limit. Every message text derived from the input is bounded (:func:`ids_text`). Messages are read by attribute
only: rclpy, ``rosbags`` and ``mcap_ros2`` messages alike.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from msg_bridge.camera_info import CameraInfoError, camera_info_to_K, validate_intrinsics
from msg_bridge.detections import Detections, detections_to_instances
from msg_bridge.headers import MAX_FRAME_ID_CHARS, stamp_to_ns
from msg_bridge.images import MAX_PIXELS, ImageError, image_to_depth, image_to_labels
from msg_bridge.poses import PoseError, pose_array_to_matrices
from spore_core.frame import CLUTTER_LABEL_BASE, Frame, label_ids
from spore_core.refiner_api import FrameError, RejectReason
from spore_core.text import bounded

#: builtin_interfaces/Time.sec is int32: a stamp must fit it for the outputs to be stampable
MAX_STAMP_NS = (2**31) * 1_000_000_000
#: most objects accepted in one frame: a label image can hold millions of ids (a 32SC1 mask of noise), and every
#: object costs a refinement and a diagnostics status; YCB-Video scenes hold at most 9, BOP scenes a few dozen
MAX_OBJECTS = 64
#: ids listed by name in a message before "... (N in all)"
IDS_SHOWN = 8


def ids_text(ids: Any, shown: int = IDS_SHOWN) -> str:
    """``[1, 5, 7]``, or ``[1, 5, ..., 9] (16777215 ids)`` for long lists: bounded whatever the input."""
    flat = np.asarray(ids).ravel()
    if len(flat) <= shown:
        return str([int(i) for i in flat])
    return f"[{', '.join(str(int(i)) for i in flat[:shown])}, ...] ({len(flat)} ids)"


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
        raise FrameError(RejectReason.BAD_STAMP, f"{what} header stamp is unusable: {err}") from err
    if not 0 <= ns < MAX_STAMP_NS:
        raise FrameError(RejectReason.BAD_STAMP, f"{what} header stamp {ns} ns is outside [0, 2^31) seconds")
    return ns


#: (reason, what) of a missing input, in the order depth, camera_info, mask, initial_poses
_MISSING = (
    (RejectReason.MISSING_DEPTH, "depth image"),
    (RejectReason.MISSING_CAMERA_INFO, "camera info"),
    (RejectReason.MISSING_MASK, "mask image"),
    (RejectReason.MISSING_POSES, "initial_poses"),
)


#: the inputs as messages name them, in the order depth, camera_info, mask, initial_poses
_INPUT_NAMES = ("depth", "camera_info", "mask", "initial_poses")


def _require(*msgs: Any, first: int = 0) -> None:
    """FrameError for the first of ``msgs`` (depth, camera_info[, mask, initial_poses], from the ``first``-th of
    those on) that is None."""
    for msg, (reason, what) in zip(msgs, _MISSING[first:]):
        if msg is None:
            raise FrameError(reason, f"no {what} message for this frame")


def _frame_meta(info_msg: Any) -> dict[str, Any]:
    """The Frame's ``meta``: the source, and the camera's distortion coefficients when any is non-zero."""
    meta: dict[str, Any] = {"source": "ros"}
    dist = distortion_of(info_msg)
    if np.any(dist != 0):
        meta["distortion"] = dist
    return meta


def _decode_images(
    depth_msg: Any, info_msg: Any, mask_msg: Any, max_pixels: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(depth (H, W) metres, labels (H, W), K (3, 3)) checked against each other; no mask -> labels all 0."""
    try:
        depth = image_to_depth(depth_msg, max_pixels)
        labels = image_to_labels(mask_msg, max_pixels) if mask_msg is not None else np.zeros(depth.shape, np.int32)
        K, info_size = camera_info_to_K(info_msg)
    except (ImageError, CameraInfoError) as err:
        raise FrameError(err.code, str(err)) from err
    if depth.shape != labels.shape or depth.shape != info_size:
        raise FrameError(
            RejectReason.SIZE_MISMATCH,
            f"depth is {depth.shape[1]} x {depth.shape[0]}, mask is {labels.shape[1]} x {labels.shape[0]}, "
            f"camera_info is {info_size[1]} x {info_size[0]}",
        )
    try:
        validate_intrinsics(K, info_size, depth.shape)
    except CameraInfoError as err:
        raise FrameError(err.code, str(err)) from err
    return depth, labels, K


#: (M,) ascending object ids of a label image, clutter left out (:func:`spore_core.frame.label_ids`)
mask_ids = label_ids


def _check_ids(ids: np.ndarray, n_poses: int, max_objects: int) -> None:
    """The mask ids against the object limit and the pose count (no ids and no poses: a frame of no objects)."""
    _check_object_limit(ids, max_objects)
    if n_poses != len(ids):
        raise FrameError(
            RejectReason.POSE_COUNT_MISMATCH,
            f"mask has {len(ids)} object ids {ids_text(ids)} but initial_poses has {n_poses} poses",
        )


def _check_object_limit(ids: np.ndarray, max_objects: int) -> None:
    if len(ids) > max_objects:
        raise FrameError(
            RejectReason.TOO_MANY_OBJECTS,
            f"mask has {len(ids)} object ids {ids_text(ids)}, more than limits.max_objects {max_objects}",
        )


def _check_frame_id_lengths(*named: tuple[Any, str]) -> None:
    """``bad_frame_id`` for the first message of ``named`` ((message or None, what) pairs) whose header frame_id is
    longer than :data:`msg_bridge.headers.MAX_FRAME_ID_CHARS`: the outputs copy it."""
    for msg, what in named:
        frame_id = "" if msg is None else str(msg.header.frame_id)
        if len(frame_id) > MAX_FRAME_ID_CHARS:
            raise FrameError(
                RejectReason.BAD_FRAME_ID,
                f"{what} frame_id {bounded(frame_id, MAX_FRAME_ID_CHARS)!r} is {len(frame_id)} characters long, more "
                f"than {MAX_FRAME_ID_CHARS}",
            )


def _check_frame_ids(depth_frame: str, *others: tuple[Any, str]) -> None:
    """The messages of ``others`` ((message, what) pairs: camera_info, initial_poses) must be in the depth image's
    frame ``depth_frame`` (an empty frame_id is accepted): poses in another frame would be refined as camera-frame
    values and published under the wrong label."""
    for msg, what in others:
        other = str(msg.header.frame_id)
        if other and depth_frame and other != depth_frame:
            raise FrameError(
                RejectReason.FRAME_MISMATCH,
                f"{what} frame_id {bounded(other, MAX_FRAME_ID_CHARS)!r} differs from the depth image's "
                f"{bounded(depth_frame, MAX_FRAME_ID_CHARS)!r}",
            )


def distortion_of(info_msg: Any) -> np.ndarray:
    """The CameraInfo's distortion coefficients (D,) float64 (may be empty); the refiner uses the pinhole K only."""
    try:
        return np.asarray(list(info_msg.d), dtype=np.float64)
    except (TypeError, ValueError):
        return np.zeros(0)


def _check_not_before(stamp_ns: int, not_before_ns: int | None) -> None:
    """FrameError ``stamp_out_of_order`` when the depth stamp is older than the last processed frame's."""
    if not_before_ns is not None and stamp_ns < not_before_ns:
        raise FrameError(
            RejectReason.STAMP_OUT_OF_ORDER,
            f"depth stamp {stamp_ns} ns is older than the last processed {not_before_ns} ns",
        )


def is_detections(msg: Any) -> bool:
    """Whether an initial-poses message is a ``vision_msgs/Detection3DArray`` (else a ``geometry_msgs/PoseArray``)."""
    return hasattr(msg, "detections")


def _instances_frame(labels: np.ndarray, det: Detections) -> tuple[np.ndarray, dict[str, Any]]:
    """The labels of a detections frame (mask labels without a detection turned into clutter of no known id) and
    the Frame fields of its instances."""
    extra = np.setdiff1d(mask_ids(labels), det.instance_ids)
    if len(extra):
        labels = labels.astype(np.int32, copy=True) if labels.dtype.itemsize < 4 else labels.copy()
        labels[np.isin(labels, extra)] = CLUTTER_LABEL_BASE
    fields = dict(
        object_ids=det.instance_ids,
        init_poses=det.poses,
        class_ids=det.class_ids,
        init_alternatives=det.alternatives,
    )
    return labels, fields


def frame_from_messages(
    depth_msg: Any,
    info_msg: Any,
    mask_msg: Any,
    poses_msg: Any,
    *,
    max_pixels: int = MAX_PIXELS,
    max_objects: int = MAX_OBJECTS,
    not_before_ns: int | None = None,
    resolve_class: Callable[[str], int | None] | None = None,
) -> Frame:
    """Decode and check one synchronised input set.

    Args:
        depth_msg: sensor_msgs/Image 16UC1 (millimetres) or 32FC1 (metres); info_msg: sensor_msgs/CameraInfo;
        mask_msg: sensor_msgs/Image label image (pixel value = object id, 0 = background, 32768..65535 =
            clutter: :data:`spore_core.frame.CLUTTER_LABEL_BASE`);
        poses_msg: geometry_msgs/PoseArray of camera-from-object poses, one per mask (object) id in ascending id
            order, clutter taking none; or vision_msgs/Detection3DArray (:func:`is_detections`), one detection per
            instance (``id`` its mask label; class and pose from its results: :func:`detections_to_instances`);
            an instance without mask pixels is an object with no depth (passed through), a mask label without a
            detection observed clutter.
        max_pixels: largest accepted width x height of an image.
        max_objects: most object ids accepted in the mask.
        not_before_ns: reject a depth stamp older than this (``stamp_out_of_order``); None = no check.
        resolve_class: a detection's ``class_id`` -> registry id or None (e.g.
            :meth:`spore_core.objects.registry.ObjectRegistry.resolve_class`); None: numbers only.
    Returns:
        The :class:`Frame` (depth metres, K, labels, ascending object ids, init poses (M, 4, 4) T_cam_obj; from
        detections also ``class_ids``, ``init_alternatives`` and ``meta`` ``class_names`` / ``detection_scores``
        by instance id). No object at all (an empty mask and no poses) is a frame with none;
        ``meta["distortion"]`` holds non-zero distortion coefficients the pinhole model ignores.
    Raises:
        FrameError: the reason code and a message naming the inputs and numbers; ``stamp_ns`` / ``object_ids``
        set as far as they were decoded.
    """
    _require(depth_msg, info_msg, mask_msg, poses_msg)
    stamp_ns = checked_stamp_ns(depth_msg.header, "depth")
    ids = None
    try:
        checked_stamp_ns(poses_msg.header, "initial_poses")
        _check_frame_id_lengths(*zip((depth_msg, info_msg, mask_msg, poses_msg), _INPUT_NAMES))
        _check_frame_ids(str(depth_msg.header.frame_id), (info_msg, "camera_info"), (poses_msg, "initial_poses"))
        _check_not_before(stamp_ns, not_before_ns)
        depth, labels, K = _decode_images(depth_msg, info_msg, mask_msg, max_pixels)
        meta = _frame_meta(info_msg)
        if is_detections(poses_msg):
            det = detections_to_instances(poses_msg, resolve_class or _numeric_class, max_objects)
            ids = det.instance_ids
            labels, objects = _instances_frame(labels, det)
            meta.update(
                class_names=dict(zip(ids.tolist(), det.class_names)),
                detection_scores=dict(zip(ids.tolist(), det.scores.tolist())),
            )
        else:
            ids = mask_ids(labels)
            _check_ids(ids, len(poses_msg.poses), max_objects)
            objects = dict(object_ids=ids, init_poses=_pose_array(poses_msg))
    except FrameError as err:
        err.stamp_ns = stamp_ns
        if ids is not None:
            err.object_ids = ids
        raise
    return Frame(
        depth=depth,
        K=K,
        labels=labels,
        stamp_ns=stamp_ns,
        frame_id=str(depth_msg.header.frame_id),
        meta=meta,
        **objects,
    )


def _numeric_class(class_id: str) -> int | None:
    text = class_id.strip()
    return int(text) if text.isdigit() and len(text) <= 6 else None


def _pose_array(poses_msg: Any) -> np.ndarray:
    """(M, 4, 4) poses of an initial_poses PoseArray; a pose error is a FrameError with its code."""
    try:
        return pose_array_to_matrices(poses_msg)
    except PoseError as err:
        raise FrameError(err.code, f"initial_poses: {err}") from err


def observation_from_messages(
    depth_msg: Any,
    info_msg: Any,
    mask_msg: Any = None,
    *,
    max_pixels: int = MAX_PIXELS,
    max_objects: int = MAX_OBJECTS,
    not_before_ns: int | None = None,
) -> Frame:
    """Decode a tracking frame without initial poses (``tracking.enabled``): depth and camera_info, the mask when
    one came (else labels all 0), checked as :func:`frame_from_messages` checks them.

    Returns:
        A :class:`Frame` with no objects (``object_ids`` (0,), ``init_poses`` (0, 4, 4)): the tracker
        (:meth:`spore_core.tracking.tracker.Tracker.compose`) adds its tracks.
    Raises:
        FrameError: missing_depth, missing_camera_info, bad_stamp, bad_frame_id, stamp_out_of_order, frame_mismatch,
        the image and camera-info codes, size_mismatch, too_many_objects.
    """
    _require(depth_msg, info_msg)
    stamp_ns = checked_stamp_ns(depth_msg.header, "depth")
    try:
        if mask_msg is not None:
            checked_stamp_ns(mask_msg.header, "mask")
        _check_frame_id_lengths(*zip((depth_msg, info_msg, mask_msg), _INPUT_NAMES))
        _check_frame_ids(str(depth_msg.header.frame_id), (info_msg, "camera_info"))
        _check_not_before(stamp_ns, not_before_ns)
        depth, labels, K = _decode_images(depth_msg, info_msg, mask_msg, max_pixels)
        _check_object_limit(mask_ids(labels), max_objects)
    except FrameError as err:
        err.stamp_ns = stamp_ns
        raise
    return Frame(
        depth=depth,
        K=K,
        labels=labels,
        object_ids=np.zeros(0, np.int64),
        init_poses=np.zeros((0, 4, 4)),
        stamp_ns=stamp_ns,
        frame_id=str(depth_msg.header.frame_id),
        meta=_frame_meta(info_msg),
    )


def detection_from_messages(
    mask_msg: Any,
    poses_msg: Any,
    frame_id: str = "",
    *,
    max_pixels: int = MAX_PIXELS,
    max_objects: int = MAX_OBJECTS,
    resolve_class: Callable[[str], int | None] | None = None,
) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """Decode a detection without its depth frame (a late one, ``tracking.enabled``): the mask's ids and the
    poses, checked as :func:`frame_from_messages` checks them (``frame_id``: the depth frame's, "" = any);
    ``poses_msg`` a PoseArray or a Detection3DArray (classes named by ``resolve_class``, as there).

    Returns:
        (stamp_ns of initial_poses, labels (H, W), ids (M,) ascending, poses (M, 4, 4) T_cam_obj, class ids (M,)
        of the instances of a Detection3DArray (-1: unknown) or None); a Detection3DArray's mask labels without a
        detection become clutter.
    Raises:
        FrameError: missing_mask, missing_poses, bad_stamp, bad_frame_id, frame_mismatch, the image codes,
        too_many_objects, pose_count_mismatch, bad_detection and the pose codes.
    """
    _require(mask_msg, poses_msg, first=2)
    stamp_ns = checked_stamp_ns(poses_msg.header, "initial_poses")
    checked_stamp_ns(mask_msg.header, "mask")
    try:
        _check_frame_id_lengths((mask_msg, "mask"), (poses_msg, "initial_poses"))
        _check_frame_ids(frame_id, (poses_msg, "initial_poses"))
        labels = image_to_labels(mask_msg, max_pixels)
        if is_detections(poses_msg):
            det = detections_to_instances(poses_msg, resolve_class or _numeric_class, max_objects)
            labels, _ = _instances_frame(labels, det)
            return stamp_ns, labels, det.instance_ids, det.poses, det.class_ids
        ids = mask_ids(labels)
        _check_ids(ids, len(poses_msg.poses), max_objects)
        return stamp_ns, labels, ids, pose_array_to_matrices(poses_msg), None
    except ImageError as err:
        raise FrameError(err.code, str(err), stamp_ns=stamp_ns) from err
    except PoseError as err:
        raise FrameError(err.code, f"initial_poses: {err}", stamp_ns=stamp_ns) from err
    except FrameError as err:
        err.stamp_ns = stamp_ns
        raise
