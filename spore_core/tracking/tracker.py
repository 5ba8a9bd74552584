"""The tracks of one camera stream: refine each object from its last refined pose, detect loss, re-initialise by id.

    observation (depth, K, the detector's mask and poses when this frame has them)
      --Tracker.compose--> Frame: detected objects at their detector poses, the other tracked objects at their
                           last poses moved by the scene's last motion (Tracker.predicted), labelled by the
                           given mask or by a mask rendered at those poses (spore_core.tracking.masks)
      --refine_frame--> FrameResult
      --Tracker.update--> per-object state (spore_core.tracking.state), the tracks' new poses

Late detections (:meth:`Tracker.late_detection`): a detector is slower than the camera, so its poses of frame t
usually arrive after frame t was tracked. They re-initialise the ids they name at the next frame, each moved by
the object's own tracked motion since t: ``T_now @ inv(T_t) @ D_t`` (the tracker's error at t, ``inv(D_t) @ T_t``,
is what the detection corrects, and it moves with the object). An object without a tracked pose near t (new, or
lost since) is moved by the scene's motion instead: that of the other objects' motions which best moves all their
origins (:func:`spore_core.tracking.motion.scene_motion`), i.e. the camera's when most objects stand still; with
nothing tracked at t the detection's pose is used as it is.

Instances (a detections input: ``Frame.class_ids``): each track keeps its class, every model is looked up under
the instance id (:meth:`spore_core.objects.registry.ObjectRegistry.instances`), and the composed frame carries the
classes. A detection that puts an id at another tracked object's place (:mod:`spore_core.tracking.identity`) is not
taken the first time: those ids are tracked on, and they and the objects whose place they took are in doubt
(:meth:`Tracker.in_doubt`) until a detection agrees with their tracks; a second such detection of an id in doubt
in a row is taken (the tracks may be the wrong ones).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from spore_core.frame import Frame, label_ids, mask_window
from spore_core.geometry import invert_pose, pose_change
from spore_core.objects.registry import ObjectRegistry
from spore_core.refine.frame_refine import frame_registry
from spore_core.scene.render import union_window
from spore_core.tracking.identity import identity_swaps
from spore_core.tracking.masks import render_track_labels, render_window
from spore_core.tracking.motion import scaled_motion, scene_motion
from spore_core.tracking.state import (
    LOST,
    REINITIALISED,
    Evidence,
    Track,
    TrackingParams,
    exonerated_by_neighbours,
    next_state,
)


class Tracker:
    """Tracks of the objects of one camera stream (see the module docstring).

    Args:
        registry: id -> model (only ids it knows are tracked, or instances of the classes it knows).
        params: :class:`TrackingParams`.

    Attributes:
        swaps: the last composed frame's identity swaps, detected id -> the tracked id whose place it took.
    """

    def __init__(self, registry: ObjectRegistry, params: TrackingParams | None = None) -> None:
        self.registry = registry
        self.params = params or TrackingParams()
        self.tracks: dict[int, Track] = {}
        self.losses = 0  # transitions to lost
        self.reinits = 0  # objects re-initialised by a detection
        self.late_reinits = 0  # of those, from a late detection
        self.expired = 0  # lost objects forgotten after lost_timeout_s
        self.identity_swaps = 0  # detected ids put at another tracked object's place
        self.swaps: dict[int, int] = {}
        self._late: dict[int, np.ndarray] = {}  # id -> pose for the next frame, from late detections
        self._late_class: dict[int, int] = {}  # id -> its class, of the late detections of instances
        self._doubt: set[int] = set()  # ids whose identity is in doubt (in_doubt)
        self._motion: tuple[np.ndarray, int] | None = None  # the scene's last frame-to-frame motion, over ns

    def reset(self) -> None:
        """Forget every track (a clock jump: the scene may have changed)."""
        self.tracks.clear()
        self._late.clear()
        self._late_class.clear()
        self._doubt.clear()
        self.swaps = {}
        self._motion = None

    def predicted(self, track: Track, stamp_ns: int) -> np.ndarray:
        """(4, 4) start of ``track`` at ``stamp_ns``: its last pose moved by the scene's last motion scaled to the
        time since (:attr:`TrackingParams.predict_motion`), or the last pose (no motion yet, prediction off, or more
        than 3 motion intervals since: a gap is no steady motion)."""
        if not self.params.predict_motion or self._motion is None:
            return track.T_cam_obj
        M, dt = self._motion
        r = (stamp_ns - track.stamp_ns) / dt
        return scaled_motion(M, r) @ track.T_cam_obj if 0.0 < r <= 3.0 else track.T_cam_obj

    def late_detection(
        self, stamp_ns: int, ids: np.ndarray, poses: np.ndarray, class_ids: np.ndarray | None = None
    ) -> int:
        """Detector poses ``poses`` (K, 4, 4) of ids ``ids`` (K,) (instances of classes ``class_ids`` (K,), None:
        each id its own registry id) for an earlier frame stamped ``stamp_ns``: each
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
        k = scene_motion(
            np.array([t for t, _ in then_now.values()]).reshape(-1, 4, 4),
            np.array([n for _, n in then_now.values()]).reshape(-1, 4, 4),
        )
        scene = None if k is None else list(motion.values())[k]
        taken = 0
        classes = ids if class_ids is None else class_ids
        known = self.registry.instances(ids, classes)
        for obj_id, cls, D in zip(
            (int(i) for i in ids), (int(c) for c in classes), np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
        ):
            tr = self.tracks.get(obj_id)
            if obj_id not in known or (tr is not None and tr.reinit_ns >= stamp_ns):
                continue
            M = motion.get(obj_id, scene)
            self._late[obj_id] = D.copy() if M is None else M @ D
            self._late_class[obj_id] = cls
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
        det, late, classes = self._detections(obs)
        labels = np.asarray(obs.labels).astype(np.int32, copy=True)
        rejected = [i for i in self.swaps if i not in det]  # their mask pixels are another object's
        if rejected:
            labels[np.isin(labels, rejected)] = 0
        given = set(label_ids(labels).tolist())
        tracked = {i: t for i, t in self.tracks.items() if i not in det}
        stray = [i for i in given if i not in det and (i not in tracked or tracked[i].state == LOST)]
        if stray:
            labels[np.isin(labels, stray)] = 0
        start = {**{i: self.predicted(t, obs.stamp_ns) for i, t in tracked.items() if t.state != LOST}, **late}
        ids = np.array(sorted(set(det) | set(tracked)), dtype=np.int64)
        cls = np.array([classes[i] if i in classes else tracked[i].model_id for i in ids], dtype=np.int64)
        models = self.registry.instances(ids, cls)
        render = [i for i in sorted(start) if i not in given and i in models]
        normals = self._label_tracks(obs, labels, models, render, start, None if det else prefetch)
        init = [det[i] if i in det else start.get(i, self.predicted(tracked[i], obs.stamp_ns)) for i in ids]
        frame = Frame(
            depth=obs.depth,
            K=obs.K,
            labels=labels,
            object_ids=ids,
            init_poses=np.stack(init) if init else np.zeros((0, 4, 4)),
            stamp_ns=obs.stamp_ns,
            frame_id=obs.frame_id,
            meta=self._meta(obs, det, tracked),
            normals=normals,
            class_ids=cls if np.any(cls != ids) else None,
        )
        detected = np.array([int(i) in det for i in ids], dtype=bool)
        return frame, detected, sum(1 for i in stray if i not in tracked)

    def _detections(self, obs: Frame) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray], dict[int, int]]:
        """(detected id -> start pose (4, 4), of them the late detections' ids -> pose, detected id -> class) of
        observation ``obs``: its own detections, less those an identity swap holds back (:meth:`_check_identities`),
        and the late detections of ids it does not name."""
        det = {int(i): T for i, T in zip(obs.object_ids, obs.init_poses)}
        classes = {int(i): int(c) for i, c in zip(obs.object_ids, obs.model_ids)}
        self._check_identities(det, classes, obs.stamp_ns)
        late = {i: T for i, T in self._late.items() if i not in det and i not in self.swaps}  # this frame's own wins
        classes.update({i: self._late_class.get(i, i) for i in late})
        self._late.clear()
        self._late_class.clear()
        self.late_reinits += len(late)
        det.update(late)
        return det, late, classes

    def _check_identities(self, det: dict[int, np.ndarray], classes: dict[int, int], stamp_ns: int) -> None:
        """Find this frame's identity swaps (:attr:`swaps`, :func:`identity_swaps`) among the detections ``det``
        (id -> (4, 4), of classes ``classes``) against the tracks not lost at their predicted poses, and drop from
        ``det`` (in place) those of ids not yet in doubt; the ids of a swap are put in doubt, those of the other
        detections cleared."""
        live = {i: t for i, t in self.tracks.items() if t.state != LOST}
        pred = {i: self.predicted(t, stamp_ns) for i, t in live.items()}
        ids = sorted(set(det) | set(live))
        models = self.registry.instances(ids, [classes[i] if i in classes else live[i].model_id for i in ids])
        self.swaps = identity_swaps(det, pred, models)
        self._doubt -= set(det) - set(self.swaps)  # a detection agreeing with the tracks
        doubted = set(self._doubt)
        for a, b in self.swaps.items():
            if a not in doubted:  # the tracks are kept against one detection; a second in a row is taken
                del det[a]
            self._doubt |= {a, b}
        self.identity_swaps += len(self.swaps)

    def in_doubt(self, ids: np.ndarray) -> np.ndarray:
        """(M,) bool: which of the object ``ids`` (M,) have an identity in doubt (the module docstring)."""
        return np.array([int(i) in self._doubt for i in ids], dtype=bool)

    def _meta(self, obs: Frame, det: dict[int, np.ndarray], tracked: dict[int, Track]) -> dict:
        """The composed frame's meta: ``obs``'s, with ``class_names`` of the tracks that have one and of the
        detections ``det`` (the detector's, by instance id)."""
        meta = dict(obs.meta)
        names = {i: t.class_name for i, t in tracked.items() if t.class_name is not None}
        names.update({i: n for i, n in obs.meta.get("class_names", {}).items() if int(i) in det})
        if names:
            meta["class_names"] = names
        return meta

    def _label_tracks(
        self,
        obs: Frame,
        labels: np.ndarray,
        models: ObjectRegistry,
        ids: list[int],
        start: dict[int, np.ndarray],
        prefetch: Callable[[Frame, tuple[int, int, int, int]], Any] | None,
    ) -> Any:
        """Label the pixels of ``labels`` (H, W) that are 0 with the masks of objects ``ids`` (their models in
        ``models``, by id) rendered at their ``start`` poses (:func:`render_track_labels`), in place. Returns what
        ``prefetch`` gave for the window the rendered masks and the given ones cover (:meth:`compose`), None without
        ``ids``, ``prefetch`` or window."""
        if not ids:
            return None
        normals = None
        poses = np.stack([start[i] for i in ids])
        if prefetch is not None:  # the rendered masks and the given ones kept
            win = union_window(
                [
                    render_window([models[i] for i in ids], poses, obs.K, obs.size, self.params),
                    mask_window(labels > 0),
                ]
            )
            if win is not None:
                normals = prefetch(obs, win)
        r = render_track_labels(obs, models, np.array(ids), poses, self.params)
        free = labels == 0
        labels[free] = r[free]
        return normals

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
        models = frame_registry(self.registry, frame)
        out_poses = np.array(poses, dtype=np.float64, copy=True)
        live = np.array(
            [
                not d and int(i) in self.tracks and self.tracks[int(i)].state != LOST
                for i, d in zip(frame.object_ids, detected)
            ],
            dtype=bool,
        )
        scores = self._scores(frame, models, out_poses, live, scores)
        evidence = self._evidence(frame, models, out_poses, statuses, refined, scores)
        states, motions = [], []
        for i, obj_id in enumerate(int(x) for x in frame.object_ids):
            tr = self.tracks.get(obj_id)
            if detected[i] or tr is None:
                if obj_id not in models:
                    states.append(REINITIALISED)
                    continue
                tr = self._restart(frame, i, out_poses[i])
                state, run = next_state(tr.state, 0, None, p, reinit=True)
            else:
                state, run = self._follow(tr, frame.init_poses[i], out_poses, i, evidence[i], frame.stamp_ns)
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
            self._record(tr, state, run, out_poses[i], frame.stamp_ns)
            states.append(state)
        self._keep_motion(motions)
        return TrackUpdate(states, out_poses, scores)

    def _scores(
        self, frame: Frame, models: ObjectRegistry, poses: np.ndarray, live: np.ndarray, given: np.ndarray | None
    ) -> np.ndarray:
        """(M,) rendering scores of the ``live`` (M,) bool objects (``models``: the frame's, by object id) at
        ``poses`` (M, 4, 4), NaN for the others: the
        ``given`` ones (the backend's, NaN or None where it has none), the missing ones by :func:`track_scores`."""
        given = np.full(len(live), np.nan) if given is None else np.asarray(given, dtype=np.float64)
        scores = np.where(live, given, np.nan)
        missing = live & np.isnan(scores)
        if missing.any():
            scores[missing] = track_scores(frame, models, poses, missing)[missing]
        return scores

    def _evidence(
        self,
        frame: Frame,
        models: ObjectRegistry,
        poses: np.ndarray,
        statuses: list[str],
        refined: np.ndarray,
        scores: np.ndarray,
    ) -> list[Evidence]:
        """(M,) what this frame says about each object's refined pose ``poses`` (M, 4, 4), from its start
        ``frame.init_poses``: score, step, plausibility status, observed, neighbour to blame."""
        step_m, step_deg = pose_change(frame.init_poses, poses)
        lost = self.lost(frame.object_ids)
        exonerated = np.zeros(len(frame.object_ids), dtype=bool)
        if all(int(i) in models for i in frame.object_ids):
            exonerated = exonerated_by_neighbours(
                [models[int(i)] for i in frame.object_ids], poses, [str(x) for x in statuses], scores, lost
            )
        return [
            Evidence(
                float(scores[i]),
                float(step_m[i]),
                float(step_deg[i]),
                str(statuses[i]),
                bool(refined[i]),
                bool(exonerated[i]),
            )
            for i in range(len(frame.object_ids))
        ]

    def _restart(self, frame: Frame, i: int, pose: np.ndarray) -> Track:
        """A track of ``frame``'s object ``i`` (its class and the detector's name of it kept) started by a
        detection at ``pose`` (4, 4)."""
        obj_id = int(frame.object_ids[i])
        tr = self.tracks[obj_id] = Track(
            obj_id,
            pose.copy(),
            T_trusted=pose.copy(),
            reinit_ns=int(frame.stamp_ns),
            class_id=None if frame.class_ids is None else int(frame.class_ids[i]),
            class_name=frame.meta.get("class_names", {}).get(obj_id),
        )
        self.reinits += 1
        return tr

    def _follow(
        self, tr: Track, start: np.ndarray, poses: np.ndarray, i: int, ev: Evidence, stamp_ns: int
    ) -> tuple[str, int]:
        """(state, suspect_run) of tracked ``tr`` after a frame that started it at ``start`` (4, 4) and refined it
        to ``poses[i]``; a lost one's row of ``poses`` (M, 4, 4) becomes its last trusted pose (set in place)."""
        # the last trusted pose moves with the scene, as the start did (a lost one is its start)
        tr.T_trusted = start @ invert_pose(tr.T_cam_obj) @ tr.T_trusted
        state, run = next_state(tr.state, tr.suspect_run, None if tr.state == LOST else ev, self.params)
        if state == LOST:
            if tr.state != LOST:
                self.losses += 1
                tr.lost_ns = int(stamp_ns)
            poses[i] = tr.T_trusted
        elif run == 0:
            tr.T_trusted = poses[i].copy()
        return state, run

    def _record(self, tr: Track, state: str, run: int, pose: np.ndarray, stamp_ns: int) -> None:
        """Set ``tr`` to ``state`` / ``run`` at ``pose`` (4, 4, the reported one) in the frame stamped ``stamp_ns``:
        kept in its history unless lost; a lost one past ``lost_timeout_s`` is forgotten (reported in this frame)."""
        p = self.params
        tr.state, tr.suspect_run, tr.stamp_ns = state, run, stamp_ns
        tr.T_cam_obj = pose.copy()
        if state != LOST:
            tr.history.append((int(stamp_ns), tr.T_cam_obj))
            while len(tr.history) > p.history:
                tr.history.popleft()
        elif p.lost_timeout_s > 0 and stamp_ns - tr.lost_ns > p.lost_timeout_s * 1e9:
            del self.tracks[tr.obj_id]  # reported lost in this frame, then forgotten
            self._doubt.discard(tr.obj_id)
            self.expired += 1

    def _keep_motion(self, motions: list[tuple[np.ndarray, np.ndarray, int]]) -> None:
        """Keep the scene's motion (:func:`scene_motion`) of this frame's ``motions`` (before (4, 4), after (4, 4),
        ns between); a frame of re-initialised (a detection) or unmoved objects only keeps the last motion."""
        if motions:
            before, after, dt = motions[
                scene_motion(np.stack([m[0] for m in motions]), np.stack([m[1] for m in motions]))
            ]
            self._motion = (after @ invert_pose(before), dt)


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
    the objects ``which`` (M,) bool, NaN for the others: the same score whatever the backend. ``registry``: the
    frame's models by object id (:func:`spore_core.refine.frame_refine.frame_registry`)."""
    from spore_core.assessment.scoring import score_candidates

    out = np.full(len(frame.object_ids), np.nan)
    idx = np.nonzero(which)[0]
    if len(idx):
        models = [registry[int(frame.object_ids[i])] for i in idx]
        out[idx] = score_candidates(frame, models, poses[idx][None])[0]
    return out
