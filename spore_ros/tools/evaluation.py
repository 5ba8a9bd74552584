"""Evaluate refiners on recorded bags: accuracy (YCB-Video toolbox AUC, BOP AR), AD recalls, plausibility, latency.

Every frame of the bags goes through :class:`spore_ros.pipeline.RefinePipeline` once per method, exactly as
the node would process it; "init" (the bag's initial poses, through the same pipeline) is always a method so
that the refiner is compared with its input. Accuracy needs ``/ground_truth_poses`` in the bag; frames without
them count as such and only enter latency and plausibility.

Numbers (all percent except latency):
- ``add_auc`` / ``ad_auc`` / ``adi_auc``: mean over object classes of the VOCap AUC up to 10 cm (YCB-Video
  tables; AD uses ADI for ids 13, 16, 19, 20, 21), and the same pooled over objects under ``pooled``;
  ``per_class`` the per-class values.
- ``ad_recall_01d`` / ``005d`` / ``002d``: share with AD below 10 / 5 / 2 % of the diameter.
- ``ar_mssd`` / ``ar_mspd``: BOP 2019 average recall of MSSD (thresholds 0.05..0.50 of the diameter) and MSPD
  (5..50 px at 640 px image width), mean over object classes; pooled over objects (BOP's own averaging) under
  ``pooled``, and per class. VSD is not reported (it needs a rendering of every estimate at full resolution).
- ``plausibility``: share of objects whose returned pose is physically plausible among those with a known
  status (a plane was found), and the count per status.
- ``latency_ms``: the pipeline's total per frame (decode, refine, plausibility) and the refine stage alone.

Objects without an initial pose (clutter in the masks, :data:`spore_core.frame.CLUTTER_LABEL_BASE`: a detector's
misses kept by ``spore convert``) are not refined and have no ground-truth pose in the bag, so they are not
scored (not a refinement failure); the report counts them (``objects_without_init``).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from msg_bridge.contract import NODE_NAME
from spore_core.distributed import RayTarget, map_units
from spore_core.frame import Frame
from spore_core.metrics import YCBV_AD_SYMMETRIC_IDS, PoseErrors, pose_errors
from spore_core.objects.registry import ObjectModel

#: fields of an eval report (eval.json) that measure wall-clock time: they differ between any two runs
TIMING_KEYS = frozenset({"latency_ms", "wall_s"})


def without_timings(report: Any) -> Any:
    """``report`` (nested dicts and lists, as eval.json) without its :data:`TIMING_KEYS` fields: what must be equal
    between a serial and a ``--ray`` run."""
    if isinstance(report, dict):
        return {k: without_timings(v) for k, v in report.items() if k not in TIMING_KEYS}
    if isinstance(report, list):
        return [without_timings(v) for v in report]
    return report


METHOD_INIT = "init"


@dataclass
class ImageResult:
    """One method's poses of one image, a BOP results CSV's rows (``eval_report.write_results_csv``).

    Attributes:
        scene_id, im_id: the image's BOP ids (:func:`bop_image_ids`).
        object_ids: (M,) ids; poses: (M, 4, 4) returned camera-from-object poses, metres.
        scores: (M,) rendering score of each pose, 1 where the backend gave none.
        time_s: the pipeline's time for the image, seconds.
    """

    scene_id: int
    im_id: int
    object_ids: np.ndarray
    poses: np.ndarray
    scores: np.ndarray
    time_s: float


def bop_image_ids(meta: Mapping[str, str], bag_index: int, frame_index: int) -> tuple[int, int]:
    """(scene_id, im_id) of a bag frame in a BOP results CSV.

    Args:
        meta: the frame's ``spore.frame`` record (``BagFrame.meta``): its "scene_id" and "image_id" as ``spore
            convert bop`` / ``convert ycbv`` write them (the scene folder / sequence, e.g. "000048", and the
            image number).
        bag_index: the bag's place in the run, the scene id of a frame whose "scene_id" is missing or not a
            non-negative integer (e.g. ``spore make-bag``'s "generated-0").
        frame_index: the frame's place in its bag, the image id of a frame without an integer "image_id".
    """

    def number(text: Any, default: int) -> int:
        return int(text) if isinstance(text, str) and text.isdigit() else default

    return number(meta.get("scene_id"), bag_index), number(meta.get("image_id"), frame_index)


@dataclass
class MethodRecord:
    """Everything measured for one method over the evaluated frames.

    Attributes:
        name: method name ("init", "icp", "spore").
        errors: per-frame pose errors (frames with ground truth only).
        statuses: plausibility status of every returned object pose (:data:`plausibility.STATUSES`).
        total_ms / refine_ms: per processed frame, milliseconds.
        rejected: {reason: frames} the pipeline refused.
        poses: (M, 4, 4) returned poses of the kept frames (``EvalRun.frames``), by frame index.
        results: the returned poses of every refined frame, in order (for the BOP results CSV).
    """

    name: str
    errors: list[PoseErrors] = field(default_factory=list)
    statuses: list[str] = field(default_factory=list)
    total_ms: list[float] = field(default_factory=list)
    refine_ms: list[float] = field(default_factory=list)
    rejected: dict[str, int] = field(default_factory=dict)
    poses: dict[int, np.ndarray] = field(default_factory=dict)
    results: list[ImageResult] = field(default_factory=list)

    def all_errors(self) -> PoseErrors:
        return PoseErrors.concatenate(self.errors)


@dataclass
class EvalRun:
    """Result of :func:`evaluate_bags`: per-method records, the first frames (for overlays) and frame counts."""

    methods: dict[str, MethodRecord]
    frames: list[Frame]
    bags: list[str]
    n_frames: int = 0
    n_without_gt: int = 0
    n_without_init: int = 0  # clutter objects (no initial pose) in the decoded frames
    wall_s: float = 0.0
    errors: list[str] = field(default_factory=list)  # BagError messages of damaged bags (frames before kept)


def _frames_until_damage(bag: str | Path, errors: list[str]) -> Iterator[Any]:
    """Frames of ``bag`` (streamed) up to the damage of a bad bag, whose :class:`BagError` message goes to
    ``errors``."""
    from spore_ros.tools.bag_io import BagError, read_frames

    try:
        yield from read_frames(bag)
    except BagError as err:
        errors.append(str(err))


@dataclass
class MethodFrame:
    """One method on one frame: ``rejected`` the reason the pipeline refused it ("" when it was refined), else its
    latency (ms), the plausibility status of every returned pose, the pose errors (frames with ground truth),
    the (M, 4, 4) returned poses (frames kept for overlays only) and the poses as results CSV rows."""

    rejected: str = ""
    total_ms: float = 0.0
    refine_ms: float = 0.0
    statuses: list[str] = field(default_factory=list)
    errors: PoseErrors | None = None
    poses: np.ndarray | None = None
    result: ImageResult | None = None


@dataclass
class FrameRecord:
    """One bag frame through every method; ``decoded`` False for a frame that could not be decoded (it counts as
    rejected only), ``frame`` the decoded frame when kept for overlays, ``without_init`` its objects without an
    initial pose (clutter)."""

    methods: dict[str, MethodFrame]
    decoded: bool = False
    frame: Frame | None = None
    without_init: int = 0

    @property
    def has_gt(self) -> bool:
        return any(m.errors is not None for m in self.methods.values())


@dataclass
class BagRecord:
    """What :func:`evaluate_bag` measured on one bag: its frames in order, the damage message of a bad bag, and
    ``truncated`` when it stopped at ``max_frames`` with frames left."""

    bag: str
    frames: list[FrameRecord] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    truncated: bool = False


@dataclass(frozen=True)
class EvalJob:
    """What every bag of a run is evaluated with (:func:`evaluate_bag`): the registry, the node parameters, the
    methods, the frame limit (per bag; the run's limit is applied when merging) and the frames kept for overlays
    (by the first this many bags, see :func:`evaluate_bag`)."""

    registry: Mapping[int, ObjectModel]
    params: Any
    methods: tuple[str, ...]
    max_frames: int = 0
    keep_frames: int = 3


def evaluate_bag(job: EvalJob, unit: tuple[int, str]) -> BagRecord:
    """Every frame of bag ``unit`` = (index in the run, path) through every method's pipeline (new pipelines:
    every bag starts its own clock). Frames for overlays are kept by the first ``job.keep_frames`` bags only
    (so that a run over thousands of bags does not send thousands of images to the driver; the run's first
    frames are among them unless one of those bags has no decodable frame).

    The unit of :func:`evaluate_bags`, run here or as a Ray task: it depends only on ``job`` and ``unit``."""
    from spore_ros.pipeline import make_pipeline

    pipelines = {n: make_pipeline(_method_params(job.params, n), NODE_NAME, registry=job.registry) for n in job.methods}
    index, bag = unit
    keep = job.keep_frames if index < job.keep_frames else 0
    out = BagRecord(str(bag))
    decoded = 0
    for k, bf in enumerate(_frames_until_damage(bag, out.errors)):
        if job.max_frames and decoded >= job.max_frames:
            out.truncated = True
            break
        rec = _evaluate_frame(bf, pipelines, job.registry, decoded < keep, bop_image_ids(bf.meta, index, k))
        decoded += rec.decoded
        out.frames.append(rec)
    return out


def evaluate_bags(
    bags: Iterable[str | Path],
    registry: Mapping[int, ObjectModel],
    params: Any = "icp",
    *,
    max_frames: int = 0,
    keep_frames: int = 3,
    ray: RayTarget | None = None,
) -> EvalRun:
    """Run "init" and the backend of ``params`` over every frame of ``bags`` (in order) and record what they return.

    Args:
        bags: MCAP files as written by ``spore convert`` / ``spore make-bag``.
        registry: id -> model of every object in the bags.
        params: node parameters (:class:`spore_ros.params.NodeParams`: backend, its settings file, device,
            limits, hypotheses) the frames are refined with, exactly as the node would; a backend name takes the
            node's defaults for the rest ("init" alone evaluates only "init"). The method is named as the
            benchmark's rows (``spore_icp_mh`` with 2 or more hypotheses); "init" always takes one.
        max_frames: stop after this many frames over all bags (0 = all).
        keep_frames: keep the first this many frames and their poses (for overlays; the rest are dropped so
            that a whole test set never sits in memory).
        ray: None evaluates the bags here one after the other; a :class:`spore_core.distributed.RayTarget`
            evaluates them as Ray tasks (one per bag), merged in bag order: the same report but for timings.
    A damaged bag (truncated, wrong schema, missing topics) does not stop the run: the frames before the
    damage are evaluated and the :class:`spore_ros.tools.bag_io.BagError` message is kept in ``EvalRun.errors``.
    Raises:
        ``spore_core.refine.backends.BackendError``; ValueError (a settings file that cannot be found).
    """
    from spore_core.refine.hypotheses import method_name
    from spore_ros.params import tool_params

    if max_frames < 0 or keep_frames < 0:
        raise ValueError(f"max_frames and keep_frames must be >= 0, got {max_frames} and {keep_frames}")
    if isinstance(params, str):
        params = tool_params(None, params)
    names = (METHOD_INIT,) + (
        (method_name(params.backend, params.hypotheses),) if params.backend != METHOD_INIT else ()
    )
    run = EvalRun({n: MethodRecord(n) for n in names}, [], [str(b) for b in bags])
    t0 = time.perf_counter()
    job = EvalJob(registry, params, names, max_frames, keep_frames)
    _make_pipelines_or_raise(job)
    with contextlib.closing(map_units(evaluate_bag, enumerate(run.bags), job, ray)) as records:
        merge_bag_records(run, records, max_frames, keep_frames)
    run.wall_s = time.perf_counter() - t0
    return run


def _method_params(params: Any, name: str) -> Any:
    """The node parameters of method ``name`` of an evaluation of ``params``: "init" the initial poses as they
    came (backend init, one hypothesis), the other method the backend and hypotheses of ``params``."""
    from dataclasses import replace

    return replace(params, backend=METHOD_INIT, hypotheses=1) if name == METHOD_INIT else params


def _make_pipelines_or_raise(job: EvalJob) -> None:
    """Build the pipelines once here, so that a bad backend or settings file fails before any bag is read."""
    from spore_ros.pipeline import make_pipeline

    for n in job.methods:
        make_pipeline(_method_params(job.params, n), NODE_NAME, registry=job.registry)


def merge_bag_records(run: EvalRun, records: Iterable[BagRecord], max_frames: int = 0, keep_frames: int = 3) -> None:
    """Add bag records to ``run`` in order, as one pass over the bags would: stop after ``max_frames`` decoded
    frames (0 = all), keep the first ``keep_frames`` frames and their poses, count rejections and damage."""
    for bag in records:
        for rec in bag.frames:
            if max_frames and run.n_frames >= max_frames:
                return
            _add_frame(run, rec, keep_frames)
        if bag.truncated:
            return
        run.errors.extend(bag.errors)


def _add_frame(run: EvalRun, rec: FrameRecord, keep_frames: int) -> None:
    """One frame record into the per-method records of ``run``."""
    if rec.decoded:
        k = run.n_frames
        run.n_frames += 1
        if k < keep_frames and rec.frame is not None:
            run.frames.append(rec.frame)
        run.n_without_gt += not rec.has_gt
        run.n_without_init += rec.without_init
    for name, m in rec.methods.items():
        r = run.methods[name]
        if m.rejected:
            r.rejected[m.rejected] = r.rejected.get(m.rejected, 0) + 1
            continue
        r.total_ms.append(m.total_ms)
        r.refine_ms.append(m.refine_ms)
        r.statuses.extend(m.statuses)
        if m.errors is not None:
            r.errors.append(m.errors)
        if m.result is not None:
            r.results.append(m.result)
        if rec.decoded and m.poses is not None and run.n_frames - 1 < keep_frames:
            r.poses[run.n_frames - 1] = m.poses


def _evaluate_frame(
    bf: Any, pipelines: Mapping[str, Any], registry: Mapping[int, ObjectModel], keep: bool, image_ids: tuple[int, int]
) -> FrameRecord:
    """One bag frame through every method's pipeline; the frame and the poses are kept when ``keep``;
    ``image_ids``: the frame's (scene_id, im_id) in the results CSV rows."""
    from msg_bridge.poses import pose_array_to_matrices
    from spore_ros.tools.bag_io import bag_frame_to_frame

    try:
        frame = bag_frame_to_frame(bf) if bf.complete else None
    except ValueError:  # undecodable images / poses: the pipelines below say why
        frame = None
    out = FrameRecord(
        {},
        decoded=frame is not None,
        frame=frame if keep else None,
        without_init=0 if frame is None else len(frame.clutter_ids),
    )
    if frame is None:
        for name, pipe in pipelines.items():
            res = pipe.process(bf.depth, bf.camera_info, bf.masks, bf.initial_poses)
            out.methods[name] = MethodFrame(
                "incomplete_frame" if not bf.complete else (res.reason or "undecodable_frame")
            )
        return out
    gt = None if bf.ground_truth_poses is None else pose_array_to_matrices(bf.ground_truth_poses)
    for name, pipe in pipelines.items():
        res = pipe.process(bf.depth, bf.camera_info, bf.masks, bf.initial_poses)
        if not res.ok:
            out.methods[name] = MethodFrame(res.reason)
            continue
        ids, poses = res.frame.object_ids, res.result.poses
        plaus = res.plausibility or []
        m = MethodFrame(
            "",
            float(res.timings_ms.get("total", 0.0)),
            float(res.timings_ms.get("refine", 0.0)),
            [getattr(p, "status", "unknown") for p in plaus] + ["unknown"] * (len(ids) - len(plaus)),
            poses=poses if keep else None,
        )
        scores = np.ones(len(ids)) if res.result.scores is None else np.asarray(res.result.scores, dtype=np.float64)
        m.result = ImageResult(
            *image_ids,
            np.asarray(ids),
            np.asarray(poses, dtype=np.float64),
            np.where(np.isfinite(scores), scores, 1.0),
            m.total_ms / 1000.0,
        )
        if gt is not None and len(gt) == len(ids):
            m.errors = pose_errors(
                poses, gt, ids, registry, YCBV_AD_SYMMETRIC_IDS, K=frame.K, image_width=frame.size[1]
            )
        out.methods[name] = m
    return out
