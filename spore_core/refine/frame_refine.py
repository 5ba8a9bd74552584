"""Step 2 of a frame's path: a decoded :class:`Frame` and a backend in, every object's result out.

    frame (msg_bridge.frame.frame_from_messages) -> refine_frame(frame, backend, registry) -> FrameResult
    -> msg_bridge.outputs.OutputBuilder.build(...) -> messages

:func:`refine_frame` subsets the objects worth refining (enough observed depth), calls the backend once for
them, merges its result back into the frame's object order (the others keep their initial pose, flagged),
reports moved poses on a fixed grid (:func:`snap_poses`), and evaluates physical plausibility once, with the
supporting plane. The node, ``spore replay`` and ``spore eval`` all refine through it.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from spore_core.frame import Frame
from spore_core.geometry import make_pose, matrix_to_quaternion, quaternion_to_matrix
from spore_core.objects.registry import ObjectRegistry
from spore_core.refine.api import FrameError, RefineResult, Refiner

log = logging.getLogger("spore_core.refine")

#: per-object flags (:attr:`FrameResult.flags`): "" = refined
FLAG_TINY_MASK = "tiny_mask"
FLAG_NOT_REFINED = "not_refined"

#: grid (metres / quaternion units) refined poses are reported on, see :func:`snap_poses`
POSE_GRID = 1e-7


def snap_poses(T_cam_obj: np.ndarray, grid: float = POSE_GRID) -> np.ndarray:
    """(M, 4, 4) rigid camera-from-object poses -> the same poses with translation (metres) and (w >= 0)
    quaternion rounded to ``grid``.

    Applied by :func:`refine_frame` to the poses a backend moved (unchanged ones stay bit-exact).

    Backends are not bit-reproducible: Open3D's generalized ICP sums its normal equations in thread order, so
    two runs on one frame differ by ~1e-13. Reporting poses on a 1e-7 grid (0.1 um, ~1e-5 deg) makes replays
    byte-identical (a value would need to sit within 1e-13 of a grid midpoint to flip).
    """
    T = np.asarray(T_cam_obj, dtype=np.float64)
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


@dataclass
class FrameResult:
    """Outcome of :func:`refine_frame` for every object of the frame, in ``frame.object_ids`` order.

    Attributes:
        frame: the refined frame (all its objects).
        result: the merged :class:`RefineResult`: poses (M, 4, 4) camera-from-object (metres),
            chosen_iteration (M,), scores (M,) or None, refined_mask (M,), notes (M,), plausibility records of
            the returned poses or None, and the supporting plane (4,) or None.
        flags: (M,) "" (refined), :data:`FLAG_TINY_MASK` or :data:`FLAG_NOT_REFINED`.
        timings_ms: "refine" and "plausibility" wall times, milliseconds (the backend's own stages are in
            ``result.timings_ms``).
        backend: the backend's name.
    """

    frame: Frame
    result: RefineResult
    flags: list[str]
    timings_ms: dict[str, float] = field(default_factory=dict)
    backend: str = "?"


def _observed_pixels(frame: Frame) -> np.ndarray:
    """(M,) mask pixels with valid depth per object."""
    valid = frame.depth > 0
    return np.array([np.count_nonzero((frame.labels == i) & valid) for i in frame.object_ids])


def _call_backend(backend: Refiner, frame: Frame, keep: np.ndarray, registry: ObjectRegistry) -> RefineResult:
    """The backend's result on the objects ``keep`` of ``frame``; a failure is a ``refiner_error`` FrameError."""
    name = getattr(backend, "name", "?")
    init = frame.init_poses[keep]
    sub = Frame(depth=frame.depth, K=frame.K, labels=frame.labels, object_ids=frame.object_ids[keep],
                init_poses=init, stamp_ns=frame.stamp_ns, frame_id=frame.frame_id, meta=frame.meta)
    try:
        result = backend.refine(sub, registry)
        poses = np.array(result.poses, dtype=np.float64)  # a copy: snapped in place below
        if poses.shape != (len(init), 4, 4) or not np.all(np.isfinite(poses)):
            raise ValueError(f"backend returned poses of shape {poses.shape} (finite: "
                             f"{np.all(np.isfinite(poses))}), expected ({len(init)}, 4, 4) finite")
    except Exception as err:
        log.exception("refiner backend %s failed", name)
        raise FrameError("refiner_error", f"backend {name}: {type(err).__name__}: {err}") from err
    moved = ~np.all(poses == init, axis=(1, 2))  # poses a backend left alone stay bit-exact
    poses[moved] = snap_poses(poses[moved])
    result.poses = poses
    return result


def _merge(frame: Frame, keep: np.ndarray, pixels: np.ndarray, min_mask_pixels: int,
           sub: RefineResult | None) -> tuple[RefineResult, list[str]]:
    """All objects' RefineResult (the unrefined ones at their initial pose) and their flags."""
    m = len(frame.object_ids)
    flags = ["" if k else FLAG_TINY_MASK for k in keep]
    notes = ["" if k else f"{p} mask pixels with depth < min_mask_pixels {min_mask_pixels}"
             for k, p in zip(keep, pixels)]
    poses = np.array(frame.init_poses, dtype=np.float64, copy=True)
    chosen = np.zeros(m, dtype=np.int64)
    scores = np.full(m, np.nan)
    refined = np.zeros(m, dtype=bool)
    if sub is not None:
        idx = np.nonzero(keep)[0]
        poses[idx] = sub.poses
        chosen[idx] = np.asarray(sub.chosen_iteration, dtype=np.int64).reshape(-1)
        if sub.scores is not None:
            scores[idx] = np.asarray(sub.scores, dtype=np.float64).reshape(-1)
        rm = np.ones(len(idx), bool) if sub.refined_mask is None else np.asarray(sub.refined_mask, bool)
        refined[idx] = rm
        sub_notes = list(sub.notes) if len(sub.notes) == len(idx) else [""] * len(idx)
        for j, i in enumerate(idx):
            if not rm[j]:
                flags[i] = FLAG_NOT_REFINED
                notes[i] = sub_notes[j] or "backend did not refine it"
    merged = RefineResult(poses=poses, chosen_iteration=chosen, scores=None if np.all(np.isnan(scores)) else scores,
                          refined_mask=refined, notes=notes, timings_ms=dict(sub.timings_ms) if sub else {})
    return merged, flags


def _plausibility(frame: Frame, registry: ObjectRegistry, poses: np.ndarray) -> tuple[list[Any] | None,
                                                                                     np.ndarray | None]:
    """Plausibility records of ``poses`` and the plane they were judged against; (None, None) on failure."""
    try:
        from spore_core.assessment.plausibility import evaluate_frame

        fp = evaluate_frame(frame, registry, poses)
    except Exception:  # plausibility is a report, never a reason to lose the refined poses
        log.exception("plausibility evaluation failed")
        return None, None
    plane = fp.plane.plane if fp.plane is not None and fp.plane.ok else None
    return list(fp.objects), plane


def refine_frame(frame: Frame, backend: Refiner, registry: ObjectRegistry, *, min_mask_pixels: int = 50,
                 evaluate_plausibility: bool = True) -> FrameResult:
    """Refine every object of ``frame`` with ``backend``.

    Args:
        frame: decoded frame; every ``frame.object_ids`` entry must be in ``registry``.
        backend: the :class:`Refiner` (see :mod:`spore_core.refine.backends`).
        registry: id -> object model.
        min_mask_pixels: objects with fewer mask pixels of valid depth keep their initial pose, flagged
            :data:`FLAG_TINY_MASK` (a flag, not a rejection).
        evaluate_plausibility: classify the returned poses (plane fit + contacts) when the backend did not
            classify all of them.
    Raises:
        FrameError: ``refiner_error`` when the backend fails or returns unusable poses.
    """
    pixels = _observed_pixels(frame)
    keep = pixels >= min_mask_pixels
    t = time.perf_counter()
    sub = _call_backend(backend, frame, keep, registry) if keep.any() else None
    merged, flags = _merge(frame, keep, pixels, min_mask_pixels, sub)
    timings = {"refine": (time.perf_counter() - t) * 1000.0}
    t = time.perf_counter()
    plane = None
    if sub is not None and sub.plausibility is not None and keep.all():
        merged.plausibility = list(sub.plausibility)
        timings["plausibility"] = float(sub.timings_ms.get("plausibility", 0.0))  # the backend's own run
    elif evaluate_plausibility:
        merged.plausibility, plane = _plausibility(frame, registry, merged.poses)
    if plane is None and sub is not None and sub.plane is not None:
        plane = np.asarray(sub.plane, dtype=np.float64)
    merged.plane = plane
    timings["plausibility"] = timings.get("plausibility", 0.0) + (time.perf_counter() - t) * 1000.0
    return FrameResult(frame, merged, flags, timings, str(getattr(backend, "name", "?")))
