"""Middleware-free refinement pipeline: the one path of a frame, shared by the node and ``spore replay`` / ``eval``.

    messages --FrameStage.decode--> Frame --FrameStage.before_refine--> RefineStep (frame, backend)
             --spore_core.refine.frame_refine.refine_frame--> FrameResult --FrameStage.after_refine--> FrameResult
             --msg_bridge.outputs.OutputBuilder--> messages (msg_bridge.contract topics)

:class:`RefinePipeline` holds what the steps share across frames (its stage, the last stamp for the out-of-order
check, the marker cache, counters). The stage (:mod:`spore_ros.stages`) decodes the input set and decides how
its frame is refined: as decoded, by the pipeline's backend (tracking off), or composed from the tracks
(:mod:`spore_core.tracking`, tracking on). :meth:`RefinePipeline.process` never raises: a bad frame
becomes a :class:`PipelineResult` with ``ok=False``, a stable machine-readable ``reason`` and a human
``detail``; the next good frame is processed normally.

Rejection reasons are the stable codes of :class:`spore_core.refiner_api.RejectReason`. Per-object problems (an
id the registry does not know, too little depth, a backend failing on an object) are not rejections: those
objects keep their initial pose, flagged (``spore_core.refine.frame_refine.FLAGS``), and the others are refined.

No rclpy import here (nor in anything this module imports at load time).
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

import numpy as np

from msg_bridge.contract import NODE_NAME
from msg_bridge.frame import MAX_OBJECTS, output_header
from msg_bridge.images import MAX_PIXELS
from msg_bridge.markers import MAX_TRIANGLES
from msg_bridge.outputs import INIT_OUTSIDE_MASK, MARKER_MODES, MIN_INIT_IN_MASK, OutputBuilder
from msg_bridge.types import MsgTypes
from spore_core.frame import Frame
from spore_core.objects.registry import ObjectRegistry
from spore_core.refine.backends import SporeSettings, load_backend_settings, make_backend
from spore_core.refine.frame_refine import FrameResult, refine_frame
from spore_core.refiner_api import FrameError, Refiner, RefineResult, RejectReason
from spore_core.tracking.state import TrackingParams
from spore_ros.stages import make_stage

log = logging.getLogger("spore_ros.pipeline")


@dataclass
class PipelineParams:
    """Pipeline settings (the node's parameters ``limits.*`` and ``outputs.*``, see :func:`make_pipeline`).

    Attributes:
        min_mask_pixels: an object whose mask has fewer pixels with valid depth is passed through unrefined
            and flagged ``tiny_mask`` (not a frame rejection).
        max_pixels: largest accepted width x height of an input image (guards against corrupt headers).
        max_objects: most object ids accepted in one mask (``too_many_objects`` beyond).
        reject_out_of_order: reject a frame whose depth stamp is older than the last accepted one
            (call :meth:`RefinePipeline.reset` on a clock jump, e.g. a looped bag).
        evaluate_plausibility: classify the returned poses (plane fit + contacts) when the backend did not.
        marker_mode: "mesh" (TRIANGLE_LIST), "points" (POINTS of the surface samples) or "none".
        max_marker_triangles: mesh markers are decimated to at most this many triangles per object.
        marker_points: surface points per object in "points" mode.
        publish_plane: build the supporting-plane marker when a plausible plane is known.
        tf: which objects get a transform on /tf: "refined", "plausible" or "none"
            (:class:`msg_bridge.outputs.OutputBuilder`).
        min_init_in_mask: below this share of its model projected inside its own mask, an object's initial
            pose is reported ``init_outside_mask`` (a warning on its diagnostics).
        node_name: name of the node's own diagnostic status.
        tracking: tracking settings (``tracking.*``), None = tracking off. With tracking on, a frame without
            initial_poses (and without a mask) is refined from the last poses (:mod:`spore_core.tracking`, the
            pipeline's stage: :class:`spore_ros.stages.MessageTrackingStage`).
    """

    min_mask_pixels: int = 50
    max_pixels: int = MAX_PIXELS
    max_objects: int = MAX_OBJECTS
    reject_out_of_order: bool = True
    evaluate_plausibility: bool = True
    marker_mode: str = "mesh"
    max_marker_triangles: int = MAX_TRIANGLES
    marker_points: int = 512
    publish_plane: bool = True
    tf: str = "refined"
    min_init_in_mask: float = MIN_INIT_IN_MASK
    node_name: str = NODE_NAME
    tracking: TrackingParams | None = None

    def __post_init__(self) -> None:
        if int(self.min_mask_pixels) < 0:
            raise ValueError(f"min_mask_pixels must be >= 0, got {self.min_mask_pixels}")
        if int(self.max_pixels) < 1:
            raise ValueError(f"max_pixels must be >= 1, got {self.max_pixels}")
        if self.marker_mode not in MARKER_MODES:
            raise ValueError(f"marker_mode must be one of {MARKER_MODES}, got {self.marker_mode!r}")
        if int(self.max_marker_triangles) < 1 or int(self.marker_points) < 1:
            raise ValueError("max_marker_triangles and marker_points must be >= 1")

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> PipelineParams:
        """Build from a flat dict; an unknown key raises ValueError naming it."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise ValueError(f"unknown pipeline parameter(s) {unknown}; known: {sorted(names)}")
        return cls(**values)


@dataclass
class PipelineStats:
    """Counters over the pipeline's lifetime.

    Attributes:
        frames_in, frames_ok: frames processed and refined.
        rejected: reason -> frames rejected.
        objects_refined, objects_passed_through: objects of refined frames.
        passed_through: flag (``FLAGS``) -> objects passed through for it.
        warnings: warning code (``init_outside_mask``, ``distortion_ignored``) -> objects / frames it concerned.
    """

    frames_in: int = 0
    frames_ok: int = 0
    rejected: Counter = field(default_factory=Counter)
    objects_refined: int = 0
    objects_passed_through: int = 0
    passed_through: Counter = field(default_factory=Counter)
    warnings: Counter = field(default_factory=Counter)

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for k in ("rejected", "passed_through", "warnings"):
            d[k] = dict(getattr(self, k))
        return d

    def values(self) -> dict[str, int]:
        """The non-zero per-flag and per-warning counts as diagnostics values (``passed_through.<flag>``,
        ``warnings.<code>``)."""
        out = {f"passed_through.{k}": n for k, n in sorted(self.passed_through.items()) if n}
        out.update({f"warnings.{k}": n for k, n in sorted(self.warnings.items()) if n})
        return out


@dataclass
class PipelineResult:
    """Outcome of one :meth:`RefinePipeline.process` call.

    Attributes:
        ok: True when the frame was refined (possibly with some objects passed through).
        reason: None when ok, else its :class:`RejectReason`.
        detail: human message naming the numbers / topics involved ("" when ok and nothing to say).
        frame: the decoded :class:`Frame` (all objects), None when rejected before decoding completed.
        stamp_ns: depth header stamp in nanoseconds (0 when unknown).
        header: the input poses header (any message flavour), to copy onto the outputs.
        object_ids: (M,) ids from the mask, ascending (empty when unknown).
        timings_ms: stage -> milliseconds ("decode", "refine", "plausibility", "total").
        backend: the backend's name.
        track_states: (M,) tracking state of each object (:data:`spore_core.tracking.state.TRACK_STATES`), None
            with tracking off.
        frame_result: the core step's :class:`FrameResult` when the frame was refined, else None; ``result``,
            ``per_object_flags``, ``plausibility`` and ``plane`` are views of it.
    """

    ok: bool
    reason: str | None = None
    detail: str = ""
    frame: Frame | None = None
    stamp_ns: int = 0
    header: Any = None
    object_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    timings_ms: dict[str, float] = field(default_factory=dict)
    source: Any = field(default=None, repr=False)  # the RefinePipeline that made it (for build_outputs)
    backend: str = "?"
    frame_result: FrameResult | None = field(default=None, repr=False)
    track_states: list[str] | None = None

    @property
    def result(self) -> RefineResult | None:
        """The merged :class:`RefineResult` (all objects, ``frame.object_ids`` order), None unless refined."""
        return None if self.frame_result is None else self.frame_result.result

    @property
    def per_object_flags(self) -> list[str]:
        """(M,) "" (refined) or the flag (``spore_core.refine.frame_refine.FLAGS``) of each object; [] unless
        refined."""
        return [] if self.frame_result is None else self.frame_result.flags

    @property
    def plausibility(self) -> list[Any] | None:
        """Per-object plausibility records of the returned poses, or None."""
        return None if self.frame_result is None else self.frame_result.result.plausibility

    @property
    def plane(self) -> np.ndarray | None:
        """(4,) ``[n, d]`` supporting plane when a plausible one is known, else None."""
        return None if self.frame_result is None else self.frame_result.result.plane


class RefinePipeline:
    """Check and decode one synchronised input set, refine it with a backend, build the output messages."""

    def __init__(
        self,
        registry: ObjectRegistry,
        refiner: Refiner,
        params: PipelineParams | None = None,
        tracking_refiner: Refiner | None = None,
    ) -> None:
        self.registry = registry
        self.params = params or PipelineParams()
        self.stats = PipelineStats()
        #: decodes each input set and decides how its frame is refined (:mod:`spore_ros.stages`); tracking on, it
        #: holds the tracks and ``tracking_refiner``, the backend of frames without detections (default: ``refiner``)
        self.stage = make_stage(
            registry,
            refiner,
            self.params.tracking,
            tracking_refiner,
            min_mask_pixels=self.params.min_mask_pixels,
            warn=self._warn_once,
        )
        self._last_stamp_ns: int | None = None
        self.outputs = self._output_builder()

    def _output_builder(self) -> OutputBuilder:
        p = self.params
        return OutputBuilder(
            self.registry,
            node_name=p.node_name,
            marker_mode=p.marker_mode,
            max_marker_triangles=p.max_marker_triangles,
            marker_points=p.marker_points,
            publish_plane=p.publish_plane,
            min_init_in_mask=p.min_init_in_mask,
            tf_mode=p.tf,
        )

    def set_params(self, params: PipelineParams) -> None:
        """Refine the next frame with ``params``: the limits, the tracking thresholds (tracking itself cannot be
        switched here: the stage and its backends stay), the output settings (the output builder is made again
        when one changed, its marker geometry cache with it). Call between frames."""
        if (params.tracking is None) != (self.params.tracking is None):
            raise ValueError("tracking cannot be switched on or off in a running pipeline")
        old, self.params = self.params, params
        self.stage.retune(params.tracking, params.min_mask_pixels)
        builder = ("node_name", "marker_mode", "max_marker_triangles", "marker_points", "publish_plane")
        if any(getattr(old, k) != getattr(params, k) for k in (*builder, "min_init_in_mask", "tf")):
            self.outputs = self._output_builder()

    @property
    def refiner(self) -> Refiner:
        """The backend of frames with detections (its stage's)."""
        return self.stage.refiner

    @refiner.setter
    def refiner(self, refiner: Refiner) -> None:
        self.stage.refiner = refiner

    def reset(self) -> None:
        """Forget the last stamp and the tracks (call on a clock jump backwards, e.g. a looped bag)."""
        self._last_stamp_ns = None
        self.stage.reset()

    def process(
        self,
        depth_msg: Any,
        info_msg: Any,
        mask_msg: Any,
        poses_msg: Any,
        late_mask: Any = None,
        late_poses: Any = None,
    ) -> PipelineResult:
        """Refine one frame: Image (16UC1/32FC1), CameraInfo, label Image, PoseArray (mask-id order). Never raises.

        Tracking on, ``late_mask`` / ``late_poses`` are a detection of an earlier frame that came after that frame
        was tracked (:meth:`spore_core.tracking.stage.TrackingStage.late_detection`); one that does not decode is
        counted as ``warnings.late_detection_<reason>`` and the frame refined without it."""
        t0 = time.perf_counter()
        self.stats.frames_in += 1
        res = PipelineResult(
            ok=False,
            source=self,
            backend=str(getattr(self.refiner, "name", "?")),
            header=output_header(depth_msg, info_msg, mask_msg, poses_msg),
        )
        try:
            self._refine(res, depth_msg, info_msg, mask_msg, poses_msg, (late_mask, late_poses))
            res.ok = True
        except FrameError as rej:
            res.reason, res.detail = rej.reason, rej.detail
            res.stamp_ns = res.stamp_ns or rej.stamp_ns
            res.object_ids = rej.object_ids if len(rej.object_ids) else res.object_ids
        except Exception as err:  # a bug of ours must not take the node down either
            log.exception("pipeline internal error")
            res.reason, res.detail = RejectReason.INTERNAL_ERROR, f"{type(err).__name__}: {err}"
        res.timings_ms["total"] = (time.perf_counter() - t0) * 1000.0
        self._count(res)
        return res

    def _refine(
        self,
        res: PipelineResult,
        depth_msg: Any,
        info_msg: Any,
        mask_msg: Any,
        poses_msg: Any,
        late: tuple[Any, Any] = (None, None),
    ) -> None:
        t = time.perf_counter()
        not_before = self._last_stamp_ns if self.params.reject_out_of_order else None
        kw = dict(max_pixels=self.params.max_pixels, max_objects=self.params.max_objects, not_before_ns=not_before)
        frame = self.stage.decode(depth_msg, info_msg, mask_msg, poses_msg, late, **kw)
        step = self.stage.before_refine(frame)
        frame = step.frame
        res.frame, res.stamp_ns, res.object_ids = frame, frame.stamp_ns, frame.object_ids
        res.timings_ms["decode"] = (time.perf_counter() - t) * 1000.0
        fr = refine_frame(
            frame,
            step.backend,
            self.registry,
            min_mask_pixels=self.params.min_mask_pixels,
            evaluate_plausibility=self.params.evaluate_plausibility or step.plausibility,
            unjudged=step.unjudged,
        )
        res.frame_result = fr
        res.timings_ms.update(fr.timings_ms)
        res.track_states = self.stage.after_refine(step, fr, res.timings_ms)

    def _count(self, res: PipelineResult) -> None:
        if res.ok:
            self.stats.frames_ok += 1
            self._last_stamp_ns = res.stamp_ns
            refined = sum(f == "" for f in res.per_object_flags)
            self.stats.objects_refined += refined
            self.stats.objects_passed_through += len(res.per_object_flags) - refined
            self.stats.passed_through.update(f for f in res.per_object_flags if f)
            self._count_warnings(res)
        else:
            self.stats.rejected[res.reason] += 1
            log.warning("frame %d rejected: %s: %s", res.stamp_ns, res.reason, res.detail)

    def _count_warnings(self, res: PipelineResult) -> None:
        """Input that is used but looks wrong: counted, and logged once per kind (the counters go on)."""
        frac = res.frame_result.init_in_mask
        outside = [int(i) for i, f in zip(res.object_ids, frac) if f < self.params.min_init_in_mask]
        if outside:
            self._warn_once(
                INIT_OUTSIDE_MASK,
                len(outside),
                f"frame {res.stamp_ns}: initial poses of ids {outside[:8]} put less than "
                f"{self.params.min_init_in_mask:.0%} of their model inside their own mask "
                "(poses in the wrong order, or far off?)",
            )
        if "distortion" in res.frame.meta:
            d = res.frame.meta["distortion"]
            self._warn_once(
                "distortion_ignored",
                1,
                f"camera_info has non-zero distortion {d[:5].tolist()}: the "
                "refiner uses the pinhole K only (rectified depth expected)",
            )

    def _warn_once(self, code: str, n: int, text: str) -> None:
        if not self.stats.warnings[code]:
            log.warning("%s (counted as warnings.%s from now on, logged once)", text, code)
        self.stats.warnings[code] += n

    # ----------------------------------------------------------------- output
    def build_outputs(self, res: PipelineResult, types: MsgTypes) -> dict[str, Any]:
        """Output messages of ``res``: topic (:mod:`msg_bridge.contract`) -> message.

        An ok result gives refined_poses (same header and order as the input poses), /diagnostics,
        refined_markers (unless marker_mode is "none") and plane (when known and enabled); a rejected one
        only /diagnostics with an ERROR node status naming the reason (when a header is known).
        """
        if res.header is None:
            return {}
        node_values = {
            "backend": res.backend,
            "frames_in": self.stats.frames_in,
            "frames_ok": self.stats.frames_ok,
            "rejected": sum(self.stats.rejected.values()),
            **{f"ms_{k}": f"{v:.1f}" for k, v in res.timings_ms.items()},
            **self.stats.values(),
            **self.stage.values(res.track_states),
        }
        fr = _frame_result(res)
        if fr is None:
            return self.outputs.rejection(types, res.header, str(res.reason), res.detail, node_values)
        return self.outputs.refined(types, res.header, fr, node_values, res.track_states)


def _frame_result(res: PipelineResult) -> FrameResult | None:
    """The core step's result of an ok PipelineResult, None for a rejection."""
    return res.frame_result if res.ok else None


def build_outputs(res: PipelineResult, types: MsgTypes) -> dict[str, Any]:
    """Output messages of ``res`` (see :meth:`RefinePipeline.build_outputs`) built by the pipeline that made it."""
    if res.source is None:
        raise ValueError("this PipelineResult was not produced by RefinePipeline.process")
    return res.source.build_outputs(res, types)


def backend_settings(p: Any) -> Any:
    """Typed settings of the backend node parameters ``p`` select: its section of ``refiner.backend_config``,
    with the node's ``refiner.weights`` for the learned backends (when set).

    Raises:
        BackendError: the settings file cannot be read or holds unknown / invalid settings (named).
    """
    from spore_ros.params import resolve_file

    settings = load_backend_settings(resolve_file(p.backend_config, "refiner.backend_config"))[p.backend]
    if p.weights and isinstance(settings, SporeSettings):
        settings = replace(settings, weights=p.weights)
    return settings


#: the spore_icp polish between detections, on top of ``tracking.polish_iterations`` at the finest threshold stage:
#: the start is the last frame's pose moved by the scene's motion, a few millimetres off, so the targets take the
#: observed-normal image the scoring computes anyway instead of a radius search, and 512 visible-source points do
#: (bench/tracking.py: ADD AUC within 0.1 of the search and 1024 points, at 0.7 of the tracked frame's polish time);
#: the targets take every 2nd pixel row and column (the 4 mm voxels stay filled) and the observed normals a box 16
#: pixels around the masks, which are rendered at the start poses (README, "Tracking between detections"); the
#: plausibility classifies 512 model samples per object instead of 1024 (half its k-d tree queries; the same loss
#: flags on the tracking bench; its diagnostics' counts are then over 512 samples); the tracking bench's target
#: without outlier removal and with neighbour normals of the source, as measured (bench/results/tracking.json)
TRACKING_POLISH = {
    "polish_target_normals": "image",
    "polish_max_source_points": 512,
    "polish_target_stride": 2,
    "normals_margin_px": 16,
    "plausibility_points": 512,
    "polish_outlier_nb": 0,
    "polish_source_normals": "knn",
}


def _tracking_backend(p: Any, registry: ObjectRegistry) -> Refiner:
    """The backend of frames without detections: ``tracking.backend`` ('' = ``refiner.backend``) with
    ``tracking.iterations`` (the policy's steps, 0 = none; ICP's for icp, where 0 = its own; -1 = the backend's
    own) and ``tracking.polish_iterations`` (0 = its own) where it has those settings; a ``spore_icp`` polish with
    its own iteration count runs the finest threshold stage only, with :data:`TRACKING_POLISH`."""
    name = p.tracking_backend or p.backend
    settings = backend_settings(replace(p, backend=name))
    has = {f.name for f in fields(getattr(settings, "refine", None) or settings)} if name != "init" else set()
    learned = isinstance(settings, SporeSettings)
    overrides = {}
    if "iterations" in has and p.tracking_iterations >= (0 if learned else 1):
        overrides["iterations"] = p.tracking_iterations
    if "polish_iterations" in has and p.tracking_polish_iterations > 0:
        overrides["polish_iterations"] = p.tracking_polish_iterations
    if name == "spore_icp" and "polish_iterations" in overrides:  # a pose from the last frame: the finest stage only
        overrides.update(polish_schedule=settings.refine.polish_schedule[-1:], **TRACKING_POLISH)
    return make_backend(name, registry, device=p.device, settings=settings, **overrides)


def make_pipeline(
    p: Any, node_name: str, *, registry: ObjectRegistry | None = None, backend: Refiner | None = None
) -> RefinePipeline:
    """The pipeline of node parameters ``p`` (:class:`spore_ros.params.NodeParams`): the one way the node, its
    worker process and the tools build it. ``registry`` / ``backend`` given replace the ones ``p`` names.

    Raises:
        ValueError: the object registry cannot be loaded; BackendError: the backend cannot be made.
    """
    if registry is None:
        from spore_core.objects.model_io import load_registry
        from spore_ros.params import resolve_registry

        registry = load_registry(resolve_registry(p.registry))
    if backend is None:
        backend = make_backend(
            p.backend, registry, device=p.device, settings=backend_settings(p), hypotheses=p.hypotheses
        )
    tracking = getattr(p, "tracking", None)
    tracking_backend = None if tracking is None else _tracking_backend(p, registry)
    return RefinePipeline(registry, backend, pipeline_params(p, node_name), tracking_refiner=tracking_backend)


def pipeline_params(p: Any, node_name: str) -> PipelineParams:
    """The :class:`PipelineParams` of node parameters ``p`` (``limits.*``, ``outputs.*``, the tracking thresholds):
    what :func:`make_pipeline` builds with, and what a running pipeline takes again (:meth:`RefinePipeline.set_params`)
    when a dynamic parameter changes."""
    return PipelineParams(
        max_pixels=p.max_pixels,
        min_mask_pixels=p.min_mask_pixels,
        max_objects=p.max_objects,
        min_init_in_mask=p.min_init_in_mask,
        marker_mode=p.marker_mode,
        publish_plane=p.publish_plane,
        tf=p.tf,
        node_name=node_name,
        tracking=getattr(p, "tracking", None),
    )
