"""The interface every refinement backend (init pass-through, ICP, the learned SporeAgent policy) implements.

The ROS node, the bag replay, the benchmark and the evaluation all call a backend through :class:`Refiner`,
so that a backend can be swapped by a parameter (``refiner.backend: spore | icp``).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from spore_core.frame import Frame
from spore_core.objects.registry import ObjectRegistry


@dataclass
class RefineResult:
    """What a backend returns for one frame; arrays follow ``frame.object_ids`` order.

    Attributes:
        poses: (M, 4, 4) refined camera-from-object poses, metres.
        chosen_iteration: (M,) int iteration whose pose was returned (0 = the initial pose).
        scores: (M,) rendering-based score of the returned pose in [0, 1], or None when not scored.
        iteration_scores: (T+1, M) score per iteration (row 0 = initial pose), or None.
        plausibility: per-object plausibility records (``spore_core.assessment.plausibility.ObjectPlausibility``)
            of the returned poses, or None when not evaluated.
        refined_mask: (M,) bool, False for objects passed through unrefined (e.g. too few observed points).
        notes: (M,) str, why an object was passed through ("" when refined).
        timings_ms: stage -> milliseconds for this frame.
        plane: (4,) camera-frame supporting plane ``[n, d]`` (n . p_cam + d = 0, n up, metres) the backend used,
            or None.
        hypothesis: (M,) int index of the chosen starting hypothesis per object (0 = the initial pose) when
            several were refined (:mod:`spore_core.refine.hypotheses`), else None.
    """

    poses: np.ndarray
    chosen_iteration: np.ndarray
    scores: np.ndarray | None = None
    iteration_scores: np.ndarray | None = None
    plausibility: list[Any] | None = None
    refined_mask: np.ndarray | None = None
    notes: list[str] = field(default_factory=list)
    timings_ms: dict[str, float] = field(default_factory=dict)
    plane: np.ndarray | None = None
    hypothesis: np.ndarray | None = None


class RejectReason(enum.StrEnum):
    """Why a frame was rejected: the stable code on ``/diagnostics`` (``rejected.<reason>``,
    ``last_rejection.reason``), in the logs and in ``spore replay`` / ``eval`` outputs. The value is the code; the
    ``description`` says what it means (docs/ros_interface.md lists them)."""

    description: str

    def __new__(cls, code: str, description: str) -> RejectReason:
        member = str.__new__(cls, code)
        member._value_ = code
        member.description = description
        return member

    # the input checks (msg_bridge.frame), in the order a frame meets them
    MISSING_DEPTH = "missing_depth", "no depth image message for this frame"
    MISSING_CAMERA_INFO = (
        "missing_camera_info",
        "no camera_info received yet for the depth's frame_id (sync.camera_info: latest), or none within the slop "
        "(stamp)",
    )
    MISSING_MASK = "missing_mask", "no mask image message for this frame"
    MISSING_POSES = "missing_poses", "no initial_poses message for this frame"
    BAD_STAMP = "bad_stamp", "a header stamp that is unusable: nanosec outside [0, 1e9), negative or past 2^31 s"
    BAD_FRAME_ID = (
        "bad_frame_id",
        "a header frame_id longer than 64 characters (the outputs copy it; a cut one would name another frame)",
    )
    BAD_ENCODING = "bad_encoding", "unsupported image encoding"
    BAD_DATA_LENGTH = "bad_data_length", "image data length is not step x height, or step is too small"
    EMPTY_IMAGE = "empty_image", "an image of zero width or height"
    TOO_MANY_PIXELS = (
        "too_many_pixels",
        "an image over limits.max_pixels (corrupt headers cannot make the node allocate)",
    )
    SIZE_MISMATCH = "size_mismatch", "depth, mask and camera_info sizes differ"
    BAD_INTRINSICS = (
        "bad_intrinsics",
        "unusable K: non-finite, skew, last row not 0 0 1, fx / fy outside [1, 1e7] px, principal point outside the "
        "image",
    )
    POSE_COUNT_MISMATCH = "pose_count_mismatch", "mask ids and pose count differ (the detail names both and the ids)"
    BAD_QUATERNION = "bad_quaternion", "a quaternion of zero or non-unit norm"
    NON_FINITE_POSE = "non_finite_pose", "NaN or inf in a position or orientation"
    STAMP_OUT_OF_ORDER = (
        "stamp_out_of_order",
        "a depth stamp not newer than the last frame used, however far back (a single frame; a run of them is "
        "stamp_reset): outputs never go back in time",
    )
    FRAME_MISMATCH = (
        "frame_mismatch",
        "initial_poses or camera_info carry another frame_id than the depth image (an empty one is accepted)",
    )
    NO_OBJECTS = "no_objects", "tracking on: no initial poses yet and nothing tracked"
    BAD_DETECTION = (
        "bad_detection",
        "a detection without a usable id (an integer instance id, the mask label, below 32768, once per frame) or "
        "without a result",
    )
    TOO_MANY_OBJECTS = "too_many_objects", "more mask ids than limits.max_objects (the detail lists the first few)"
    # the pipeline and the node
    INTERNAL_ERROR = "internal_error", "the node failed on this frame (a bug); the next frame is processed normally"
    STALE = "stale", "the depth image was older than sync.max_input_age_s on arrival"
    FUTURE_STAMP = (
        "future_stamp",
        "the depth image was stamped more than sync.max_future_s ahead of the node clock on arrival (a clock off, "
        "or a bad stamp); kept out of the latency figures",
    )
    UNSYNCHRONISED = (
        "unsynchronised",
        "the depth image left the synchroniser unmatched for another reason (the detail names the missing inputs)",
    )
    DUPLICATE_STAMP = "duplicate_stamp", "a second depth image with the same stamp replaced the first"
    STAMP_RESET = (
        "stamp_reset",
        "queued when the stamps jumped back (looped replay): the synchroniser buffers were cleared",
    )
    REPLACED = "replaced", "a newer complete frame replaced this one while the worker was busy (keep-latest)"
    WORKER_DIED = "worker_died", "the worker process died with this frame in it; it is respawned"
    TIMEOUT = (
        "timeout",
        "the worker process was still refining this frame after refiner.frame_timeout_s: killed and respawned",
    )
    INACTIVE = (
        "inactive",
        "the managed node was deactivated while this frame was waiting or being refined: dropped, nothing published",
    )


class FrameError(ValueError):
    """A frame that cannot be refined: ``reason`` is its :class:`RejectReason`, the message (``detail``) names the
    numbers and inputs involved.

    ``stamp_ns`` (depth stamp, 0 when not known yet) and ``object_ids`` (mask ids, empty when not decoded yet)
    say how far decoding got, for the rejection's report."""

    def __init__(
        self, reason: RejectReason, detail: str, *, stamp_ns: int = 0, object_ids: np.ndarray | None = None
    ) -> None:
        super().__init__(detail)
        self.reason = RejectReason(reason)
        self.detail = detail
        self.stamp_ns = int(stamp_ns)
        self.object_ids = np.zeros(0, dtype=np.int64) if object_ids is None else object_ids


class Refiner(Protocol):
    """A refinement backend."""

    name: str

    def refine(self, frame: Frame, registry: ObjectRegistry) -> RefineResult:
        """Refine ``frame.init_poses`` of all objects in ``frame`` together."""
        ...


class InitRefiner:
    """Pass-through backend: returns the initial poses (the "init" row of every table)."""

    name = "init"

    def refine(self, frame: Frame, registry: ObjectRegistry) -> RefineResult:
        m = len(frame.object_ids)
        return RefineResult(
            poses=np.array(frame.init_poses, dtype=np.float64, copy=True),
            chosen_iteration=np.zeros(m, dtype=np.int64),
            refined_mask=np.zeros(m, dtype=bool),
            notes=["init backend"] * m,
        )
