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
from spore_core.refiner_api import Refiner, RefineResult
from spore_core.text import bounded

log = logging.getLogger("spore_core.refine")

#: per-object flags (:attr:`FrameResult.flags`): "" = refined; every other object keeps its initial pose
FLAG_TINY_MASK = "tiny_mask"  # too few mask pixels with valid depth
FLAG_NOT_REFINED = "not_refined"  # the backend left it (e.g. too few observed points)
FLAG_UNKNOWN_ID = "unknown_id"  # its id is not in the object registry
FLAG_BACKEND_FAILED = "backend_failed"  # the backend raised or returned unusable poses for it
FLAG_LOST = "lost"  # tracking reports it lost: at its last trusted pose, not the refined one (spore_core.tracking)
#: tracking: a detection put its id, or another id, at another tracked object's place (spore_core.tracking.identity)
FLAG_IDENTITY_SWAP = "identity_swap"
FLAGS = ("", FLAG_TINY_MASK, FLAG_NOT_REFINED, FLAG_UNKNOWN_ID, FLAG_BACKEND_FAILED, FLAG_LOST, FLAG_IDENTITY_SWAP)
#: model surface points projected per object for :func:`init_mask_fraction`
MASK_FRACTION_POINTS = 256
#: longest text of an exception kept in a note (a backend's message can hold whole arrays)
MAX_NOTE_CHARS = 200

#: grid (metres / quaternion units) refined poses are reported on, see :func:`snap_poses`
POSE_GRID = 1e-7


def snap_poses(T_cam_obj: np.ndarray, grid: float = POSE_GRID) -> np.ndarray:
    """(M, 4, 4) rigid camera-from-object poses -> the same poses with translation (metres) and (w >= 0)
    quaternion rounded to ``grid``.

    Applied by :func:`refine_frame` to the poses a backend moved (unchanged ones stay bit-exact).

    Backends need not be bit-reproducible: a sum taken in thread order (Open3D's ICP on several threads, which
    the ICP backends avoid by running it on one) makes two runs on one frame differ by ~1e-13. Reporting poses
    on a 1e-7 grid (0.1 um, ~1e-5 deg) makes replays byte-identical (a value would need to sit within 1e-13 of
    a grid midpoint to flip).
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
        flags: (M,) one of :data:`FLAGS` ("" = refined).
        init_in_mask: (M,) share of each model's surface points that, projected under the initial pose, fall
            inside the object's own mask (:func:`init_mask_fraction`); NaN for unknown ids.
        timings_ms: "refine" and "plausibility" wall times, milliseconds (the backend's own stages are in
            ``result.timings_ms``).
        backend: the backend's name.
    """

    frame: Frame
    result: RefineResult
    flags: list[str]
    timings_ms: dict[str, float] = field(default_factory=dict)
    backend: str = "?"
    init_in_mask: np.ndarray | None = None


def _backend_result(backend: Refiner, frame: Frame, keep: np.ndarray, registry: ObjectRegistry) -> RefineResult:
    """The backend's result on the objects ``keep`` of ``frame``, checked; raises what the backend raised or a
    ValueError for unusable poses."""
    sub = frame.subset(keep)
    init = sub.init_poses
    result = backend.refine(sub, registry)
    poses = np.array(result.poses, dtype=np.float64)  # a copy: snapped in place below
    if poses.shape != (len(init), 4, 4) or not np.all(np.isfinite(poses)):
        raise ValueError(
            f"backend returned poses of shape {poses.shape} (finite: "
            f"{np.all(np.isfinite(poses))}), expected ({len(init)}, 4, 4) finite"
        )
    moved = ~np.all(poses == init, axis=(1, 2))  # poses a backend left alone stay bit-exact
    poses[moved] = snap_poses(poses[moved])
    result.poses = poses
    return result


def _call_backend(
    backend: Refiner, frame: Frame, keep: np.ndarray, registry: ObjectRegistry
) -> tuple[RefineResult | None, np.ndarray, list[str]]:
    """The backend on the objects ``keep`` together; when that fails, on each alone, so that one object the
    backend cannot handle does not cost the others. Returns (result on the objects that worked or None,
    (M,) bool those objects, (M,) failure notes ("" where none))."""
    name = getattr(backend, "name", "?")
    failed = [""] * len(keep)
    try:
        return _backend_result(backend, frame, keep, registry), keep, failed
    except Exception as err:  # a backend bug must not lose the frame
        log.exception("refiner backend %s failed on frame %d; retrying object by object", name, frame.stamp_ns)
        if keep.sum() == 1:
            failed[int(np.argmax(keep))] = bounded(
                f"backend {name} failed: {type(err).__name__}: {err}", MAX_NOTE_CHARS
            )
            return None, np.zeros_like(keep), failed
    ok = keep.copy()
    for i in np.nonzero(keep)[0]:
        one = np.zeros_like(keep)
        one[i] = True
        try:
            _backend_result(backend, frame, one, registry)
        except Exception as err:  # noqa: BLE001
            ok[i] = False
            failed[i] = bounded(f"backend {name} failed: {type(err).__name__}: {err}", MAX_NOTE_CHARS)
    if not ok.any():
        return None, ok, failed
    try:  # the objects that work alone, together again (the scene context of a joint refinement)
        return _backend_result(backend, frame, ok, registry), ok, failed
    except Exception as err:  # they fail only together: keep all of them unrefined
        log.exception("refiner backend %s failed on the objects that work alone", name)
        note = bounded(
            f"backend {name} failed on the frame's objects together: {type(err).__name__}: {err}", MAX_NOTE_CHARS
        )
        return None, np.zeros_like(keep), [note if k else f for k, f in zip(keep, failed)]


def init_mask_fraction(frame: Frame, registry: ObjectRegistry, n_points: int = MASK_FRACTION_POINTS) -> np.ndarray:
    """(M,) share of each object's model surface points that, projected with ``frame.K`` under its initial pose
    ``T_cam_obj``, land on a pixel of its own mask (points behind the camera or outside the image count as
    outside). About the visible share of the silhouette for a good initial pose; near 0 for a pose given to the
    wrong object (poses sent in the wrong order) or far off. NaN for ids not in ``registry``."""
    out = np.full(len(frame.object_ids), np.nan)
    h, w = frame.labels.shape
    for i, (obj_id, T) in enumerate(zip(frame.object_ids, frame.init_poses)):
        if int(obj_id) not in registry:
            continue
        pts = registry[int(obj_id)].points
        p_obj = pts[:: max(1, len(pts) // n_points)]
        p_cam = p_obj @ T[:3, :3].T + T[:3, 3]
        z = p_cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            uf = frame.K[0, 0] * p_cam[:, 0] / z + frame.K[0, 2] + 0.5
            vf = frame.K[1, 1] * p_cam[:, 1] / z + frame.K[1, 2] + 0.5
        inside = (z > 1e-6) & (uf >= 0) & (uf < w) & (vf >= 0) & (vf < h)  # False for NaN / inf
        hit = np.zeros(len(z), bool)
        hit[inside] = frame.labels[vf[inside].astype(np.int64), uf[inside].astype(np.int64)] == obj_id
        out[i] = float(hit.mean()) if len(z) else np.nan
    return out


def _initial_flags(
    frame: Frame, known: np.ndarray, pixels: np.ndarray, min_mask_pixels: int, failed: list[str]
) -> tuple[list[str], list[str]]:
    """(M,) flags and notes of the objects not given to (or lost by) the backend; "" for the others."""
    flags, notes = [], []
    for obj_id, k, p, f in zip(frame.object_ids, known, pixels, failed):
        if not k:
            flags.append(FLAG_UNKNOWN_ID)
            notes.append(f"id {int(obj_id)} is not in the object registry")
        elif p < min_mask_pixels:
            flags.append(FLAG_TINY_MASK)
            notes.append(f"{p} mask pixels with depth < min_mask_pixels {min_mask_pixels}")
        elif f:
            flags.append(FLAG_BACKEND_FAILED)
            notes.append(f)
        else:
            flags.append("")
            notes.append("")
    return flags, notes


def _merge(
    frame: Frame, keep: np.ndarray, flags: list[str], notes: list[str], sub: RefineResult | None
) -> RefineResult:
    """All objects' RefineResult (the ones not in ``keep`` at their initial pose); ``flags`` / ``notes`` of the
    objects the backend passed through are set here."""
    m = len(frame.object_ids)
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
    return RefineResult(
        poses=poses,
        chosen_iteration=chosen,
        scores=None if np.all(np.isnan(scores)) else scores,
        refined_mask=refined,
        notes=notes,
        timings_ms=dict(sub.timings_ms) if sub else {},
    )


def _unknown(registry: ObjectRegistry, obj_id: int) -> Any:
    """The "unknown" plausibility record of ``obj_id`` (named when the registry knows it)."""
    from spore_core.assessment.plausibility import unknown_plausibility

    return unknown_plausibility(obj_id, registry[obj_id].name if obj_id in registry else "")


def _plausibility(
    frame: Frame, registry: ObjectRegistry, poses: np.ndarray, known: np.ndarray, plane: np.ndarray | None = None
) -> tuple[list[Any] | None, np.ndarray | None]:
    """Plausibility records of ``poses``, the objects ``known`` judged together (the others: "unknown"), and the
    plane they were judged against (``plane`` when given: the backend's, fitted on the same frame; else fitted);
    (None, None) on failure."""
    try:
        from spore_core.assessment.plausibility import evaluate_frame

        fp = evaluate_frame(frame.subset(known), registry, poses[known], plane=plane)
    except Exception:  # plausibility is a report, never a reason to lose the refined poses
        log.exception("plausibility evaluation failed")
        return None, None
    records = iter(fp.objects)
    out = [next(records) if k else _unknown(registry, int(i)) for i, k in zip(frame.object_ids, known)]
    plane = fp.plane.plane if fp.plane is not None and fp.plane.ok else None
    return out, plane


def frame_registry(registry: ObjectRegistry, frame: Frame) -> ObjectRegistry:
    """The registry the frame's objects are looked up in: ``registry`` itself, or, when the objects are instances
    (``frame.class_ids``), instance id -> its class's model (:meth:`ObjectRegistry.instances`)."""
    return registry if frame.class_ids is None else registry.instances(frame.object_ids, frame.class_ids)


def refine_frame(
    frame: Frame,
    backend: Refiner,
    registry: ObjectRegistry,
    *,
    min_mask_pixels: int = 50,
    evaluate_plausibility: bool = True,
    unjudged: np.ndarray | None = None,
) -> FrameResult:
    """Refine every object of ``frame`` with ``backend``.

    Args:
        frame: decoded frame.
        backend: the :class:`Refiner` (see :mod:`spore_core.refine.backends`).
        registry: id -> object model; the objects of a frame of instances are looked up by their class
            (:func:`frame_registry`), and the backend is given the instances' registry.
        min_mask_pixels: objects with fewer mask pixels of valid depth keep their initial pose, flagged
            :data:`FLAG_TINY_MASK` (a flag, not a rejection).
        evaluate_plausibility: classify the returned poses (plane fit + contacts) when the backend did not
            classify all of them.
        unjudged: (M,) bool, objects that, when not given to the backend, are neither classified nor obstacles of
            the others (tracking's lost objects, whose poses nothing observes): "unknown" records. Given to the
            backend (a detection names it again), an object is judged as any other. None = none.
    Objects whose id is not in ``registry``, objects with too little depth, and objects the backend fails on
    (it raises or returns unusable poses: the backend is then retried object by object) keep their initial pose,
    flagged; the others are refined. Never raises for a backend failure.
    """
    registry = frame_registry(registry, frame)
    known = np.array([int(i) in registry for i in frame.object_ids], dtype=bool)
    pixels = frame.valid_pixel_counts()
    keep = known & (pixels >= min_mask_pixels)
    t = time.perf_counter()
    sub, keep, failed = _call_backend(backend, frame, keep, registry) if keep.any() else (None, keep, [""] * len(keep))
    flags, notes = _initial_flags(frame, known, pixels, min_mask_pixels, failed)
    merged = _merge(frame, keep, flags, notes, sub)
    timings = {"refine": (time.perf_counter() - t) * 1000.0}
    t = time.perf_counter()
    plane = None
    judged = known if unjudged is None else known & ~(np.asarray(unjudged, dtype=bool) & ~keep)
    if sub is not None and sub.plausibility is not None and (keep | ~judged).all():
        # the backend classified every object to judge (together, without the others as obstacles)
        records = iter(sub.plausibility)
        merged.plausibility = [
            next(records) if k else _unknown(registry, int(i)) for i, k in zip(frame.object_ids, keep)
        ]
        timings["plausibility"] = float(sub.timings_ms.get("plausibility", 0.0))  # the backend's own run
    elif evaluate_plausibility and judged.any():
        merged.plausibility, plane = _plausibility(
            frame, registry, merged.poses, judged, None if sub is None else sub.plane
        )
    if plane is None and sub is not None and sub.plane is not None:
        plane = np.asarray(sub.plane, dtype=np.float64)
    merged.plane = plane
    timings["plausibility"] = timings.get("plausibility", 0.0) + (time.perf_counter() - t) * 1000.0
    return FrameResult(
        frame, merged, flags, timings, str(getattr(backend, "name", "?")), init_mask_fraction(frame, registry)
    )
