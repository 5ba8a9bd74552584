"""Per-object tracking state: the settings, what one frame says about a tracked pose, one track, and the state
machine (tracking / lost / reinitialised).

Per-object state (:func:`next_state`): an object named by a detection is ``reinitialised`` (its track restarts
from the detector's pose); a tracked object whose refined pose is *suspect* (:func:`is_suspect`: rendering score
below ``min_score``, a per-frame pose step (from its start, :meth:`spore_core.tracking.tracker.Tracker.predicted`)
above ``max_step_m`` / ``max_step_deg``, a plausibility status in ``lost_statuses``, or no observed depth in its
mask) for ``lost_after`` frames in a row is ``lost``; otherwise ``tracking``. ``lost`` holds until a detection
names the object again: a lost object is still reported, at its last trusted pose moved by the scene's motion
since (where it was in the scene while the camera moves), flagged, and is no longer refined (its rendered mask is
left out). One lost for longer than ``lost_timeout_s`` is reported a last time and then forgotten (counted in
``Tracker.expired``): an object taken away is not reported at its old place forever.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field

import numpy as np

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
            :func:`spore_core.tracking.motion.scene_motion`: the camera's when most objects stand still; objects
            scored below ``min_score`` and those the backend left at their start do not vote), scaled to the time
            since; False: at its last pose. A camera orbiting at 30 deg/s moves a table object 3 cm a frame at
            15 Hz, more than the finest ICP threshold of a small object (5 % of its diameter).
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
        class_id: registry id of its class when it is an instance (a detections input), None: ``obj_id`` itself.
        class_name: its class as the detector named it (``Frame.meta["class_names"]``), None when not named.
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
    class_id: int | None = None
    class_name: str | None = None

    @property
    def model_id(self) -> int:
        """The registry id of its model: its class, or its own id."""
        return self.obj_id if self.class_id is None else self.class_id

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
