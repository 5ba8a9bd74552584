"""The stage of :class:`spore_ros.pipeline.RefinePipeline`: how one synchronised input set becomes the frame to
refine, and what becomes of the result. The pipeline calls its :class:`FrameStage` at fixed points:

    messages --decode--> Frame --before_refine--> RefineStep --refine_frame--> FrameResult --after_refine--> states

- :class:`DetectionStage` (tracking off): every input set carries its detection (mask + initial_poses); its frame
  is refined as decoded, by the pipeline's backend.
- :class:`MessageTrackingStage` (tracking on): :class:`spore_core.tracking.stage.TrackingStage` fed with messages:
  a set without initial_poses is an observation, and a late detection's mask + initial_poses that come with a set
  are decoded and handed to it, also when the set itself is rejected (against the newest observation kept).

No rclpy import here (nor in anything this module imports at load time).
"""

from __future__ import annotations

from typing import Any, Protocol

from msg_bridge.frame import detection_from_messages, frame_from_messages, observation_from_messages
from spore_core.frame import Frame
from spore_core.objects.registry import ObjectRegistry
from spore_core.refine.frame_refine import FrameResult
from spore_core.refine.step import RefineStep
from spore_core.refiner_api import FrameError, Refiner
from spore_core.tracking.stage import TrackingStage, Warn
from spore_core.tracking.state import TrackingParams


class FrameStage(Protocol):
    """What the pipeline calls around the backend, once per input set, in this order.

    ``decode`` raises :class:`FrameError` for a set that cannot be refined, ``before_refine`` for a frame with
    nothing to refine; ``limits`` are the decoding limits of :func:`msg_bridge.frame.frame_from_messages`
    (``max_pixels``, ``max_objects``, ``not_before_ns``).
    """

    refiner: Refiner  # the backend of frames with detections

    def decode(
        self, depth_msg: Any, info_msg: Any, mask_msg: Any, poses_msg: Any, late: tuple[Any, Any], **limits: Any
    ) -> Frame: ...

    def before_refine(self, frame: Frame) -> RefineStep: ...

    def after_refine(self, step: RefineStep, fr: FrameResult, timings_ms: dict[str, float]) -> list[str] | None: ...

    def values(self, states: list[str] | None) -> dict[str, int]: ...

    def reset(self) -> None: ...

    def retune(self, tracking: TrackingParams | None, min_mask_pixels: int) -> None: ...


class DetectionStage:
    """Each input set with its own detection: decoded with its mask and initial_poses (or detections: classes
    named as ``registry`` names them), refined by ``refiner``."""

    def __init__(self, refiner: Refiner, registry: ObjectRegistry) -> None:
        self.refiner = refiner
        self.registry = registry

    def decode(
        self, depth_msg: Any, info_msg: Any, mask_msg: Any, poses_msg: Any, late: tuple[Any, Any], **limits: Any
    ) -> Frame:
        """The set's frame (:func:`msg_bridge.frame.frame_from_messages`); ``late`` is not used."""
        return frame_from_messages(
            depth_msg, info_msg, mask_msg, poses_msg, resolve_class=self.registry.resolve_class, **limits
        )

    def before_refine(self, frame: Frame) -> RefineStep:
        """``frame`` as it is, by :attr:`refiner`."""
        return RefineStep(frame, self.refiner)

    def after_refine(self, step: RefineStep, fr: FrameResult, timings_ms: dict[str, float]) -> None:
        """Nothing: the result is the backend's; no states."""

    def values(self, states: list[str] | None) -> dict[str, int]:
        """No node status values of its own."""
        return {}

    def reset(self) -> None:
        """Nothing kept between sets."""

    def retune(self, tracking: TrackingParams | None, min_mask_pixels: int) -> None:
        """Nothing to tune: no tracks (``min_mask_pixels`` is the pipeline's own)."""


class MessageTrackingStage(TrackingStage):
    """:class:`spore_core.tracking.stage.TrackingStage` decoding its input sets and late detections."""

    def retune(self, tracking: TrackingParams | None, min_mask_pixels: int) -> None:
        """Judge the next frame's tracks by ``tracking`` (thresholds; the tracks stay) and refine late detections
        with ``min_mask_pixels``."""
        if tracking is not None:
            self.params = self.tracker.params = tracking
        self.min_mask_pixels = min_mask_pixels

    def decode(
        self, depth_msg: Any, info_msg: Any, mask_msg: Any, poses_msg: Any, late: tuple[Any, Any], **limits: Any
    ) -> Frame:
        """The set's frame: an observation (:func:`msg_bridge.frame.observation_from_messages`: no detections)
        without ``poses_msg``, else as :class:`DetectionStage`. ``late`` (mask, initial_poses) is a detection of an
        earlier frame, handed over with this frame (:meth:`late_detection`), or with the newest one kept when this
        set is rejected; one that does not decode is reported as ``late_detection_<reason>``."""
        try:
            if poses_msg is None:
                frame = observation_from_messages(depth_msg, info_msg, mask_msg, **limits)
            else:
                frame = frame_from_messages(
                    depth_msg, info_msg, mask_msg, poses_msg, resolve_class=self.registry.resolve_class, **limits
                )
        except FrameError as err:
            if late[1] is not None and self.recent:  # a detection is not lost with an unrelated bad frame
                self._late_messages(*late, self.recent[-1], limits)
            elif late[1] is not None:
                self.warn(
                    "late_detection_frame_rejected",
                    1,
                    f"late detection ignored: the frame it came "
                    f"with was rejected ({err.reason}) and no earlier frame is kept",
                )
            raise
        if late[1] is not None:
            self._late_messages(*late, frame, limits)
        return frame

    def _late_messages(self, mask_msg: Any, poses_msg: Any, now: Frame, limits: dict[str, Any]) -> None:
        """Decode a late detection in ``now``'s camera frame and hand it over; one that does not decode is
        reported."""
        try:
            stamp_ns, labels, ids, poses, class_ids = detection_from_messages(
                mask_msg,
                poses_msg,
                now.frame_id,
                max_pixels=limits["max_pixels"],
                max_objects=limits["max_objects"],
                resolve_class=self.registry.resolve_class,
            )
        except FrameError as err:
            self.warn(
                f"late_detection_{err.reason}",
                1,
                f"frame {now.stamp_ns}: late detection ignored: {err.reason}: {err.detail}",
            )
            return
        self.late_detection(now, stamp_ns, labels, ids, poses, class_ids)


def make_stage(
    registry: ObjectRegistry,
    refiner: Refiner,
    tracking: TrackingParams | None,
    tracking_refiner: Refiner | None = None,
    *,
    min_mask_pixels: int,
    warn: Warn,
) -> FrameStage:
    """The stage of a pipeline: :class:`DetectionStage` with ``tracking`` None, else :class:`MessageTrackingStage`
    (``tracking_refiner``: the backend of frames without detections, default ``refiner``; ``min_mask_pixels`` and
    ``warn`` as :class:`spore_core.tracking.stage.TrackingStage`'s)."""
    if tracking is None:
        return DetectionStage(refiner, registry)
    return MessageTrackingStage(
        registry, tracking, refiner, tracking_refiner, min_mask_pixels=min_mask_pixels, warn=warn
    )
