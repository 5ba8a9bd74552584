"""Tracking between detections: refine each object from its last refined pose, detect loss, re-initialise by id.

    observation (depth, K, the detector's mask and poses when this frame has them)
      --Tracker.compose--> Frame: detected objects at their detector poses, the other tracked objects at their
                           last poses moved by the scene's last motion (Tracker.predicted), labelled by the
                           given mask or by a mask rendered at those poses
      --refine_frame--> FrameResult
      --Tracker.update--> per-object state (tracking / lost / reinitialised), the tracks' new poses

Middleware-free: the node and ``spore replay`` run it through :class:`spore_ros.pipeline.RefinePipeline`.

Per-object state (:func:`next_state`): an object named by a detection is ``reinitialised`` (its track restarts
from the detector's pose); a tracked object whose refined pose is *suspect* (:func:`is_suspect`: rendering score
below ``min_score``, a per-frame pose step (from its start, :meth:`Tracker.predicted`) above ``max_step_m`` /
``max_step_deg``, a plausibility status in ``lost_statuses``, or no observed depth in its mask) for ``lost_after``
frames in a row is ``lost``; otherwise
``tracking``. ``lost`` holds until a detection names the object again: a lost object is still reported, at its
last trusted pose moved by the scene's motion since (where it was in the scene while the camera moves), flagged,
and is no longer refined (its rendered mask is left out). One lost for longer than
``lost_timeout_s`` is reported a last time and then forgotten (counted in ``Tracker.expired``): an object taken
away is not reported at its old place forever.

Late detections (:meth:`Tracker.late_detection`): a detector is slower than the camera, so its poses of frame t
usually arrive after frame t was tracked. They re-initialise the ids they name at the next frame, each moved by
the object's own tracked motion since t: ``T_now @ inv(T_t) @ D_t`` (the tracker's error at t, ``inv(D_t) @ T_t``,
is what the detection corrects, and it moves with the object). An object without a tracked pose near t (new, or
lost since) is moved by the scene's motion instead: that of the other objects' motions which best moves all their
origins (:func:`_scene_motion`), i.e. the camera's when most objects stand still; with nothing tracked at t the
detection's pose is used as it is.

Rendered masks (:func:`render_track_labels`): the tracked objects' models ray-cast at their last poses
(:func:`spore_core.scene.render.render_scene`, z-buffered, at every ``mask_stride``-th pixel), each silhouette
dilated by ``mask_dilation_px`` into unlabelled pixels and kept where the observed depth lies within
``mask_depth_gate_m`` of the rendered surface (so a removed object's mask is empty rather than the table behind it).
The casts are those of the ICP polish's visible sources at the same start poses (the same rays: the ray caster
keeps its last casts, so the polish does not cast again), and :meth:`Tracker.compose` hands the window the masks
can cover (:func:`render_window`) to a ``prefetch`` before rendering them: the pipeline starts the tracking
backend's observed normals there on the other core meanwhile.
"""

from __future__ import annotations

import collections
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from spore_core.frame import Frame, grow_window, label_ids, mask_window
from spore_core.geometry import axis_angle_to_matrix, invert_pose, matrix_to_quaternion, pose_change
from spore_core.objects.registry import ObjectRegistry
from spore_core.scene.render import project_bbox, render_scene, union_window

TRACKING, LOST, REINITIALISED = "tracking", "lost", "reinitialised"
#: per-object tracking states, as published (diagnostics key ``track_state``)
TRACK_STATES = (TRACKING, LOST, REINITIALISED)


@dataclass(frozen=True)
class TrackingParams:
    """Tracking settings (node parameters ``tracking.*``).

    Attributes:
        mask_dilation_px: pixels each rendered silhouette grows by (camera motion between frames).
        mask_depth_gate_m: a rendered-mask pixel is kept where |observed - rendered depth| is below this, metres.
        min_score: a refined pose whose rendering score (0..1) is below this is suspect.
        max_step_m, max_step_deg: a refined pose farther than either from its start (the last pose moved by the
            scene's motion, :attr:`predict_motion`) is suspect (metres, degrees).
        lost_statuses: plausibility statuses that make a pose suspect (e.g. ("intersecting",)).
        lost_after: suspect frames in a row that make an object lost (>= 1).
        min_mask_pixels: a tracked object with fewer rendered-mask pixels with depth is suspect (not observed).
        mask_stride: the masks are ray-cast at every n-th pixel row and column of each object's window, each ray
            standing for the n x n block below and right of it (2: a quarter of the rays, finer than the dilation;
            on 3 of ``bench/tracking.py``'s sequences, run through its functions, 146 -> 121 ms per tracked frame,
            ADD AUC 89.0 -> 88.9, the same losses flagged).
        lost_timeout_s: a lost object no detection names within this many seconds (of stamps) is forgotten after
            being reported lost in that frame; 0 = never.
        history: tracked poses kept per object for late detections (frames).
        late_match_s: a late detection is carried forward from the tracked pose nearest its stamp when that pose
            is at most this far from it, seconds.
        predict_motion: start each tracked object at its last pose moved by the scene's last motion (of the
            tracked objects' last frame-to-frame motions, the one that best moves all their origins,
            :func:`_scene_motion`: the camera's when most objects stand still; objects scored below
            ``min_score`` and those the backend left at their start do not vote), scaled to the time since; False:
            at its last pose. A camera orbiting at 30 deg/s moves a table object 3 cm a frame
            at 15 Hz, more than the finest ICP threshold of a small object (5 % of its diameter).
    """

    mask_dilation_px: int = 3
    mask_depth_gate_m: float = 0.03
    min_score: float = 0.35
    max_step_m: float = 0.04
    max_step_deg: float = 25.0
    lost_statuses: tuple[str, ...] = ("intersecting",)
    lost_after: int = 2
    min_mask_pixels: int = 50
    mask_stride: int = 2
    predict_motion: bool = True
    lost_timeout_s: float = 10.0
    history: int = 90
    late_match_s: float = 0.05

    def __post_init__(self) -> None:
        if self.mask_dilation_px < 0 or self.mask_depth_gate_m <= 0 or self.lost_after < 1:
            raise ValueError(f"need mask_dilation_px >= 0, mask_depth_gate_m > 0, lost_after >= 1; got {self}")
        if self.history < 1 or self.mask_stride < 1 or not self.late_match_s >= 0 or not self.lost_timeout_s >= 0:
            raise ValueError(
                f"need history >= 1, mask_stride >= 1, late_match_s >= 0 and lost_timeout_s >= 0; got {self}"
            )
        if not 0.0 <= self.min_score <= 1.0 or self.max_step_m <= 0 or self.max_step_deg <= 0:
            raise ValueError(f"need min_score in [0, 1], max_step_m > 0, max_step_deg > 0; got {self}")


@dataclass(frozen=True)
class Evidence:
    """What one frame says about a tracked object's refined pose.

    Attributes:
        score: rendering score in [0, 1] (NaN = not scored).
        step_m, step_deg: pose change from its last pose, metres and degrees.
        plausibility: plausibility status of the refined pose ("unknown" when not evaluated).
        observed: False when the object had too little observed depth to be refined.
        neighbour_to_blame: "intersecting" only with objects whose poses are worse (lower scores, or lost):
            the status does not make this pose suspect (:func:`exonerated_by_neighbours`).
    """

    score: float
    step_m: float
    step_deg: float
    plausibility: str = "unknown"
    observed: bool = True
    neighbour_to_blame: bool = False


@dataclass
class Track:
    """One tracked object.

    Attributes:
        obj_id: its id (the mask id).
        T_cam_obj: (4, 4) its pose in the last processed frame (the next frame's initial pose), metres.
        state: one of :data:`TRACK_STATES`.
        suspect_run: suspect frames in a row.
        T_trusted: (4, 4) its last pose that was not suspect, moved by the scene's motion since (reported while
            lost).
        stamp_ns: stamp of the last frame that updated it.
        history: (stamp_ns, (4, 4) pose) of the frames it was not lost in, oldest first (late detections).
        reinit_ns: stamp of the frame whose detection started it.
        lost_ns: stamp of the frame it became lost in (0 while not lost).
    """

    obj_id: int
    T_cam_obj: np.ndarray
    state: str = REINITIALISED
    suspect_run: int = 0
    T_trusted: np.ndarray = field(default_factory=lambda: np.eye(4))
    stamp_ns: int = 0
    history: collections.deque = field(default_factory=collections.deque)
    reinit_ns: int = 0
    lost_ns: int = 0

    def pose_near(self, stamp_ns: int, within_ns: int) -> np.ndarray | None:
        """The kept pose of the frame nearest ``stamp_ns`` when at most ``within_ns`` away, else None."""
        if not self.history:
            return None
        t, T = min(self.history, key=lambda h: abs(h[0] - stamp_ns))
        return T if abs(t - stamp_ns) <= within_ns else None


def is_suspect(ev: Evidence, p: TrackingParams) -> bool:
    """Whether ``ev`` makes a tracked pose untrustworthy (see the module docstring)."""
    if not ev.observed:
        return True
    if not np.isnan(ev.score) and ev.score < p.min_score:
        return True
    if not (ev.step_m <= p.max_step_m and ev.step_deg <= p.max_step_deg):  # NaN steps are suspect too
        return True
    return ev.plausibility in p.lost_statuses and not (ev.plausibility == "intersecting" and ev.neighbour_to_blame)


def exonerated_by_neighbours(
    models: list, poses: np.ndarray, statuses: list[str], scores: np.ndarray, lost: np.ndarray
) -> np.ndarray:
    """(M,) bool: objects flagged "intersecting" whose every intersecting neighbour (another object flagged so,
    their bounding spheres overlapping) is lost or scores lower: two objects refined into each other make both
    "intersecting", and the one the depth explains worse is the one whose pose is wrong. An object with no such
    neighbour (into the table, say) or with a better-scored one is not exonerated; NaN scores never compare lower.

    Args:
        models: the M objects; poses: (M, 4, 4) their poses, metres; statuses: (M,) plausibility statuses;
        scores: (M,) rendering scores (NaN = none); lost: (M,) bool, objects whose pose is not trusted.
    """
    M = len(models)
    out = np.zeros(M, dtype=bool)
    inter = np.array([s == "intersecting" for s in statuses], dtype=bool)
    if inter.sum() < 2:
        return out
    centre = np.stack([T[:3, :3] @ m.centroid + T[:3, 3] for m, T in zip(models, poses)])
    radius = np.array([m.radius for m in models])  # about the centroid
    near = np.linalg.norm(centre[:, None] - centre[None], axis=-1) < radius[:, None] + radius[None]
    for i in np.nonzero(inter)[0]:
        partners = np.nonzero(inter & near[i] & (np.arange(M) != i))[0]
        worse = lost[partners] | (scores[partners] < scores[i])  # NaN compares False
        out[i] = len(partners) > 0 and bool(worse.all())
    return out


def next_state(
    state: str, suspect_run: int, ev: Evidence | None, p: TrackingParams, reinit: bool = False
) -> tuple[str, int]:
    """(state, suspect_run) after one frame: ``reinit`` (a detection names the object) -> reinitialised; a lost
    object stays lost; otherwise lost once ``lost_after`` suspect frames came in a row, else tracking.
    ``ev`` None (reinit or lost only) is accepted."""
    if state not in TRACK_STATES:
        raise ValueError(f"state must be one of {TRACK_STATES}, got {state!r}")
    if reinit:
        return REINITIALISED, 0
    if state == LOST:
        return LOST, suspect_run
    if ev is None:
        raise ValueError("a tracked object needs evidence to update its state")
    run = suspect_run + 1 if is_suspect(ev, p) else 0
    return (LOST, run) if run >= p.lost_after else (TRACKING, run)


def _dilate(mask: np.ndarray, px: int) -> np.ndarray:
    if px <= 0:
        return mask
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1))
    return cv2.dilate(mask.astype(np.uint8), k).astype(bool)


def _scene_motion(before: np.ndarray, after: np.ndarray) -> int | None:
    """Index of the object whose motion ``after[i] @ inv(before[i])`` best moves every object: the lowest median
    distance, over the N objects, between its origin moved by that motion and where it is ``after`` (metres).

    ``before`` and ``after`` are (N, 4, 4) camera-from-object poses of the same objects at two times; the scene's
    motion is the camera's when most objects stand still. Scored on the objects' origins, so a spurious rotation
    (a can turned about its axis, which its depth cannot show) swings the origins of the others by its angle times
    their distance and loses, and a moved object, an outlier for the median, does not pull it. None for N = 0."""
    if len(before) == 0:
        return None
    M = after @ invert_pose(before)  # (N, 4, 4) candidates
    moved = np.einsum("cij,nj->cni", M[:, :3, :3], before[:, :3, 3]) + M[:, None, :3, 3]  # (C, N, 3)
    return int(np.argmin(np.median(np.linalg.norm(moved - after[None, :, :3, 3], axis=-1), axis=1)))


def _scaled_motion(M: np.ndarray, r: float) -> np.ndarray:
    """(4, 4) rigid motion ``M`` (camera frame, left-multiplied) scaled to ``r`` times itself: rotation angle and
    translation times ``r`` (exact for r = 1, first order otherwise; frames come at a steady rate)."""
    if r == 1.0:
        return M
    q = matrix_to_quaternion(M[:3, :3])
    s = np.linalg.norm(q[:3])
    out = np.eye(4)
    if s > 1e-12:
        out[:3, :3] = axis_angle_to_matrix(q[:3] / s, r * 2.0 * np.arctan2(s, q[3]))
    out[:3, 3] = r * M[:3, 3]
    return out


def render_window(
    models: list, poses: np.ndarray, K: np.ndarray, size: tuple[int, int], p: TrackingParams
) -> tuple[int, int, int, int] | None:
    """(v0, v1, u0, u1) window holding every pixel :func:`render_track_labels` can label for ``models`` at
    ``poses`` (K, 4, 4): their projected boxes (what :func:`render_scene` casts in) grown by ``mask_dilation_px``,
    clipped to the image; None when every box is empty (off-screen)."""
    win = union_window(project_bbox(m, T, K, size) for m, T in zip(models, poses))
    return None if win is None else grow_window(win, int(p.mask_dilation_px), size)


def render_track_labels(
    frame: Frame, registry: ObjectRegistry, ids: np.ndarray, poses: np.ndarray, p: TrackingParams
) -> np.ndarray:
    """(H, W) int32 labels of objects ``ids`` (K,) at ``poses`` (K, 4, 4) rendered with ``frame.K``: z-buffered
    silhouettes, each dilated by ``p.mask_dilation_px`` into unlabelled pixels (nearer objects first), kept where
    ``frame.depth`` is valid and within ``p.mask_depth_gate_m`` of the (dilated) rendered depth.

    Each object is worked on inside its silhouette's bounding box grown by the dilation radius (nothing outside it
    can change), not over the whole image."""
    from scipy.ndimage import find_objects

    H, W = frame.size
    out = np.zeros((H, W), np.int32)
    if len(ids) == 0:
        return out
    models = [registry[int(i)] for i in ids]
    r = render_scene(
        models, np.asarray(poses, dtype=np.float64), frame.K, (H, W), with_normals=False, stride=int(p.mask_stride)
    )
    boxes = find_objects(r.labels)  # boxes[id - 1]: the slices of label id, None where absent
    px = int(p.mask_dilation_px)
    windows, medians = [], []
    for m in models:
        box = boxes[m.id - 1] if m.id <= len(boxes) else None
        if box is None:
            windows.append(None)
            medians.append(np.inf)
            continue
        v0, v1, u0, u1 = grow_window((box[0].start, box[0].stop, box[1].start, box[1].stop), px, (H, W))
        win = (slice(v0, v1), slice(u0, u1))
        windows.append(win)
        medians.append(np.median(r.depth[win][r.labels[win] == m.id]))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1)) if px > 0 else None
    for j in np.argsort(medians):
        win = windows[j]
        if win is None:
            continue
        lab, dep, obs, dst = r.labels[win], r.depth[win], frame.depth[win], out[win]
        own = lab == models[j].id
        grown = _dilate(own, px) & ((dst == 0) & ((lab == 0) | own))
        ref = np.where(own, dep, 0.0).astype(np.float32)
        if kernel is not None:  # the ring takes the nearest rendered depth around it
            ref = np.where(own, ref, cv2.dilate(ref, kernel))
        keep = grown & (obs > 0) & (np.abs(obs - ref) < p.mask_depth_gate_m)
        dst[keep] = models[j].id
    return out


class Tracker:
    """Tracks of the objects of one camera stream (see the module docstring).

    Args:
        registry: id -> model (only ids it knows are tracked).
        params: :class:`TrackingParams`.
    """

    def __init__(self, registry: ObjectRegistry, params: TrackingParams | None = None) -> None:
        self.registry = registry
        self.params = params or TrackingParams()
        self.tracks: dict[int, Track] = {}
        self.losses = 0  # transitions to lost
        self.reinits = 0  # objects re-initialised by a detection
        self.late_reinits = 0  # of those, from a late detection
        self.expired = 0  # lost objects forgotten after lost_timeout_s
        self._late: dict[int, np.ndarray] = {}  # id -> pose for the next frame, from late detections
        self._motion: tuple[np.ndarray, int] | None = None  # the scene's last frame-to-frame motion, over ns

    def reset(self) -> None:
        """Forget every track (a clock jump: the scene may have changed)."""
        self.tracks.clear()
        self._late.clear()
        self._motion = None

    def predicted(self, track: Track, stamp_ns: int) -> np.ndarray:
        """(4, 4) start of ``track`` at ``stamp_ns``: its last pose moved by the scene's last motion scaled to the
        time since (:attr:`TrackingParams.predict_motion`), or the last pose (no motion yet, prediction off, or more
        than 3 motion intervals since: a gap is no steady motion)."""
        if not self.params.predict_motion or self._motion is None:
            return track.T_cam_obj
        M, dt = self._motion
        r = (stamp_ns - track.stamp_ns) / dt
        return _scaled_motion(M, r) @ track.T_cam_obj if 0.0 < r <= 3.0 else track.T_cam_obj

    def late_detection(self, stamp_ns: int, ids: np.ndarray, poses: np.ndarray) -> int:
        """Detector poses ``poses`` (K, 4, 4) of ids ``ids`` (K,) for an earlier frame stamped ``stamp_ns``: each
        known id is re-initialised at the next :meth:`compose` (a detection of that frame itself wins) from its pose
        carried forward by the track's motion since ``stamp_ns`` (module docstring). An id whose track a detection
        of a frame at or after ``stamp_ns`` started is left alone (that detection is newer). Returns the number of
        ids taken."""
        within = int(self.params.late_match_s * 1e9)
        then_now = {}  # id -> (T_then, T_now) of the objects tracked at stamp_ns and now
        for obj_id, tr in self.tracks.items():
            then = None if tr.state == LOST else tr.pose_near(int(stamp_ns), within)
            if then is not None:
                then_now[obj_id] = (then, tr.T_cam_obj)
        motion = {i: now @ invert_pose(then) for i, (then, now) in then_now.items()}
        k = _scene_motion(
            np.array([t for t, _ in then_now.values()]).reshape(-1, 4, 4),
            np.array([n for _, n in then_now.values()]).reshape(-1, 4, 4),
        )
        scene = None if k is None else list(motion.values())[k]
        taken = 0
        for obj_id, D in zip((int(i) for i in ids), np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)):
            tr = self.tracks.get(obj_id)
            if obj_id not in self.registry or (tr is not None and tr.reinit_ns >= stamp_ns):
                continue
            M = motion.get(obj_id, scene)
            self._late[obj_id] = D.copy() if M is None else M @ D
            taken += 1
        return taken

    def compose(
        self, obs: Frame, prefetch: Callable[[Frame, tuple[int, int, int, int]], Any] | None = None
    ) -> tuple[Frame, np.ndarray, int]:
        """The frame to refine from an observation.

        Args:
            obs: depth, K, labels (the given mask, or all 0 without one), and the detections of this frame as
                ``object_ids`` / ``init_poses`` (empty without an initial_poses message).
            prefetch: for a frame without detections whose masks are rendered, called as ``prefetch(obs, window)``
                before rendering them, ``window`` (v0, v1, u0, u1) holding every pixel the frame will label; what
                it returns (e.g. the tracking backend's :class:`spore_core.frame.PrefetchedNormals`, started on the
                other core while this one renders) becomes the frame's ``normals``.
        Returns:
            (frame, detected (M,) bool, ignored): the frame holds the detected objects at their detector poses and
            every other track at its predicted pose (:meth:`predicted`; lost ones unlabelled, so they pass
            through); tracked objects
            the given mask does not label get their rendered mask where it is 0 (so do late detections, at their
            carried-forward pose, which count as detected); ``ignored`` counts mask ids
            with neither a detection nor a track (their pixels are cleared).
        """
        det = {int(i): T for i, T in zip(obs.object_ids, obs.init_poses)}
        late = {i: T for i, T in self._late.items() if i not in det}  # this frame's own detection wins
        self._late.clear()
        self.late_reinits += len(late)
        det.update(late)
        labels = np.asarray(obs.labels).astype(np.int32, copy=True)
        given = set(label_ids(labels).tolist())
        tracked = {i: t for i, t in self.tracks.items() if i not in det}
        stray = [i for i in given if i not in det and (i not in tracked or tracked[i].state == LOST)]
        if stray:
            labels[np.isin(labels, stray)] = 0
        start = {**{i: self.predicted(t, obs.stamp_ns) for i, t in tracked.items() if t.state != LOST}, **late}
        render = [i for i in sorted(start) if i not in given and i in self.registry]
        normals = None
        if render:
            poses = np.stack([start[i] for i in render])
            if prefetch is not None and not det:  # the rendered masks and the given ones kept
                win = union_window(
                    [
                        render_window([self.registry[i] for i in render], poses, obs.K, obs.size, self.params),
                        mask_window(labels > 0),
                    ]
                )
                if win is not None:
                    normals = prefetch(obs, win)
            r = render_track_labels(obs, self.registry, np.array(render), poses, self.params)
            free = labels == 0
            labels[free] = r[free]
        ids = np.array(sorted(set(det) | set(tracked)), dtype=np.int64)
        init = (
            np.stack(
                [
                    det[i] if i in det else start[i] if i in start else self.predicted(tracked[i], obs.stamp_ns)
                    for i in ids
                ]
            )
            if len(ids)
            else np.zeros((0, 4, 4))
        )
        detected = np.array([int(i) in det for i in ids], dtype=bool)
        frame = Frame(
            depth=obs.depth,
            K=obs.K,
            labels=labels,
            object_ids=ids,
            init_poses=init,
            stamp_ns=obs.stamp_ns,
            frame_id=obs.frame_id,
            meta=dict(obs.meta),
            normals=normals,
        )
        n_ignored = sum(1 for i in stray if i not in tracked)
        return frame, detected, n_ignored

    def lost(self, ids: np.ndarray) -> np.ndarray:
        """(M,) bool: which of the object ``ids`` (M,) are tracked and lost (before this frame's update)."""
        return np.array([int(i) in self.tracks and self.tracks[int(i)].state == LOST for i in ids], dtype=bool)

    def update(
        self,
        frame: Frame,
        poses: np.ndarray,
        statuses: list[str],
        refined: np.ndarray,
        detected: np.ndarray,
        scores: np.ndarray | None = None,
    ) -> TrackUpdate:
        """Advance every object of ``frame`` by one frame.

        Args:
            frame: the composed frame (:meth:`compose`); poses: (M, 4, 4) refined poses, metres.
            statuses: (M,) plausibility statuses of ``poses``; refined: (M,) bool, objects the backend refined;
            detected: (M,) bool, objects named by a detection.
            scores: (M,) rendering scores of ``poses`` the backend computed (the scene's, all objects rendered
                together; NaN or None where it has none): the tracked objects without one are scored here
                (:func:`track_scores`).
        Returns:
            the :class:`TrackUpdate`: states, the poses to report (a lost object's last trusted pose) and the
            rendering scores of the tracked objects.
        """
        p = self.params
        out_poses = np.array(poses, dtype=np.float64, copy=True)
        step_m, step_deg = pose_change(frame.init_poses, out_poses)
        live = np.array(
            [
                not d and int(i) in self.tracks and self.tracks[int(i)].state != LOST
                for i, d in zip(frame.object_ids, detected)
            ],
            dtype=bool,
        )
        given = np.full(len(live), np.nan) if scores is None else np.asarray(scores, dtype=np.float64)
        scores = np.where(live, given, np.nan)
        missing = live & np.isnan(scores)
        if missing.any():
            scores[missing] = track_scores(frame, self.registry, out_poses, missing)[missing]
        lost = self.lost(frame.object_ids)
        known = [int(i) in self.registry for i in frame.object_ids]
        exonerated = np.zeros(len(live), dtype=bool)
        if all(known):
            exonerated = exonerated_by_neighbours(
                [self.registry[int(i)] for i in frame.object_ids], out_poses, [str(x) for x in statuses], scores, lost
            )
        states, motions = [], []
        for i, obj_id in enumerate(int(x) for x in frame.object_ids):
            tr = self.tracks.get(obj_id)
            if detected[i] or tr is None:
                if obj_id not in self.registry:
                    states.append(REINITIALISED)
                    continue
                tr = self.tracks[obj_id] = Track(
                    obj_id, out_poses[i].copy(), T_trusted=out_poses[i].copy(), reinit_ns=int(frame.stamp_ns)
                )
                self.reinits += 1
                state, run = next_state(tr.state, 0, None, p, reinit=True)
            else:
                # the last trusted pose moves with the scene, as the start did (a lost one is its start)
                tr.T_trusted = frame.init_poses[i] @ invert_pose(tr.T_cam_obj) @ tr.T_trusted
                ev = Evidence(
                    float(scores[i]),
                    float(step_m[i]),
                    float(step_deg[i]),
                    str(statuses[i]),
                    bool(refined[i]),
                    bool(exonerated[i]),
                )
                state, run = next_state(tr.state, tr.suspect_run, None if tr.state == LOST else ev, p)
                if state == LOST:
                    if tr.state != LOST:
                        self.losses += 1
                        tr.lost_ns = int(frame.stamp_ns)
                    out_poses[i] = tr.T_trusted
                elif run == 0:
                    tr.T_trusted = out_poses[i].copy()
                # tracked in both frames, explaining the depth (its score), and moved by the backend: a pose it
                # kept at its start repeats the predicted motion, and would vote for it again however wrong it was
                if (
                    live[i]
                    and state != LOST
                    and not scores[i] < p.min_score
                    and frame.stamp_ns > tr.stamp_ns
                    and not np.array_equal(out_poses[i], frame.init_poses[i])
                ):
                    motions.append((tr.T_cam_obj, out_poses[i], frame.stamp_ns - tr.stamp_ns))
            tr.state, tr.suspect_run, tr.stamp_ns = state, run, frame.stamp_ns
            tr.T_cam_obj = out_poses[i].copy()
            if state != LOST:
                tr.history.append((int(frame.stamp_ns), tr.T_cam_obj))
                while len(tr.history) > p.history:
                    tr.history.popleft()
            elif p.lost_timeout_s > 0 and frame.stamp_ns - tr.lost_ns > p.lost_timeout_s * 1e9:
                del self.tracks[obj_id]  # reported lost in this frame, then forgotten
                self.expired += 1
            states.append(state)
        if motions:  # a frame of re-initialised (a detection) or unmoved objects only keeps the last motion
            before, after, dt = motions[
                _scene_motion(np.stack([m[0] for m in motions]), np.stack([m[1] for m in motions]))
            ]
            self._motion = (after @ invert_pose(before), dt)
        return TrackUpdate(states, out_poses, scores)


@dataclass
class TrackUpdate:
    """One frame's tracking outcome, in ``frame.object_ids`` order.

    Attributes:
        states: (M,) one of :data:`TRACK_STATES`.
        poses: (M, 4, 4) poses to report, metres (lost objects: their last trusted pose).
        scores: (M,) rendering scores of the tracked objects' refined poses, NaN for the others.
    """

    states: list[str]
    poses: np.ndarray
    scores: np.ndarray


def track_scores(frame: Frame, registry: ObjectRegistry, poses: np.ndarray, which: np.ndarray) -> np.ndarray:
    """(M,) rendering scores (:func:`spore_core.assessment.scoring.score_candidates`) of ``poses`` (M, 4, 4) for
    the objects ``which`` (M,) bool, NaN for the others: the same score whatever the backend."""
    from spore_core.assessment.scoring import score_candidates

    out = np.full(len(frame.object_ids), np.nan)
    idx = np.nonzero(which)[0]
    if len(idx):
        models = [registry[int(frame.object_ids[i])] for i in idx]
        out[idx] = score_candidates(frame, models, poses[idx][None])[0]
    return out
