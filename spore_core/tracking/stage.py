"""Tracking as a stage of the refinement pipeline: what it does to a frame before and after the backend.

    observation --TrackingStage.before_refine--> RefineStep (the composed frame, the backend: the detection
                                                 backend when a detection names an object, else the tracking one)
                --refine_frame--> FrameResult --TrackingStage.after_refine--> the tracks advanced, lost objects
                                                                              reported at their last trusted pose

A late detection (:meth:`TrackingStage.late_detection`) is refined on its own frame's depth when that frame is one
of the :data:`RECENT_FRAMES` observations kept (as it would have been on time: with its mask, by the detection
backend) and handed to the tracker (:meth:`spore_core.tracking.tracker.Tracker.late_detection`).

Input that is used but looks wrong (mask ids without a track, late detections the stage cannot use, detections
that swap identities) is reported through ``warn(code, count, text)``: the pipeline counts it as
``warnings.<code>``. Objects whose identity is in doubt (:meth:`spore_core.tracking.tracker.Tracker.in_doubt`) are
flagged :data:`FLAG_IDENTITY_SWAP` (reported not refined: their diagnostics are not OK and /tf leaves them out).
"""

from __future__ import annotations

import collections
import time
from collections.abc import Callable

import numpy as np

from spore_core.frame import Frame
from spore_core.objects.registry import ObjectRegistry
from spore_core.refine.frame_refine import (
    FLAG_IDENTITY_SWAP,
    FLAG_LOST,
    FLAG_TINY_MASK,
    FrameResult,
    refine_frame,
)
from spore_core.refine.step import RefineStep
from spore_core.refiner_api import FrameError, Refiner, RejectReason
from spore_core.tracking.state import LOST, TRACK_STATES, TrackingParams
from spore_core.tracking.tracker import Tracker

#: decoded observations kept for detections that come late: 16 frames = about 1 s at 15 Hz
RECENT_FRAMES = 16

#: ``warn(code, count, text)``: input used but looking wrong, counted under ``code``
Warn = Callable[[str, int, str], None]
#: warning code of detections that put an id at another tracked object's place
IDENTITY_SWAP = "identity_swap"


def _ignore(code: str, n: int, text: str) -> None:
    """A ``warn`` that drops the warning."""


class TrackingStage:
    """The tracks of one camera stream and the two backends, between decoding and the outputs.

    Args:
        registry: id -> model (only ids it knows are tracked).
        params: tracking settings (the late detections' match to a kept frame uses these).
        refiner: the backend of frames a detection names objects in (and of late detections on their frame).
        tracking_refiner: the backend of frames without detections (default: ``refiner``).
        min_mask_pixels: as the pipeline's, for the late detections refined on their frame.
        warn: where input used but looking wrong is reported (module docstring).
    """

    def __init__(
        self,
        registry: ObjectRegistry,
        params: TrackingParams,
        refiner: Refiner,
        tracking_refiner: Refiner | None = None,
        *,
        min_mask_pixels: int = 50,
        warn: Warn = _ignore,
    ) -> None:
        self.registry = registry
        self.params = params
        self.refiner = refiner
        self.tracking_refiner = tracking_refiner or refiner
        self.tracker = Tracker(registry, params)
        self.min_mask_pixels = min_mask_pixels
        self.warn = warn
        self.recent: collections.deque[Frame] = collections.deque(maxlen=RECENT_FRAMES)
        self.late_unrefined = 0  # late detections whose frame was no longer kept: used as they came

    def reset(self) -> None:
        """Forget the kept observations and the tracks (a clock jump: the scene may have changed)."""
        self.recent.clear()
        self.tracker.reset()

    def late_detection(
        self,
        now: Frame,
        stamp_ns: int,
        labels: np.ndarray,
        ids: np.ndarray,
        poses: np.ndarray,
        class_ids: np.ndarray | None = None,
    ) -> None:
        """Hand the tracker a detection of an earlier frame stamped ``stamp_ns``: ``labels`` (H, W) its mask, ``ids``
        (K,) and ``poses`` (K, 4, 4) its objects and detector poses, metres, ``class_ids`` (K,) their classes when
        they are instances (None: each id its registry id); ``now`` the frame it came with (named in the
        warnings). Refined first on its frame when that frame is kept; a mask not the size of that frame is
        refused (as an on-time frame's ``size_mismatch``)."""
        within = self.params.late_match_s * 1e9
        then = min(self.recent, key=lambda f: abs(f.stamp_ns - stamp_ns), default=None)
        if then is None or abs(then.stamp_ns - stamp_ns) > within:
            self.late_unrefined += 1  # its frame is no longer kept: the poses are used as they are
        elif then.labels.shape != labels.shape:  # as an on-time frame's size_mismatch
            self.warn(
                "late_detection_size_mismatch",
                1,
                f"frame {now.stamp_ns}: late detection ignored: "
                f"its mask is {labels.shape[1]} x {labels.shape[0]} but its frame's depth image is "
                f"{then.labels.shape[1]} x {then.labels.shape[0]}",
            )
            return
        else:
            det = Frame(
                depth=then.depth,
                K=then.K,
                labels=labels,
                object_ids=ids,
                init_poses=poses,
                stamp_ns=then.stamp_ns,
                frame_id=then.frame_id,
                meta=dict(then.meta),
                class_ids=class_ids,
            )
            poses = refine_frame(
                det, self.refiner, self.registry, min_mask_pixels=self.min_mask_pixels, evaluate_plausibility=False
            ).result.poses
        known = self.registry if class_ids is None else self.registry.instances(ids, class_ids)
        unknown = [int(i) for i in ids if int(i) not in known]
        if unknown:
            self.warn(
                "late_detection_unknown_id",
                len(unknown),
                f"frame {now.stamp_ns}: late detection of "
                f"ids {unknown[:8]} the object registry does not know: not tracked",
            )
        self.tracker.late_detection(stamp_ns, ids, poses, class_ids)

    def before_refine(self, obs: Frame) -> RefineStep:
        """The step of observation ``obs`` (kept for a late detection of it): the frame the tracker composes
        (:meth:`spore_core.tracking.tracker.Tracker.compose`, the tracking backend's ``prefetch_normals`` started
        while the masks render), with poses classified and the lost objects unjudged.

        Raises:
            FrameError: ``no_objects``, nothing detected and nothing tracked.
        """
        self.recent.append(obs)  # the observation (depth, K), for a detection of it that comes late
        frame, detected, ignored = self.tracker.compose(obs, getattr(self.tracking_refiner, "prefetch_normals", None))
        if ignored:
            self.warn(
                "untracked_mask_id",
                ignored,
                f"frame {frame.stamp_ns}: {ignored} mask id(s) with neither initial poses nor a track were ignored",
            )
        swaps = self.tracker.swaps
        if swaps:
            self.warn(
                IDENTITY_SWAP,
                len(swaps),
                f"frame {frame.stamp_ns}: the detection puts ids {sorted(swaps)[:8]} at the places of tracked ids "
                f"{[swaps[i] for i in sorted(swaps)][:8]}: identities in doubt, not reported refined",
            )
        if len(frame.object_ids) == 0:
            raise FrameError(
                RejectReason.NO_OBJECTS, "tracking: no initial poses yet and nothing tracked", stamp_ns=frame.stamp_ns
            )
        backend = self.refiner if detected.any() else self.tracking_refiner
        return RefineStep(
            frame, backend, plausibility=True, unjudged=self.tracker.lost(frame.object_ids), detected=detected
        )

    def after_refine(self, step: RefineStep, fr: FrameResult, timings_ms: dict[str, float]) -> list[str]:
        """Advance the tracks on the backend's scores (the tracker scores the objects it gave none) and return the
        (M,) states (:data:`spore_core.tracking.state.TRACK_STATES`); the time it takes is ``timings_ms["track"]``.

        Lost objects are reported in ``fr`` at their last trusted pose, with score 0, flagged :data:`FLAG_LOST`
        (not refined: the pose is not the backend's) and an "unknown" plausibility record (the classes judged
        another pose in the frame an object is lost in, and a pose carried by the scene's motion after it, which
        nothing observes). The other objects whose identity is in doubt are flagged :data:`FLAG_IDENTITY_SWAP`."""
        t = time.perf_counter()
        from spore_core.assessment.plausibility import unknown_plausibility

        detected, r = step.detected, fr.result
        statuses = [p.status for p in r.plausibility] if r.plausibility is not None else ["unknown"] * len(detected)
        scores = np.full(len(detected), np.nan) if r.scores is None else np.asarray(r.scores, dtype=np.float64)
        up = self.tracker.update(
            fr.frame, r.poses, statuses, np.array([f == "" for f in fr.flags]), detected, scores=scores
        )
        lost = np.array(up.states) == LOST
        for i in np.nonzero(lost)[0]:
            if fr.flags[i] in ("", FLAG_TINY_MASK):  # refined and rejected, or left unlabelled by the tracker
                fr.flags[i] = FLAG_LOST
                r.notes[i] = "lost by tracking: reported at its last trusted pose, not refined"
            if r.plausibility is not None:
                r.plausibility[i] = unknown_plausibility(r.plausibility[i].obj_id, r.plausibility[i].name)
        for i in np.nonzero(self.tracker.in_doubt(fr.frame.object_ids))[0]:
            if fr.flags[i] == "":
                fr.flags[i] = FLAG_IDENTITY_SWAP
                r.notes[i] = "identity in doubt: a detection put this id, or another, at another tracked object's place"
        r.poses = up.poses
        scores = np.where(np.isnan(scores), up.scores, scores)
        r.scores = np.where(lost, 0.0, scores)
        timings_ms["track"] = (time.perf_counter() - t) * 1000.0
        return up.states

    def values(self, states: list[str] | None) -> dict[str, int]:
        """Node status values: objects per state in this frame's ``states`` (``track.<state>``) and, over the
        stage's life, ``track.losses`` (objects that became lost), ``track.reinits`` (of them
        ``track.late_reinits`` from late detections), ``track.late_unrefined`` (late detections whose own frame was
        no longer kept, used without the refinement on it) and ``track.expired`` (lost objects forgotten)."""
        states = states or []
        out = {f"track.{s}": sum(x == s for x in states) for s in TRACK_STATES}
        out.update(
            {
                "track.losses": self.tracker.losses,
                "track.reinits": self.tracker.reinits,
                "track.late_reinits": self.tracker.late_reinits,
                "track.late_unrefined": self.late_unrefined,
                "track.expired": self.tracker.expired,
            }
        )
        return out
