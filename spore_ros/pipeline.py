"""Middleware-free refinement pipeline: ROS messages in, a checked :class:`Frame`, a backend call, messages out.

The rclpy node (:mod:`spore_ros.node.refiner`) and ``spore replay`` share this class, so every input check is
tested without a ROS graph. :meth:`RefinePipeline.process` never raises: a bad frame becomes a
:class:`PipelineResult` with ``ok=False``, a stable machine-readable ``reason`` and a human ``detail``; the
next good frame is processed normally.

Rejection reasons (stable codes, :data:`REASONS`): missing_depth, missing_camera_info, missing_mask,
missing_poses, bad_stamp, bad_encoding, bad_data_length, empty_image, too_many_pixels, size_mismatch,
bad_intrinsics, pose_count_mismatch, unknown_ids, bad_quaternion, non_finite_pose, stamp_out_of_order,
no_objects, refiner_error, internal_error.

No rclpy import here (nor in anything this module imports at load time).
"""
from __future__ import annotations

import inspect
import logging
import time
from collections import Counter
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from msg_bridge.camera_info import CameraInfoError, camera_info_to_K, validate_intrinsics
from msg_bridge.diagnostics import ERROR, OK, WARN, ObjectDiagnostic, build_diagnostics
from msg_bridge.headers import copy_header, make_header, stamp_to_ns
from msg_bridge.images import MAX_PIXELS, ImageError, image_to_depth, image_to_labels
from msg_bridge.markers import MAX_TRIANGLES, ObjectMarker, build_markers, decimate_mesh, plane_marker
from msg_bridge.poses import PoseError, matrices_to_pose_array, pose_array_to_matrices
from msg_bridge.types import MsgTypes
from spore_core.frame import Frame
from spore_core.geometry import rotation_angle
from spore_core.refine.api import InitRefiner, RefineResult, Refiner
from spore_core.objects.registry import ObjectRegistry

log = logging.getLogger("spore_ros.pipeline")

REASONS = (
    "missing_depth",
    "missing_camera_info",
    "missing_mask",
    "missing_poses",
    "bad_stamp",
    "bad_encoding",
    "bad_data_length",
    "empty_image",
    "too_many_pixels",
    "size_mismatch",
    "bad_intrinsics",
    "pose_count_mismatch",
    "unknown_ids",
    "bad_quaternion",
    "non_finite_pose",
    "stamp_out_of_order",
    "no_objects",
    "refiner_error",
    "internal_error",
)

#: per-object flags (``PipelineResult.per_object_flags``): "" = refined
FLAG_TINY_MASK = "tiny_mask"
FLAG_NOT_REFINED = "not_refined"

#: output topics, relative to the node namespace (``build_outputs`` keys); /diagnostics is global by convention
TOPIC_REFINED_POSES = "refined_poses"
TOPIC_DIAGNOSTICS = "/diagnostics"
TOPIC_MARKERS = "refined_markers"
TOPIC_PLANE = "plane"
MARKER_MODES = ("mesh", "points", "none")


@dataclass
class PipelineParams:
    """Pipeline settings (ROS parameters of the node under the same names).

    Attributes:
        min_mask_pixels: an object whose mask has fewer pixels with valid depth is passed through unrefined
            and flagged ``tiny_mask`` (not a frame rejection).
        max_pixels: largest accepted width x height of an input image (guards against corrupt headers).
        reject_out_of_order: reject a frame whose depth stamp is older than the last accepted one
            (call :meth:`RefinePipeline.reset` on a clock jump, e.g. a looped bag).
        evaluate_plausibility: classify the returned poses (plane fit + contacts) when the backend did not.
        marker_mode: "mesh" (TRIANGLE_LIST), "points" (POINTS of the surface samples) or "none".
        max_marker_triangles: mesh markers are decimated to at most this many triangles per object.
        marker_points: surface points per object in "points" mode.
        publish_plane: build the supporting-plane marker when a plausible plane is known.
        node_name: name of the node's own diagnostic status.
    """

    min_mask_pixels: int = 50
    max_pixels: int = MAX_PIXELS
    reject_out_of_order: bool = True
    evaluate_plausibility: bool = True
    marker_mode: str = "mesh"
    max_marker_triangles: int = MAX_TRIANGLES
    marker_points: int = 512
    publish_plane: bool = True
    node_name: str = "spore_refiner"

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
    def from_dict(cls, values: dict[str, Any], strict: bool = True) -> PipelineParams:
        """Build from a flat dict; unknown keys raise ValueError when ``strict`` (else they are ignored)."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - names)
        if strict and unknown:
            raise ValueError(f"unknown pipeline parameter(s) {unknown}; known: {sorted(names)}")
        return cls(**{k: v for k, v in values.items() if k in names})


def load_params_yaml(path: str | Path) -> tuple[PipelineParams, dict[str, Any]]:
    """Read a ROS 2 parameter file (``node: {ros__parameters: {...}}``) or a flat YAML mapping.

    Nested keys are flattened with "." (``limits.min_mask_pixels``); a key whose last component names a
    :class:`PipelineParams` field sets it, and the node's ``outputs.markers`` (bool) / ``outputs.plane`` (bool)
    map to ``marker_mode`` ("mesh" / "none") and ``publish_plane``. Returns (params, all flattened parameters)
    so that callers can read the others (e.g. ``refiner.backend``).
    """
    import yaml

    with open(path, encoding="utf-8") as fh:
        doc = yaml.safe_load(fh) or {}
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: expected a YAML mapping, got {type(doc).__name__}")
    for value in doc.values():  # ROS parameter-file layout: take the first node's ros__parameters
        if isinstance(value, dict) and "ros__parameters" in value:
            doc = value["ros__parameters"]
            break
    flat: dict[str, Any] = {}

    def walk(prefix: str, node: dict) -> None:
        for k, v in node.items():
            key = f"{prefix}{k}"
            if isinstance(v, dict):
                walk(key + ".", v)
            else:
                flat[key] = v

    walk("", doc)
    names = {f.name for f in fields(PipelineParams)}
    chosen: dict[str, Any] = {}
    for key, value in flat.items():
        short = key.split(".")[-1]
        if short in names:
            chosen[short] = value
    if "outputs.markers" in flat and "marker_mode" not in chosen:
        chosen["marker_mode"] = "mesh" if bool(flat["outputs.markers"]) else "none"
    if "outputs.plane" in flat:
        chosen["publish_plane"] = bool(flat["outputs.plane"])
    return PipelineParams.from_dict(chosen), flat


@dataclass
class PipelineStats:
    """Counters over the pipeline's lifetime."""

    frames_in: int = 0
    frames_ok: int = 0
    rejected: Counter = field(default_factory=Counter)
    objects_refined: int = 0
    objects_passed_through: int = 0

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["rejected"] = dict(self.rejected)
        return d


@dataclass
class PipelineResult:
    """Outcome of one :meth:`RefinePipeline.process` call.

    Attributes:
        ok: True when the frame was refined (possibly with some objects passed through).
        reason: None when ok, else one of :data:`REASONS`.
        detail: human message naming the numbers / topics involved ("" when ok and nothing to say).
        frame: the decoded :class:`Frame` (all objects), None when rejected before decoding completed.
        result: the merged :class:`RefineResult` (all objects, ``frame.object_ids`` order), None unless ok.
        stamp_ns: depth header stamp in nanoseconds (0 when unknown).
        header: the input poses header (any message flavour), to copy onto the outputs.
        object_ids: (M,) ids from the mask, ascending (empty when unknown).
        per_object_flags: (M,) "" (refined), "tiny_mask" or "not_refined".
        timings_ms: stage -> milliseconds ("decode", "refine", "plausibility", "total").
        plausibility: per-object records (``ObjectPlausibility``) of the returned poses, or None.
        plane: (4,) ``[n, d]`` supporting plane when a plausible one is known, else None.
    """

    ok: bool
    reason: str | None = None
    detail: str = ""
    frame: Frame | None = None
    result: RefineResult | None = None
    stamp_ns: int = 0
    header: Any = None
    object_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    per_object_flags: list[str] = field(default_factory=list)
    timings_ms: dict[str, float] = field(default_factory=dict)
    plausibility: list[Any] | None = None
    plane: np.ndarray | None = None
    source: Any = field(default=None, repr=False)  # the RefinePipeline that made it (for build_outputs)


class _Reject(Exception):
    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason
        self.detail = detail


_MAX_STAMP_NS = (2**31) * 1_000_000_000  # builtin_interfaces/Time.sec is int32; outputs must be stampable


def _checked_stamp_ns(header: Any, what: str) -> int:
    """Header stamp in ns, or a ``bad_stamp`` rejection (nanosec outside [0, 1e9), negative or past 2^31 s)."""
    try:
        ns = stamp_to_ns(header.stamp)
    except (ValueError, TypeError, AttributeError) as err:
        raise _Reject("bad_stamp", f"{what} header stamp is unusable: {err}") from err
    if not 0 <= ns < _MAX_STAMP_NS:
        raise _Reject("bad_stamp", f"{what} header stamp {ns} ns is outside [0, 2^31) seconds")
    return ns


class BackendError(RuntimeError):
    """A refinement backend that cannot be created (unknown name, missing module or weights)."""


#: backend names, most accurate first (bench/results/refine.json): the learned policy followed by a short ICP
#: polish, the learned policy alone, ICP alone, and the pass-through
BACKENDS: tuple[str, ...] = ("spore_icp", "spore", "icp", "init")


def make_backend(name: str, registry: ObjectRegistry, device: str = "cpu", **kwargs: Any) -> Refiner:
    """Create a backend by name (see :data:`BACKENDS`): "init" (pass-through), "icp", "spore" (the learned
    policy) or "spore_icp" (the learned policy, then a short ICP polish of each object).

    ``kwargs`` go to the backend constructor; ``registry`` / ``device`` are passed when it takes them.
    Raises :class:`BackendError` with the fix when the backend is unavailable.
    """
    if name == "init":
        return InitRefiner()
    if name == "icp":
        try:
            from spore_core.icp.refiner import IcpRefiner
        except ImportError as err:
            raise BackendError(f"icp backend unavailable: {err}") from err
        cls = IcpRefiner
    elif name in ("spore", "spore_icp"):
        if name == "spore_icp":
            kwargs["polish_icp"] = True
        try:
            from spore_core.agent.refiner import SporeRefiner
        except ImportError as err:
            raise BackendError(f"spore backend unavailable ({err}); use backend 'icp' or 'init'") from err
        cls = SporeRefiner
    else:
        raise BackendError(f"unknown backend {name!r}; expected one of {', '.join(map(repr, BACKENDS))}")
    params = inspect.signature(cls).parameters
    takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    kwargs = {k: v for k, v in kwargs.items() if v is not None}  # None = "use the backend's default"
    ignored = sorted(k for k in kwargs if k not in params and not takes_any)
    if ignored:  # node-wide options (e.g. weights) that this backend has no use for
        log.info("backend %s ignores option(s) %s", name, ignored)
        kwargs = {k: v for k, v in kwargs.items() if k not in ignored}
    if "registry" in params:
        kwargs.setdefault("registry", registry)
    if "device" in params:
        kwargs.setdefault("device", device)
    try:
        return cls(**kwargs)
    except (FileNotFoundError, OSError) as err:
        raise BackendError(
            f"{name} backend: cannot load its weights ({err}); train them (`spore train`) or use backend 'icp'"
        ) from err


@dataclass
class ToolOptions:
    """What a command-line tool (`spore replay`, `spore eval`) runs the pipeline with."""

    params: PipelineParams
    backend: str
    device: str
    backend_kwargs: dict[str, Any]


def tool_options(params_file: str | Path | None, backend: str | None, device: str | None) -> ToolOptions:
    """Options of a command-line tool: explicit arguments win over ``params_file`` (a node parameter file such
    as config/refiner.yaml, so a bag is replayed exactly as the node would refine it), which wins over defaults.

    Raises:
        OSError, ValueError: ``params_file`` cannot be read or holds invalid values.
    """
    params, flat = (PipelineParams(), {}) if params_file is None else load_params_yaml(params_file)
    name = backend or flat.get("refiner.backend") or "spore_icp"  # the node's default
    kwargs: dict[str, Any] = {}
    if name in ("spore", "spore_icp"):  # the learned backends' node parameters
        kwargs = {"weights": flat.get("refiner.weights") or None, "iterations": flat.get("refiner.iterations")}
    return ToolOptions(params, name, device or flat.get("refiner.device") or "cpu", kwargs)


#: grid (metres / quaternion units) refined poses are reported on, see :func:`snap_poses`
POSE_GRID = 1e-7


def snap_poses(T: np.ndarray, grid: float = POSE_GRID) -> np.ndarray:
    """(M, 4, 4) rigid poses -> the same poses with translation and (w >= 0) quaternion rounded to ``grid``.

    Applied by :meth:`RefinePipeline.process` to the poses a backend moved (unchanged ones stay bit-exact).

    Backends are not bit-reproducible: Open3D's generalized ICP sums its normal equations in thread order, so
    two runs on one frame differ by ~1e-13. Reporting poses on a 1e-7 grid (0.1 um, ~1e-5 deg) makes replays
    byte-identical (a value would need to sit within 1e-13 of a grid midpoint to flip).
    """
    from spore_core.geometry import make_pose, matrix_to_quaternion, quaternion_to_matrix

    T = np.asarray(T, dtype=np.float64)
    if len(T) == 0:
        return T.copy()
    t = np.round(T[:, :3, 3] / grid) * grid
    q = matrix_to_quaternion(T[:, :3, :3])
    # Normalising the rounded quaternion can move it off the grid again; iterate to the fixed point (one or
    # two rounds in practice) so that snapping a snapped pose changes nothing: re-replays stay byte-identical.
    for _ in range(8):
        q = np.where(q[:, 3:4] < 0, -q, q)  # q and -q are one rotation: pick one before rounding
        q_grid = np.round(q / grid) * grid
        q_unit = q_grid / np.linalg.norm(q_grid, axis=-1, keepdims=True)
        q_back = matrix_to_quaternion(quaternion_to_matrix(q_unit))
        if np.array_equal(np.round(np.where(q_back[:, 3:4] < 0, -q_back, q_back) / grid) * grid, q_grid):
            break
        q = q_unit
    return make_pose(quaternion_to_matrix(q_unit), t)


def _pose_change(T_init: np.ndarray, T_new: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M, 4, 4) x2 -> (translation change mm (M,), rotation change deg (M,))."""
    dt = np.linalg.norm(T_new[:, :3, 3] - T_init[:, :3, 3], axis=-1) * 1000.0
    dR = T_new[:, :3, :3] @ np.swapaxes(T_init[:, :3, :3], -1, -2)
    return dt, np.degrees(rotation_angle(dR))


class RefinePipeline:
    """Check and decode one synchronised input set, refine it with a backend, build the output messages."""

    def __init__(self, registry: ObjectRegistry, refiner: Refiner, params: PipelineParams | None = None) -> None:
        self.registry = registry
        self.refiner = refiner
        self.params = params or PipelineParams()
        self.stats = PipelineStats()
        self._last_stamp_ns: int | None = None
        self._marker_geometry: dict[int, tuple[np.ndarray | None, np.ndarray | None]] = {}

    def reset(self) -> None:
        """Forget the last stamp (call on a clock jump backwards, e.g. a looped bag)."""
        self._last_stamp_ns = None

    # ------------------------------------------------------------------ input
    def process(self, depth_msg: Any, info_msg: Any, mask_msg: Any, poses_msg: Any) -> PipelineResult:
        """Refine one frame: Image (16UC1/32FC1), CameraInfo, label Image, PoseArray (mask-id order). Never raises."""
        t0 = time.perf_counter()
        self.stats.frames_in += 1
        res = PipelineResult(ok=False, source=self)
        try:
            self._process(res, depth_msg, info_msg, mask_msg, poses_msg)
            res.ok = True
        except _Reject as rej:
            res.reason, res.detail = rej.reason, rej.detail
        except Exception as err:  # a bug of ours must not take the node down either
            log.exception("pipeline internal error")
            res.reason, res.detail = "internal_error", f"{type(err).__name__}: {err}"
        res.timings_ms["total"] = (time.perf_counter() - t0) * 1000.0
        if res.ok:
            self.stats.frames_ok += 1
            self._last_stamp_ns = res.stamp_ns
            refined = sum(f == "" for f in res.per_object_flags)
            self.stats.objects_refined += refined
            self.stats.objects_passed_through += len(res.per_object_flags) - refined
        else:
            self.stats.rejected[res.reason] += 1
            log.warning("frame %d rejected: %s: %s", res.stamp_ns, res.reason, res.detail)
        return res

    def _process(self, res: PipelineResult, depth_msg: Any, info_msg: Any, mask_msg: Any, poses_msg: Any) -> None:
        # outputs copy the poses header; without poses, any input's header still lets the rejection be published
        present = [m for m in (poses_msg, depth_msg, mask_msg, info_msg) if m is not None]
        res.header = getattr(present[0], "header", None) if present else None
        for msg, reason, what in (
            (depth_msg, "missing_depth", "depth image"),
            (info_msg, "missing_camera_info", "camera info"),
            (mask_msg, "missing_mask", "mask image"),
            (poses_msg, "missing_poses", "initial_poses"),
        ):
            if msg is None:
                raise _Reject(reason, f"no {what} message for this frame")
        res.header = poses_msg.header
        res.stamp_ns = _checked_stamp_ns(depth_msg.header, "depth")
        _checked_stamp_ns(poses_msg.header, "initial_poses")
        if (
            self.params.reject_out_of_order
            and self._last_stamp_ns is not None
            and res.stamp_ns < self._last_stamp_ns
        ):
            raise _Reject(
                "stamp_out_of_order",
                f"depth stamp {res.stamp_ns} ns is older than the last processed {self._last_stamp_ns} ns",
            )
        t = time.perf_counter()
        try:
            depth = image_to_depth(depth_msg, self.params.max_pixels)
            labels = image_to_labels(mask_msg, self.params.max_pixels)
        except ImageError as err:
            raise _Reject(err.code, str(err)) from err
        try:
            K, info_size = camera_info_to_K(info_msg)
        except CameraInfoError as err:
            raise _Reject(err.code, str(err)) from err
        if depth.shape != labels.shape or depth.shape != info_size:
            raise _Reject(
                "size_mismatch",
                f"depth is {depth.shape[1]} x {depth.shape[0]}, mask is {labels.shape[1]} x {labels.shape[0]}, "
                f"camera_info is {info_size[1]} x {info_size[0]}",
            )
        try:
            validate_intrinsics(K, info_size, depth.shape)
        except CameraInfoError as err:
            raise _Reject(err.code, str(err)) from err
        ids = np.unique(labels)
        ids = ids[ids != 0].astype(np.int64)
        res.object_ids = ids
        n_poses = len(poses_msg.poses)
        if len(ids) == 0:
            raise _Reject("no_objects", f"mask has no object ids (initial_poses has {n_poses} poses)")
        if n_poses != len(ids):
            raise _Reject(
                "pose_count_mismatch",
                f"mask has {len(ids)} object ids {ids.tolist()} but initial_poses has {n_poses} poses",
            )
        unknown = [int(i) for i in ids if int(i) not in self.registry]
        if unknown:
            raise _Reject("unknown_ids", f"mask ids {unknown} are not in the object registry (known {list(self.registry)})")
        try:
            init = pose_array_to_matrices(poses_msg)
        except PoseError as err:
            raise _Reject(err.code, f"initial_poses: {err}") from err
        frame = Frame(
            depth=depth,
            K=K,
            labels=labels,
            object_ids=ids,
            init_poses=init,
            stamp_ns=res.stamp_ns,
            frame_id=str(depth_msg.header.frame_id),
            meta={"source": "ros"},
        )
        res.frame = frame
        res.timings_ms["decode"] = (time.perf_counter() - t) * 1000.0

        # objects with too little observed depth are passed through, not refined (a flag, not a rejection)
        pixels = np.array([np.count_nonzero((labels == i) & (depth > 0)) for i in ids])
        keep = pixels >= self.params.min_mask_pixels
        flags = ["" if k else FLAG_TINY_MASK for k in keep]
        notes = ["" if k else f"{p} mask pixels with depth < min_mask_pixels {self.params.min_mask_pixels}"
                 for k, p in zip(keep, pixels)]
        m = len(ids)
        poses = init.copy()
        chosen = np.zeros(m, dtype=np.int64)
        scores = np.full(m, np.nan)
        refined_mask = np.zeros(m, dtype=bool)
        sub_result: RefineResult | None = None
        t = time.perf_counter()
        if keep.any():
            sub = Frame(
                depth=depth, K=K, labels=labels, object_ids=ids[keep], init_poses=init[keep],
                stamp_ns=res.stamp_ns, frame_id=frame.frame_id, meta=frame.meta,
            )
            try:
                sub_result = self.refiner.refine(sub, self.registry)
                sub_poses = np.array(sub_result.poses, dtype=np.float64)  # a copy: snapped in place below
                if sub_poses.shape != (int(keep.sum()), 4, 4) or not np.all(np.isfinite(sub_poses)):
                    raise ValueError(
                        f"backend returned poses of shape {sub_poses.shape} (finite: {np.all(np.isfinite(sub_poses))}),"
                        f" expected ({int(keep.sum())}, 4, 4) finite"
                    )
            except Exception as err:
                log.exception("refiner backend %s failed", getattr(self.refiner, "name", "?"))
                raise _Reject("refiner_error", f"backend {getattr(self.refiner, 'name', '?')}: {type(err).__name__}: {err}") from err
            idx = np.nonzero(keep)[0]
            moved = ~np.all(sub_poses == init[keep], axis=(1, 2))  # poses a backend left alone stay bit-exact
            sub_poses[moved] = snap_poses(sub_poses[moved])
            poses[idx] = sub_poses
            chosen[idx] = np.asarray(sub_result.chosen_iteration, dtype=np.int64).reshape(-1)
            if sub_result.scores is not None:
                scores[idx] = np.asarray(sub_result.scores, dtype=np.float64).reshape(-1)
            rm = np.ones(len(idx), bool) if sub_result.refined_mask is None else np.asarray(sub_result.refined_mask, bool)
            refined_mask[idx] = rm
            sub_notes = list(sub_result.notes) if len(sub_result.notes) == len(idx) else [""] * len(idx)
            for j, i in enumerate(idx):
                if not rm[j]:
                    flags[i] = FLAG_NOT_REFINED
                    notes[i] = sub_notes[j] or "backend did not refine it"
        res.timings_ms["refine"] = (time.perf_counter() - t) * 1000.0
        merged = RefineResult(
            poses=poses,
            chosen_iteration=chosen,
            scores=None if np.all(np.isnan(scores)) else scores,
            refined_mask=refined_mask,
            notes=notes,
            timings_ms=dict(sub_result.timings_ms) if sub_result is not None else {},
        )
        res.result = merged
        res.per_object_flags = flags
        t = time.perf_counter()
        if sub_result is not None and sub_result.plausibility is not None and keep.all():
            merged.plausibility = list(sub_result.plausibility)
        elif self.params.evaluate_plausibility:
            merged.plausibility, res.plane = self._plausibility(frame, poses)
        res.plausibility = merged.plausibility
        if res.plane is None and sub_result is not None:
            plane = getattr(sub_result, "plane", None)
            res.plane = None if plane is None else np.asarray(plane, dtype=np.float64)
        res.timings_ms["plausibility"] = (time.perf_counter() - t) * 1000.0

    def _plausibility(self, frame: Frame, poses: np.ndarray) -> tuple[list[Any] | None, np.ndarray | None]:
        try:
            from spore_core.assessment.plausibility import evaluate_frame

            fp = evaluate_frame(frame, self.registry, poses)
        except Exception:  # plausibility is a report, never a reason to lose the refined poses
            log.exception("plausibility evaluation failed")
            return None, None
        plane = fp.plane.plane if fp.plane is not None and fp.plane.ok else None
        return list(fp.objects), plane

    # ----------------------------------------------------------------- output
    def _geometry(self, obj_id: int) -> tuple[np.ndarray | None, np.ndarray | None]:
        if obj_id not in self._marker_geometry:
            model = self.registry[obj_id]
            if self.params.marker_mode == "mesh":
                tri = decimate_mesh(model.mesh.vertices, model.mesh.faces, self.params.max_marker_triangles)
                self._marker_geometry[obj_id] = (tri, None)
            else:
                step = max(1, len(model.points) // self.params.marker_points)
                self._marker_geometry[obj_id] = (None, model.points[::step][: self.params.marker_points])
        return self._marker_geometry[obj_id]

    def object_diagnostics(self, res: PipelineResult) -> list[ObjectDiagnostic]:
        """Per-object diagnostics of an ok result, in ``res.object_ids`` order."""
        if not res.ok or res.result is None or res.frame is None:
            return []
        r = res.result
        dt, dr = _pose_change(res.frame.init_poses, r.poses)
        out = []
        for i, obj_id in enumerate(res.object_ids):
            status = res.plausibility[i].status if res.plausibility is not None else "unknown"
            score = None if r.scores is None or np.isnan(r.scores[i]) else float(r.scores[i])
            out.append(
                ObjectDiagnostic(
                    obj_id=int(obj_id),
                    name=self.registry[int(obj_id)].name,
                    plausibility=str(status),
                    score=score,
                    chosen_iteration=int(r.chosen_iteration[i]),
                    translation_change_mm=float(dt[i]),
                    rotation_change_deg=float(dr[i]),
                    refined=res.per_object_flags[i] == "",
                    note=r.notes[i] if i < len(r.notes) else "",
                )
            )
        return out

    def build_outputs(self, res: PipelineResult, types: MsgTypes) -> dict[str, Any]:
        """Output messages of ``res``: topic -> message (topics :data:`TOPIC_REFINED_POSES` etc.).

        An ok result gives refined_poses (same header and order as the input poses), /diagnostics,
        refined_markers (unless marker_mode is "none") and plane (when known and enabled); a rejected one
        only /diagnostics with an ERROR node status naming the reason (when a header is known).
        """
        backend = getattr(self.refiner, "name", "?")
        node_values = {
            "backend": backend,
            "frames_in": self.stats.frames_in,
            "frames_ok": self.stats.frames_ok,
            "rejected": sum(self.stats.rejected.values()),
            **{f"ms_{k}": f"{v:.1f}" for k, v in res.timings_ms.items()},
        }
        if res.header is None:
            return {}
        try:
            header = copy_header(types, res.header)
        except (ValueError, TypeError, AttributeError):  # a bad_stamp rejection still has to be reported
            header = make_header(types, 0, str(getattr(res.header, "frame_id", "")))
        if not res.ok:
            node_values["reason"] = res.reason
            diag = build_diagnostics(
                types, header, [], self.params.node_name, ERROR, f"{res.reason}: {res.detail}", node_values
            )
            return {TOPIC_DIAGNOSTICS: diag}
        objs = self.object_diagnostics(res)
        passed = sum(not o.refined for o in objs)
        level = WARN if passed else OK
        message = f"{len(objs)} objects refined by {backend}" + (f", {passed} passed through" if passed else "")
        node_values["objects"] = len(objs)
        out = {
            TOPIC_REFINED_POSES: matrices_to_pose_array(types, res.result.poses, header),
            TOPIC_DIAGNOSTICS: build_diagnostics(types, header, objs, self.params.node_name, level, message, node_values),
        }
        if self.params.marker_mode != "none":
            markers = []
            for o, T in zip(objs, res.result.poses):
                tri, pts = self._geometry(o.obj_id)
                markers.append(ObjectMarker(o.obj_id, T, o.plausibility, triangles=tri, points=pts))
            out[TOPIC_MARKERS] = build_markers(types, header, markers)
        if self.params.publish_plane and res.plane is not None:
            anchor = res.result.poses[:, :3, 3].mean(axis=0)
            out[TOPIC_PLANE] = plane_marker(types, header, res.plane, anchor)
        return out


def build_outputs(res: PipelineResult, types: MsgTypes) -> dict[str, Any]:
    """Output messages of ``res`` (see :meth:`RefinePipeline.build_outputs`) built by the pipeline that made it."""
    if res.source is None:
        raise ValueError("this PipelineResult was not produced by RefinePipeline.process")
    return res.source.build_outputs(res, types)


def make_pipeline(p: Any, node_name: str, *, registry: ObjectRegistry | None = None,
                  backend: Refiner | None = None) -> RefinePipeline:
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
        kwargs: dict[str, Any] = {"device": p.device}
        if p.weights:
            kwargs["weights"] = p.weights
        backend = make_backend(p.backend, registry, **kwargs)
    params = PipelineParams(max_pixels=p.max_pixels, min_mask_pixels=p.min_mask_pixels, marker_mode=p.marker_mode,
                            publish_plane=p.publish_plane, node_name=node_name)
    return RefinePipeline(registry, backend, params)

