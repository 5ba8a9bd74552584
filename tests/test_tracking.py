"""Tracking between detections (spore_core.tracking): the state machine, rendered masks, re-initialisation by id,
and the pipeline on generated sequences (spore_core.synthesis.sequence) and on the shipped sequence bag."""

from __future__ import annotations

import logging
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from spore_core.geometry import euler_xyz_to_matrix, make_pose, pose_change
from spore_core.tracking.masks import render_track_labels, render_window
from spore_core.tracking.state import (
    LOST,
    REINITIALISED,
    TRACK_STATES,
    TRACKING,
    Evidence,
    TrackingParams,
    exonerated_by_neighbours,
    is_suspect,
    next_state,
)
from spore_core.tracking.tracker import Tracker

ROOT = Path(__file__).resolve().parents[1]
SEQUENCE_BAG = ROOT / "bags" / "sequence.mcap"

evidence = st.builds(
    Evidence,
    score=st.one_of(st.floats(0, 1), st.just(float("nan"))),
    step_m=st.floats(0, 0.2),
    step_deg=st.floats(0, 90),
    plausibility=st.sampled_from(["plausible", "unstable", "floating", "intersecting", "unknown"]),
    observed=st.booleans(),
)
params = st.builds(TrackingParams, min_score=st.floats(0, 1), lost_after=st.integers(1, 5))


@given(st.sampled_from(TRACK_STATES), st.integers(0, 10), st.one_of(st.none(), evidence), params)
def test_a_detection_always_reinitialises(state, run, ev, p):
    assert next_state(state, run, ev, p, reinit=True) == (REINITIALISED, 0)


@given(st.integers(0, 10), st.one_of(st.none(), evidence), params)
def test_lost_holds_until_a_detection(run, ev, p):
    assert next_state(LOST, run, ev, p)[0] == LOST


@given(st.lists(evidence, min_size=1, max_size=12), params)
def test_lost_exactly_when_lost_after_suspect_frames_come_in_a_row(evs, p):
    state, run, streak = REINITIALISED, 0, 0
    for ev in evs:
        was_lost = state == LOST
        state, run = next_state(state, run, ev, p)
        streak = streak + 1 if is_suspect(ev, p) else 0
        if was_lost:
            assert state == LOST
            break
        assert state == (LOST if streak >= p.lost_after else TRACKING)
        assert run == streak


@given(evidence, params, st.floats(0, 1))
def test_a_lower_score_is_never_more_trusted(ev, p, lower):
    if np.isnan(ev.score):
        return
    worse = Evidence(min(ev.score, lower), ev.step_m, ev.step_deg, ev.plausibility, ev.observed)
    assert is_suspect(worse, p) or not is_suspect(ev, p)


def test_bad_state_and_params_are_refused():
    with pytest.raises(ValueError, match="state must be"):
        next_state("drifting", 0, None, TrackingParams())
    with pytest.raises(ValueError, match="lost_after"):
        TrackingParams(lost_after=0)


@given(st.floats(0.0, 1.0), st.floats(0.0, 1.0), st.booleans())
def test_of_two_objects_refined_into_each_other_the_worse_explained_one_is_to_blame(sa, sb, b_lost):
    """Two overlapping objects flagged intersecting: the one scoring higher (or beside a lost one) is exonerated,
    the other not; a third intersecting object far away (into the table, say) and a partner without a score
    exonerate nobody."""
    import trimesh

    from spore_core.objects.registry import make_object_model

    box = make_object_model(1, "box", trimesh.creation.box((0.1, 0.06, 0.04)), "box", n_points=64)
    poses = np.stack([make_pose(np.eye(3), np.array(t)) for t in ([0, 0, 0.8], [0.05, 0, 0.8], [0.5, 0, 0.8])])
    status = ["intersecting"] * 3
    lost = np.array([False, b_lost, False])
    out = exonerated_by_neighbours([box] * 3, poses, status, np.array([sa, sb, 1.0]), lost)
    assert out[0] == (b_lost or sb < sa) and out[1] == (sa < sb) and not out[2]
    assert not exonerated_by_neighbours([box] * 2, poses[:2], status[:2], np.array([sa, np.nan]), lost[:1].repeat(2))[0]
    assert not exonerated_by_neighbours(
        [box] * 2, poses[:2], ["intersecting", "plausible"], np.array([sa, 0.0]), np.zeros(2, bool)
    ).any()  # a partner must be flagged too
    ev = Evidence(sa, 0.0, 0.0, "intersecting", True, neighbour_to_blame=True)
    assert not is_suspect(ev, TrackingParams(min_score=0.0, lost_statuses=("intersecting",)))


# ------------------------------------------------------------------------------------------ on generated data
@pytest.fixture(scope="module")
def removal(registry):
    """A small sequence (320 x 240, 14 frames, detections every 7th) whose most exposed object is removed at 9."""
    from spore_core.synthesis.sequence import SequenceConfig, generate_sequence

    cfg = SequenceConfig(
        n_frames=14, detect_every=7, event="remove", event_frame=9, scale=0.5, n_objects=(4, 4), orbit_deg_s=30.0
    )
    return generate_sequence(registry, 5, cfg)


def test_rendered_mask_covers_the_object_and_is_empty_once_it_is_gone(registry, removal):
    f = removal.frames[0]
    p = TrackingParams()
    labels = render_track_labels(f, registry, f.object_ids, f.gt_poses, p)
    gt = f.meta["labels_gt"]
    import cv2

    ring = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * p.mask_dilation_px + 3,) * 2)
    for i in f.object_ids:
        mine, true = labels == i, (gt == i) & (f.depth > 0)  # a pixel without depth says nothing
        assert np.sum(mine & true) >= 0.8 * np.sum(true), i  # covers the object ...
        near = cv2.dilate(true.astype(np.uint8), ring).astype(bool)
        assert np.sum(mine & near) >= 0.95 * np.sum(mine), i  # ... and stays within the dilation around it
    after = removal.frames[removal.event_frame]
    k = int(np.flatnonzero(f.object_ids == removal.event_id)[0])
    gone = render_track_labels(after, registry, f.object_ids[k : k + 1], f.gt_poses[k : k + 1], p)
    assert np.sum(gone == removal.event_id) < 50  # the table behind is beyond the depth gate
    full = render_track_labels(f, registry, f.object_ids, f.gt_poses, TrackingParams(mask_stride=1))
    for i in f.object_ids:  # every 2nd ray, each standing for a 2 x 2 block: the same masks but for their rims
        a, b = labels == i, full == i
        assert np.sum(a & b) >= 0.9 * np.sum(a | b), i


def test_a_detection_reinitialises_only_the_ids_it_names(registry, removal):
    f = removal.frames[0]
    tracker = Tracker(registry)
    n = len(f.object_ids)
    tracker.update(f, f.gt_poses, ["plausible"] * n, np.ones(n, bool), np.ones(n, bool))
    named = f.subset(np.arange(n) == 0)  # a detection of the first object only, with its mask
    named.labels = np.where(f.labels == f.object_ids[0], f.labels, 0)
    frame, detected, ignored = tracker.compose(named)
    assert list(frame.object_ids) == list(f.object_ids) and detected.tolist() == [True] + [False] * (n - 1)
    assert ignored == 0
    for i in f.object_ids[1:]:  # the others are labelled by their rendered masks
        assert np.sum(frame.labels == i) > 50
    up = tracker.update(frame, frame.init_poses, ["plausible"] * n, np.ones(n, bool), detected)
    assert up.states == [REINITIALISED] + [TRACKING] * (n - 1)


@settings(max_examples=15, deadline=None)
@given(
    shift=st.tuples(st.floats(-0.08, 0.08), st.floats(-0.08, 0.08), st.floats(-0.1, 0.1)),
    spin=st.floats(-0.15, 0.15),
    stride=st.integers(1, 3),
    dilation=st.integers(0, 9),
)
def test_render_window_holds_every_pixel_the_rendered_masks_label(registry, removal, shift, spin, stride, dilation):
    """What a tracked frame's observed normals are started on before its masks exist: every labelled pixel of
    render_track_labels (objects moved off their truth, any stride and dilation) lies inside render_window. The
    depth gate is opened so that every silhouette on screen labels pixels."""
    f = removal.frames[0]
    move = make_pose(euler_xyz_to_matrix(np.array([0.0, spin, 0.0])), np.array(shift))
    poses = np.stack([move @ T for T in f.gt_poses])
    p = TrackingParams(mask_stride=stride, mask_dilation_px=dilation, mask_depth_gate_m=10.0)  # no depth gate
    labels = render_track_labels(f, registry, f.object_ids, poses, p)
    win = render_window([registry[int(i)] for i in f.object_ids], poses, f.K, f.size, p)
    if win is None:
        assert not labels.any()
        return
    v0, v1, u0, u1 = win
    inside = np.zeros(labels.shape, bool)
    inside[v0:v1, u0:u1] = True
    assert not labels[~inside].any()


def test_render_window_of_a_face_on_box_is_its_dilated_silhouette(registry):
    """A box seen face-on fills its projected bounding box, so the window must grow by the dilation: the mask of
    a dilation of 9 px reaches past the box's own window and stays within the grown one."""
    from spore_core.frame import YCBV_K, Frame

    box = registry[2]  # cracker box
    T = make_pose(np.eye(3), np.array([0.0, 0.0, 0.6]))
    f = Frame(
        depth=np.full((480, 640), 0.6, np.float32),
        K=YCBV_K,
        labels=np.zeros((480, 640), np.int32),
        object_ids=np.array([2]),
        init_poses=T[None],
    )
    p = TrackingParams(mask_dilation_px=9, mask_depth_gate_m=10.0)
    labels = render_track_labels(f, registry, f.object_ids, T[None], p)
    v0, v1, u0, u1 = render_window([box], T[None], f.K, f.size, p)
    tight = render_window([box], T[None], f.K, f.size, replace(p, mask_dilation_px=0))
    assert (tight[0] - v0, v1 - tight[1], tight[2] - u0, u1 - tight[3]) == (9, 9, 9, 9)
    outside_tight = np.ones(labels.shape, bool)
    outside_tight[tight[0] : tight[1], tight[2] : tight[3]] = False
    assert labels[outside_tight].any() and not labels[:v0].any() and not labels[v1:].any()
    assert not labels[:, :u0].any() and not labels[:, u1:].any()


def test_compose_prefetches_only_frames_without_detections_over_their_labels(registry, removal):
    """compose calls prefetch(obs, window) before it renders a depth-only frame's masks, with a window holding
    every pixel the frame labels (rendered or given), and hands back what it returned as the frame's normals; a
    frame with a detection is not prefetched (its backend is the detection one)."""
    f = removal.frames[0]
    tracker = Tracker(registry)
    n = len(f.object_ids)
    tracker.update(f, f.gt_poses, ["plausible"] * n, np.ones(n, bool), np.ones(n, bool))
    calls = []

    def prefetch(obs, window):
        calls.append(window)
        return ("normals of", window)

    obs = _observation(removal.frames[1], removal.frames[1].stamp_ns)
    obs.labels = np.where(removal.frames[1].labels == f.object_ids[0], f.object_ids[0], 0)  # one given mask
    frame, detected, _ = tracker.compose(obs, prefetch)
    assert len(calls) == 1 and frame.normals == ("normals of", calls[0]) and not detected.any()
    v0, v1, u0, u1 = calls[0]
    assert (frame.labels[v0:v1, u0:u1] > 0).sum() == (frame.labels > 0).sum() > 0
    named = f.subset(np.arange(n) == 0)  # a detection of the first object: no prefetch
    named.labels = np.where(f.labels == f.object_ids[0], f.labels, 0)
    frame, detected, _ = tracker.compose(named, prefetch)
    assert len(calls) == 1 and frame.normals is None and detected[0]


def test_prefetched_normals_are_used_where_they_hold_the_objects(registry, removal, monkeypatch):
    """The spore backend refines a frame with prefetched normals (PrefetchedNormals) from them, computing none of
    its own, when their window holds the labelled pixels grown by its margin; otherwise it computes its own. The
    poses equal those of a frame without the prefetch (the window only differs from its own near the border)."""
    import spore_core.agent.refiner as ar
    from spore_core.agent.refiner import SporeRefiner

    backend = SporeRefiner(iterations=0, polish_icp=True, evaluate_plausibility=False)
    f = removal.frames[0]
    made = []
    real = ar.observed_normal_image
    monkeypatch.setattr(ar, "observed_normal_image", lambda *a, **k: made.append(k) or real(*a, **k))
    plain = backend.refine(f, registry)
    assert len(made) == 1 and "roi" in made[0]
    pre = backend.prefetch_normals(f, (0, f.size[0], 0, f.size[1]))
    assert pre.result().shape == f.size + (3,) and len(made) == 2 and made[1]["window"] == (0, f.size[0], 0, f.size[1])
    with_pre = backend.refine(replace(f, normals=pre), registry)
    assert len(made) == 2  # none computed: the prefetched ones were used
    np.testing.assert_allclose(with_pre.poses, plain.poses, atol=1e-6)
    small = backend.prefetch_normals(f, (0, 8, 0, 8))  # does not hold the objects: computed again
    backend.refine(replace(f, normals=small), registry)
    assert len(made) == 4 and "roi" in made[3]


poses = st.builds(
    lambda a, t: make_pose(euler_xyz_to_matrix(np.array(a)), np.array(t)),
    st.tuples(*[st.floats(-3.1, 3.1)] * 3),
    st.tuples(*[st.floats(-0.5, 0.5)] * 3),
)


def _observation(f, stamp_ns: int):
    """The depth of frame ``f`` with no mask and no detection (a depth-only frame)."""
    from spore_core.frame import Frame

    return Frame(
        depth=f.depth,
        K=f.K,
        labels=np.zeros_like(f.labels),
        object_ids=np.zeros(0, np.int64),
        init_poses=np.zeros((0, 4, 4)),
        stamp_ns=stamp_ns,
    )


@settings(max_examples=25, deadline=None)
@given(st.lists(poses, min_size=3, max_size=3), poses, st.integers(-20_000_000, 20_000_000))
def test_a_late_detection_is_carried_forward_by_the_tracked_motion(registry, removal, camera, error, jitter):
    """The camera moves (object poses P0, P1, P2 at three frames), the track is off by the same object-frame
    error E throughout (tracked Q = P E); the detector's exact pose of frame 0, arriving at frame 2 with a stamp
    within late_match_s, re-initialises the object at the next frame exactly at P2."""
    from collections import deque

    from spore_core.tracking.state import Track

    f = removal.frames[0]
    obj_id = int(f.object_ids[0])
    P = [f.gt_poses[0] @ c for c in camera]
    tracker = Tracker(registry)
    stamps = [1_000_000_000 + k * 66_666_667 for k in range(3)]
    tracker.tracks[obj_id] = Track(
        obj_id,
        P[2] @ error,
        TRACKING,
        history=deque((t, p @ error) for t, p in zip(stamps, P)),
        reinit_ns=stamps[0] - 10**9,
    )
    assert tracker.late_detection(stamps[0] + jitter, np.array([obj_id, 999]), np.stack([P[0], P[0]])) == 1
    frame, detected, _ = tracker.compose(_observation(f, stamps[2] + 66_666_667))
    k = list(frame.object_ids).index(obj_id)
    assert detected[k] and tracker.late_reinits == 1
    np.testing.assert_allclose(frame.init_poses[k], P[2], atol=1e-9)
    _again, detected, _ = tracker.compose(_observation(f, stamps[2] + 133_333_334))  # used once
    assert not detected.any()


def test_the_tracker_decides_on_the_backends_scores_and_scores_only_the_objects_without_one(
    registry, removal, monkeypatch
):
    """Scores the backend gave are used as they are (a low one makes the pose suspect, lost after lost_after frames);
    only the objects given NaN are scored by the tracker (track_scores)."""
    import spore_core.tracking.tracker as tracking

    f = removal.frames[0]
    n = len(f.object_ids)
    tracker = Tracker(registry, TrackingParams(lost_after=2))
    tracker.update(f, f.gt_poses, ["plausible"] * n, np.ones(n, bool), np.ones(n, bool))
    asked = []

    def scores_of(frame, reg, poses, which):
        asked.append(which.copy())
        return np.where(which, 0.9, np.nan)

    monkeypatch.setattr(tracking, "track_scores", scores_of)
    given = np.array([0.1] + [0.9] * (n - 2) + [np.nan])  # the first scores low, the last has no score
    for _ in range(2):
        frame, detected, _ = tracker.compose(_observation(f, f.stamp_ns + 66_666_667 * (len(asked) + 1)))
        up = tracker.update(frame, frame.init_poses, ["plausible"] * n, np.ones(n, bool), detected, scores=given)
    assert up.states == [LOST] + [TRACKING] * (n - 1)
    assert [a.tolist() for a in asked] == [[False] * (n - 1) + [True]] * 2
    np.testing.assert_allclose(up.scores[1:], [0.9] * (n - 1))


small_motions = st.builds(
    lambda a, t: make_pose(euler_xyz_to_matrix(np.radians(a)), np.array(t)),
    st.tuples(*[st.floats(-3.0, 3.0)] * 3),
    st.tuples(*[st.floats(-0.02, 0.02)] * 3),
)


def _detected_at_truth(tracker: Tracker, f) -> Tracker:
    """``tracker`` after frame ``f`` (stamp 1 s) was detected at its ground truth, every object re-initialised."""
    n = len(f.object_ids)
    f0 = _observation(f, 10**9)
    f0.object_ids, f0.init_poses, f0.labels = f.object_ids, f.gt_poses, f.labels
    tracker.update(tracker.compose(f0)[0], f.gt_poses, ["plausible"] * n, np.ones(n, bool), np.ones(n, bool))
    return tracker


@settings(max_examples=25, deadline=None)
@given(small_motions, small_motions)
def test_tracked_objects_start_where_the_scenes_last_motion_takes_them(registry, removal, camera, push):
    """Every object moves by the camera's motion M between two frames, one of them pushed by ``push`` as well: the
    next frame starts each tracked object at M (not the pushed one's) applied to its last pose, scaled
    to the time since; more than 3 motion intervals later, or with ``predict_motion`` off, at its last pose."""
    assume(np.linalg.norm(camera[:3, 3]) > 1e-3)  # at rest, the others are their starts: no motion to vote for
    f = removal.frames[0]
    n, dt = len(f.object_ids), 66_666_667
    tracker = _detected_at_truth(Tracker(registry), f)
    P1 = np.stack([camera @ T for T in f.gt_poses])
    P1[0] = push @ P1[0]
    frame, detected, _ = tracker.compose(_observation(f, 10**9 + dt))
    np.testing.assert_allclose(frame.init_poses, f.gt_poses)  # no motion known yet: the last poses
    tracker.update(frame, P1, ["plausible"] * n, np.ones(n, bool), detected, scores=np.ones(n))
    frame, _, _ = tracker.compose(_observation(f, 10**9 + 2 * dt))
    expected = np.stack([camera @ T for T in P1])
    np.testing.assert_allclose(frame.init_poses[1:], expected[1:], atol=1e-9)  # the camera's motion
    np.testing.assert_allclose(frame.init_poses[0], expected[0], atol=1e-9)
    frame, _, _ = tracker.compose(_observation(f, 10**9 + 3 * dt))  # a frame dropped: twice the motion
    dt_m, ddeg = pose_change(frame.init_poses, np.stack([camera @ camera @ T for T in P1]))
    # the rotation exact (but for arccos round-off), the translation to first order
    assert dt_m.max() < 4e-3 and ddeg.max() < 1e-3
    frame, _, _ = tracker.compose(_observation(f, 10**9 + 6 * dt))  # a gap, no steady motion
    np.testing.assert_allclose(frame.init_poses, P1)
    tracker.params = replace(tracker.params, predict_motion=False)
    frame, _, _ = tracker.compose(_observation(f, 10**9 + 2 * dt))
    np.testing.assert_allclose(frame.init_poses, P1)


@settings(max_examples=25, deadline=None)
@given(small_motions, st.floats(5.0, 40.0), st.integers(0, 3), st.integers(1, 3))
def test_the_scenes_motion_ignores_a_spun_object_and_the_ones_kept_at_their_start(
    registry, removal, camera, spin_deg, spun, kept_from
):
    """The objects move by the camera's motion M; one is also spun about its own origin (a can turned about its
    axis: depth cannot tell), and some the backend reported at their start (no motion known yet: their last
    pose). The next frame starts every object at M applied to its pose: the spun one's motion would swing the
    others' origins, and the kept ones' motion (none) only repeats the prediction, however wrong it was."""
    assume(np.linalg.norm(camera[:3, 3]) > 1e-3)  # a camera at rest moves every object as the kept ones
    f = removal.frames[0]
    n, dt = len(f.object_ids), 66_666_667
    tracker = _detected_at_truth(Tracker(registry), f)
    frame, detected, _ = tracker.compose(_observation(f, 10**9 + dt))
    P1 = np.stack([camera @ T for T in f.gt_poses])
    P1[spun] = P1[spun] @ make_pose(euler_xyz_to_matrix(np.radians([0.0, 0.0, spin_deg])), np.zeros(3))
    kept = [i for i in range(kept_from, n) if i != spun][:2]  # up to two, never all but the spun one
    P1[kept] = frame.init_poses[kept]
    tracker.update(frame, P1, ["plausible"] * n, np.ones(n, bool), detected, scores=np.ones(n))
    frame, _, _ = tracker.compose(_observation(f, 10**9 + 2 * dt))
    np.testing.assert_allclose(frame.init_poses, np.stack([camera @ T for T in P1]), atol=1e-9)


def test_the_tracker_loses_only_the_worse_scored_of_two_objects_refined_into_each_other(registry, removal):
    """Objects 0 and 1 refined into each other (the second put 1 cm beside the first), both "intersecting" frame
    after frame: object 1, scored lower, is lost after lost_after frames; object 0 keeps tracking."""
    f = removal.frames[0]
    n, dt = len(f.object_ids), 66_666_667
    tracker = _detected_at_truth(Tracker(registry, TrackingParams(max_step_m=10.0, max_step_deg=180.0)), f)
    statuses = ["intersecting", "intersecting"] + ["plausible"] * (n - 2)
    scores = np.array([0.9, 0.5] + [0.9] * (n - 2))
    for k in range(1, 4):
        frame, detected, _ = tracker.compose(_observation(f, 10**9 + k * dt))
        refined = frame.init_poses.copy()
        refined[:, 0, 3] += 1e-4 * k  # moved by the backend, a little
        refined[1] = refined[0] @ make_pose(np.eye(3), np.array([0.01, 0.0, 0.0]))
        up = tracker.update(frame, refined, statuses, np.ones(n, bool), detected, scores=scores)
    assert up.states[0] == TRACKING and up.states[1] == LOST and set(up.states[2:]) == {TRACKING}


def test_a_late_detection_without_a_tracked_pose_near_its_stamp_or_older_than_the_track_is_taken_as_is_or_left(
    registry, removal
):
    f = removal.frames[0]
    tracker = Tracker(registry)
    n = len(f.object_ids)
    f0 = _observation(f, 2_000_000_000)
    f0.object_ids, f0.init_poses, f0.labels = f.object_ids, f.gt_poses, f.labels
    tracker.update(*tracker.compose(f0)[:1], f.gt_poses, ["plausible"] * n, np.ones(n, bool), np.ones(n, bool))
    D = f.gt_poses[:2].copy()
    D[:, 0, 3] += 0.01
    # stamp 1 s before any tracked pose: the detection's pose as it is; stamp before the track's own
    # re-initialisation: left alone (the detection that started the track is newer)
    assert tracker.late_detection(f0.stamp_ns - 1_000_000_000, f.object_ids[:2], D) == 0
    tracker.tracks[int(f.object_ids[1])].reinit_ns = 0
    assert tracker.late_detection(f0.stamp_ns - 1_000_000_000, f.object_ids[1:2], D[1:2]) == 1
    frame, detected, _ = tracker.compose(_observation(f, f0.stamp_ns + 66_666_667))
    assert detected.tolist() == [False, True] + [False] * (n - 2)
    np.testing.assert_allclose(frame.init_poses[1], D[1])


def _run(pipe, seq, types):
    from bench.tracking import run_method, sequence_messages

    return run_method(pipe, seq, sequence_messages(seq, types))


def test_the_bench_counts_the_trusted_poses_that_are_wrong_and_leaves_out_the_lost_ones(registry, removal):
    """bench.tracking.trusted_wrong: the ground truth reported trusted is never wrong; an object moved by 0.3 of
    its diameter is wrong by ADD and ADI in every frame it is trusted in, and not counted while it is lost; the
    marker (a cylinder) turned by a symmetry of its shape is wrong by ADD only."""
    from bench.tracking import trusted_wrong
    from spore_core.metrics import add
    from spore_core.tracking.state import REINITIALISED, TRACKING

    frames = [
        {
            "poses": {int(i): T for i, T in zip(f.object_ids, f.gt_poses)},
            "states": {int(i): TRACKING if j else REINITIALISED for i in f.object_ids},
        }
        for j, f in enumerate(removal.frames)
    ]
    run = {"frames": frames}
    n = sum(len(f.object_ids) for f in removal.frames)
    assert trusted_wrong(removal, run, registry) == (0, 0, n)

    def with_pose(obj: int, change) -> list[dict]:
        out = [pf for pf in frames if obj in pf["poses"]]
        for pf in out:
            pf["poses"][obj] = change(pf["poses"][obj])
        return out

    shifted = next(int(i) for i in removal.frames[0].object_ids if int(i) != 18)
    moved = with_pose(shifted, lambda T: _shifted(T, 0.3 * registry[shifted].diameter))
    assert trusted_wrong(removal, run, registry) == (len(moved), len(moved), n)
    moved[0]["states"][shifted] = LOST
    assert trusted_wrong(removal, run, registry) == (len(moved) - 1, len(moved) - 1, n - 1)
    marker = registry[18]  # 040_large_marker: its shape is symmetric, its ADD is not (not a YCB-V ADI class)
    turn = max(marker.symmetries[1:], key=lambda S: add(S, np.eye(4), marker.points))
    assert add(turn, np.eye(4), marker.points) >= 0.1 * marker.diameter
    turned = with_pose(18, lambda T: T @ turn)
    assert turned and trusted_wrong(removal, run, registry) == (len(moved) - 1 + len(turned), len(moved) - 1, n - 1)


def _shifted(T: np.ndarray, dx: float) -> np.ndarray:
    out = T.copy()
    out[0, 3] += dx
    return out


@pytest.mark.slow
def test_tracking_beats_holding_the_last_detection_and_flags_the_removed_object(registry, removal, caplog):
    from bench.tracking import add_errors, make_pipeline_for
    from msg_bridge.types import rosbags_types
    from spore_core.metrics import auc

    caplog.set_level(logging.ERROR, logger="spore_ros.pipeline")  # hold rejects the depth-only frames (restored after)
    types = rosbags_types()
    track = _run(make_pipeline_for(registry, "spore_icp", True, None), removal, types)
    hold = _run(make_pipeline_for(registry, "spore_icp", False, None), removal, types)
    assert all(pf["ok"] for pf in track["frames"])  # depth-only frames are tracked, on rendered masks
    a_track, a_hold = auc(add_errors(removal, track, registry)), auc(add_errors(removal, hold, registry))
    assert a_track > a_hold + 5.0, (a_track, a_hold)
    e, j = removal.event_id, removal.event_frame
    flags = [pf["states"].get(e) for pf in track["frames"][j : j + 3]]
    assert LOST in flags, flags
    assert all(pf["states"][e] == LOST for pf in track["frames"][j + 3 :])  # still reported, flagged
    before = [s for pf in track["frames"][1:j] for s in pf["states"].values()]
    assert before.count(LOST) <= len(before) // 10


@pytest.mark.slow
def test_replay_of_the_sequence_bag_with_tracking_reports_every_frame(tmp_path):
    from msg_bridge.contract import TOPIC_DIAGNOSTICS
    from msg_bridge.diagnostics import diagnostics_to_dicts
    from spore_ros.tools.bag_io import BAG_TOPICS, OUTPUT_TOPICS, iter_messages
    from spore_ros.tools.cli import main

    params = tmp_path / "tracking.yaml"
    params.write_text("refiner:\n  ros__parameters:\n    tracking:\n      enabled: true\n")
    out = tmp_path / "out.mcap"
    assert main(["replay", str(SEQUENCE_BAG), "--out", str(out), "--params", str(params), "--max-frames", "12"]) == 0
    states = []
    for bm in iter_messages(out):
        if bm.topic == OUTPUT_TOPICS[TOPIC_DIAGNOSTICS]:
            objs = [d for d in diagnostics_to_dicts(bm.msg) if "object_id" in d["values"]]
            states.append({int(d["values"]["object_id"]): d["values"]["track_state"] for d in objs})
    n_frames = min(12, sum(1 for _ in iter_messages(SEQUENCE_BAG, [BAG_TOPICS["depth"]])))
    assert len(states) == n_frames and all(states)
    assert any(s == TRACKING for frame in states for s in frame.values())


# ------------------------------------------------------------------------------------------ node wiring
def test_sync_releases_a_depth_frame_nothing_matched_and_refuses_its_late_detection():
    from spore_ros.node.approx_sync import ApproximateTimeSync
    from spore_ros.node.static_sync import StaticInputSync

    got, lost = [], []
    sync = ApproximateTimeSync(
        4, slop_ns=10, callback=lambda *m: got.append(m), on_discard=lambda i, m, why, missing: lost.append((i, m, why))
    )
    sync.add(0, 100, "d100")
    sync.add(1, 100, "i100")
    assert sync.release(0, 99, optional=(2, 3)) == []  # not old enough yet
    assert sync.release(0, 100, optional=(2, 3)) == [("d100", "i100", None, None)]
    assert got == [("d100", "i100", None, None)] and sync.stats().released == 1 and sync.stats().matched == 0
    sync.add(2, 100, "m100")  # the detection comes too late: its depth frame was tracked already
    assert (2, "m100", "out_of_order") in lost
    for i, name in enumerate(("d200", "i200", "m200", "p200")):  # a full set still matches as before
        sync.add(i, 200, name)
    assert got[-1] == ("d200", "i200", "m200", "p200") and sync.stats().matched == 1
    static = StaticInputSync(4, static=1, key=0, slop_ns=10, callback=lambda *m: got.append(m))
    static.add(1, 0, type("Info", (), {"header": type("H", (), {"frame_id": ""})()})())
    static.add(0, 300, type("Depth", (), {"header": type("H", (), {"frame_id": ""})()})())
    assert len(static.release(0, 300, optional=(2, 3))) == 1 and got[-1][2:] == (None, None)


def test_sync_releases_a_waiting_depth_frame_by_its_arrival_time_without_a_newer_one():
    """A paused or ended stream: nothing newer arrives, yet the last depth frame leaves after the wait."""
    from spore_ros.node.approx_sync import ApproximateTimeSync
    from spore_ros.node.static_sync import StaticInputSync

    now = [0.0]
    got = []
    sync = ApproximateTimeSync(4, slop_ns=10, callback=lambda *m: got.append(m), clock=lambda: now[0])
    sync.add(0, 100, "d100")
    sync.add(1, 100, "i100")
    now[0] = 0.05
    assert sync.release_waited(0, 0.1, optional=(2, 3)) == []  # waited 50 ms of 100
    sync.add(0, 200, "d200")
    sync.add(1, 200, "i200")
    now[0] = 0.12
    assert sync.release_waited(0, 0.1, optional=(2, 3)) == [("d100", "i100", None, None)]  # d200 waited 70 ms only
    now[0] = 0.2
    assert sync.release_waited(0, 0.1, optional=(2, 3)) == [("d200", "i200", None, None)]
    assert got == [("d100", "i100", None, None), ("d200", "i200", None, None)] and sync.stats().released == 2
    assert sync.release_waited(0, 0.1, optional=(2, 3)) == [] and sync.pending() == [0, 0, 0, 0]
    hdr = type("H", (), {"frame_id": ""})()
    static = StaticInputSync(4, static=1, key=0, slop_ns=10, callback=lambda *m: got.append(m), clock=lambda: now[0])
    static.add(1, 0, type("Info", (), {"header": hdr})())
    static.add(0, 300, type("Depth", (), {"header": hdr})())
    now[0] = 0.5
    assert len(static.release_waited(0, 0.1, optional=(2, 3))) == 1 and got[-1][2:] == (None, None)


def test_the_cli_offers_the_sequence_events_the_generator_knows():
    from spore_core.synthesis.sequence import EVENTS
    from spore_ros.tools.commands import SEQUENCE_EVENTS

    assert SEQUENCE_EVENTS == EVENTS


def test_tracking_parameters_are_checked():
    from spore_ros.params import params_from_values

    assert params_from_values({}).tracking is None
    p = params_from_values({"tracking.enabled": True, "tracking.lost_statuses": "intersecting, floating"})
    assert p.tracking.lost_statuses == ("intersecting", "floating")
    with pytest.raises(ValueError, match="tracking.lost_statuses"):
        params_from_values({"tracking.enabled": True, "tracking.lost_statuses": "wobbly"})
    with pytest.raises(ValueError, match="tracking.min_score"):
        params_from_values({"tracking.enabled": True, "tracking.min_score": 1.5})


def test_the_tracking_backend_takes_the_tracking_iterations(registry):
    """tracking.iterations 0 (the default): spore_icp polishes the last pose alone, at its finest stage with
    TRACKING_POLISH; -1: the backend's own steps and stages; icp: 0 or -1 = its own iterations."""
    from spore_ros.params import params_from_values
    from spore_ros.pipeline import TRACKING_POLISH, make_pipeline

    def tracking_refiner(**values):
        p = params_from_values({"tracking.enabled": True, "outputs.marker_mode": "none", **values})
        return make_pipeline(p, "refiner", registry=registry).stage.tracking_refiner

    detect = make_pipeline(params_from_values({}), "refiner", registry=registry).refiner.params
    t = tracking_refiner().params
    assert t.iterations == 0 and t.polish_iterations == 4 and t.polish_schedule == detect.polish_schedule[-1:]
    assert {k: getattr(t, k) for k in TRACKING_POLISH} == TRACKING_POLISH
    own = tracking_refiner(**{"tracking.iterations": -1, "tracking.polish_iterations": 0}).params
    assert own == detect
    assert tracking_refiner(**{"tracking.iterations": 2}).params.iterations == 2
    for n in (0, -1):
        icp = tracking_refiner(**{"tracking.backend": "icp", "tracking.iterations": n})
        assert icp.iterations == 30
    assert tracking_refiner(**{"tracking.backend": "icp", "tracking.iterations": 8}).iterations == 8
    with pytest.raises(ValueError, match="tracking.iterations"):
        params_from_values({"tracking.enabled": True, "tracking.iterations": -2})


def test_late_masks_and_poses_are_paired_by_stamp_and_the_unused_ones_still_reported():
    from types import SimpleNamespace

    from spore_ros.node.late_detections import LateDetections

    def msg(name: str, stamp: int):
        return SimpleNamespace(name=name, header=SimpleNamespace(stamp=SimpleNamespace(sec=0, nanosec=stamp)))

    passed = []
    late = LateDetections(2, 3, slop_ns=10, keep=2, on_discard=lambda i, m, why, miss: passed.append((m.name, why)))
    late.filter(2, msg("m100", 100), "out_of_order", ())
    late.filter(3, msg("p95", 95), "out_of_order", ())
    late.filter(3, msg("p50", 50), "passed_over", ())  # not late: the owner's to count
    late.filter(0, msg("d10", 10), "out_of_order", ())  # a late depth frame is not a detection
    assert passed == [("p50", "passed_over"), ("d10", "out_of_order")]
    late.filter(2, msg("m200", 200), "out_of_order", ())
    late.filter(2, msg("m300", 300), "out_of_order", ())  # three masks held, keep = 2: m100 leaves, with p95
    assert sorted(passed[-2:]) == [("m100", "late_superseded"), ("p95", "late_superseded")]
    late.filter(3, msg("p205", 205), "out_of_order", ())
    late.filter(3, msg("p305", 305), "out_of_order", ())
    assert [m.name for m in late.take()] == ["m300", "p305"]  # the newest pair; the older ones leave
    assert sorted(passed[-2:]) == [("m200", "late_superseded"), ("p205", "late_superseded")]
    assert late.take() is None
    late.filter(2, msg("m400", 400), "out_of_order", ())  # its initial_poses never comes
    late.filter(2, msg("m500", 500), "out_of_order", ())
    late.filter(3, msg("p500", 500), "out_of_order", ())
    assert [m.name for m in late.take()] == ["m500", "p500"] and passed[-1] == ("m400", "late_unpaired")
    assert late.attach(("d", "i", None, None)) == ("d", "i", None, None, None, None)
    late.lost_with(("d", "i", None, None, msg("m600", 600), msg("p600", 600)))  # the worker died with the frame
    assert passed[-2:] == [("m600", "late_frame_lost"), ("p600", "late_frame_lost")]
    late.lost_with(("d", "i", None, None, None, None))  # no pair went with it
    assert len(passed) == 9
    slop = [10]  # the synchroniser's automatic slop, read when pairing
    moving = LateDetections(2, 3, slop_ns=lambda: slop[0], on_discard=lambda i, m, why, miss: passed.append(why))
    moving.filter(2, msg("m1000", 1000), "out_of_order", ())
    moving.filter(3, msg("p1020", 1020), "out_of_order", ())
    assert moving.take() is None
    slop[0] = 20
    assert [m.name for m in moving.take()] == ["m1000", "p1020"]
    off = LateDetections(2, 3, slop_ns=10, enabled=False, on_discard=lambda *a: passed.append(a[2]))
    off.filter(2, msg("m400", 400), "out_of_order", ())
    assert passed[-1] == "out_of_order" and off.attach(("d",)) == ("d",)


def test_a_lost_object_is_reported_until_its_time_out_then_forgotten_and_a_detection_brings_it_back(registry, removal):
    f = removal.frames[0]
    n = len(f.object_ids)
    tracker = Tracker(registry, TrackingParams(lost_after=1, lost_timeout_s=0.5))
    t0 = 5_000_000_000
    det = _observation(f, t0)
    det.object_ids, det.init_poses, det.labels = f.object_ids, f.gt_poses, f.labels
    frame, detected, _ = tracker.compose(det)
    tracker.update(frame, f.gt_poses, ["plausible"] * n, np.ones(n, bool), detected)
    unseen = np.zeros(n, bool)  # nothing observed any more: every object suspect, lost after one frame
    seen = []
    for dt in (0.1, 0.3, 0.6, 0.7, 0.8):
        frame, detected, _ = tracker.compose(_observation(f, t0 + int(dt * 1e9)))
        up = tracker.update(
            frame, frame.init_poses, ["plausible"] * len(frame.object_ids), unseen[: len(frame.object_ids)], detected
        )
        seen.append((len(frame.object_ids), set(up.states)))
    # lost at 0.1 s; reported at 0.3, 0.6 (0.5 s after the loss) and a last time at 0.7 s; then forgotten
    assert seen[:4] == [(n, {LOST})] * 4 and seen[4] == (0, set()) and tracker.expired == n
    frame, detected, _ = tracker.compose(det)
    assert detected.all() and len(frame.object_ids) == n  # a detection brings them back


@settings(max_examples=15, deadline=None)
@given(poses, poses)
def test_a_late_detection_of_an_object_not_tracked_then_is_carried_by_the_camera_motion(
    registry, removal, camera, moved
):
    """Three tracked objects stand still while the camera moves by ``camera`` (their tracked poses go from P to
    camera @ P), a fourth was moved by the user; a late detection of a fifth, not tracked at its stamp, is carried
    by the camera's motion (of the tracked objects' motions, the one that best moves all), whatever the moved one
    did."""
    from collections import deque

    from spore_core.tracking.state import Track

    f = removal.frames[0]
    ids = [int(i) for i in f.object_ids[:4]]
    new_id = next(int(i) for i in registry if int(i) not in f.object_ids)
    t0, t1 = 1_000_000_000, 1_200_000_000
    tracker = Tracker(registry)
    for k, obj_id in enumerate(ids):
        P = f.gt_poses[k]
        now = moved @ P if k == 3 else camera @ P
        tracker.tracks[obj_id] = Track(obj_id, now, TRACKING, history=deque([(t0, P), (t1, now)]))
    D = f.gt_poses[0] @ make_pose(np.eye(3), np.array([0.05, 0.0, 0.0]))
    assert tracker.late_detection(t0, np.array([new_id]), D[None]) == 1
    frame, detected, _ = tracker.compose(_observation(f, t1 + 66_666_667))
    k = list(frame.object_ids).index(new_id)
    assert detected[k] and not detected[np.arange(len(detected)) != k].any()
    np.testing.assert_allclose(frame.init_poses[k], camera @ D, atol=1e-9)


@pytest.mark.slow
def test_the_tracking_ab_bench_applies_each_arms_settings_and_keeps_the_arms_apart(registry):
    """bench/tracking_ab.py: an arm's "params" / "polish" / "tracker" reach its pipeline; two arms of the same
    setting run in lockstep give the same figures (nothing leaks from one arm's pipeline to the other's)."""
    from bench.tracking_ab import make_arm, run
    from msg_bridge.types import rosbags_types

    arm = make_arm(
        registry,
        {
            "params": {"tracking.polish_iterations": 3},
            "polish": {"polish_target_stride": 3},
            "tracker": {"mask_stride": 1},
        },
        "spore_icp",
    )
    p = arm.stage.tracking_refiner.params
    assert (p.polish_iterations, p.polish_target_stride, arm.stage.tracker.params.mask_stride) == (3, 3, 1)
    with pytest.raises(ValueError, match="unknown arm keys"):
        make_arm(registry, {"tracking": {}}, "spore_icp")
    same = {"tracker": {"lost_after": TrackingParams().lost_after}}  # the default, spelt out
    out = run(
        registry,
        rosbags_types(),
        {"base": {}, "variant": same},
        2,
        5,
        "spore_icp",
        frames=6,
        detect_every=3,
        objects=3,
        log=lambda _: None,
    )
    a, b = out["arms"]["base"], out["arms"]["variant"]
    assert a["add_auc_per_sequence"] == b["add_auc_per_sequence"] and len(a["add_auc_per_sequence"]) == 2
    assert a["loss"] == b["loss"] and a["loss"]["events"] == 1  # one of the two sequences has an event
    assert a["ms_per_tracked_frame"] > 0 and out["ratio_ms_mean"] > 0


@settings(max_examples=15, deadline=None)
@given(small_motions)
def test_a_lost_object_is_reported_where_it_was_in_the_scene_while_the_camera_moves(registry, removal, camera):
    """The camera moves by ``camera`` every frame and every object stands still (tracked poses go P, camera @ P, ...);
    one object's pose turns suspect (a low score) and it is lost after lost_after frames: from then on it is
    reported at its last trusted pose moved by the camera's motion, frame by frame, not held in the camera frame."""
    f = removal.frames[0]
    n, dt = len(f.object_ids), 66_666_667
    tracker = _detected_at_truth(
        Tracker(registry, TrackingParams(lost_after=2, max_step_m=10.0, max_step_deg=180.0)), f
    )  # the scores decide
    P = f.gt_poses
    for k in range(1, 7):
        P = np.stack([camera @ T for T in P])
        frame, detected, _ = tracker.compose(_observation(f, 10**9 + k * dt))
        refined = P.copy()
        scores = np.ones(n)
        if k >= 2:  # from frame 2 on the first object's refinement is off and scores low
            refined[0, :3, 3] += 0.05
            scores[0] = 0.0
        up = tracker.update(frame, refined, ["plausible"] * n, np.ones(n, bool), detected, scores=scores)
        assert up.states[0] == (LOST if k >= 3 else TRACKING), (k, up.states)
        if k >= 3:  # its last trusted pose (frame 1's) carried to frame k by the camera: where it stands
            np.testing.assert_allclose(up.poses[0], P[0], atol=1e-9)
        np.testing.assert_allclose(up.poses[1:], P[1:], atol=1e-12)


@pytest.mark.slow
def test_a_lost_object_is_reported_not_refined_unscored_and_of_unknown_plausibility(registry):
    """From the frame an object is lost in on (a moved object: refined there, its pose rejected), /diagnostics
    reports it refined false (flag "lost", counted as passed_through.lost), score 0 and plausibility unknown: its
    pose is the last trusted one, which neither the backend nor the classes judged in that frame. A grasping stack
    taking refined, plausible objects (examples/grasp_target.py) never takes it. The next detection brings it
    back judged: refined, classified, scored."""
    from bench.tracking import make_pipeline_for, sequence_messages
    from msg_bridge.diagnostics import diagnostics_to_dicts
    from msg_bridge.types import rosbags_types
    from spore_core.synthesis.sequence import SequenceConfig, generate_sequence

    cfg = SequenceConfig(
        n_frames=15, detect_every=7, event="move", event_frame=9, scale=0.5, n_objects=(4, 4), orbit_deg_s=30.0
    )
    seq = generate_sequence(registry, 5, cfg)
    types = rosbags_types()
    pipe = make_pipeline_for(registry, "spore_icp", True, None)
    lost_frames, first, back = 0, None, None
    for j, m in enumerate(sequence_messages(seq, types)):
        res = pipe.process(*m)
        assert res.ok, res.detail
        objects = {
            int(s["values"]["object_id"]): s["values"]
            for s in diagnostics_to_dicts(pipe.build_outputs(res, types)["/diagnostics"])
            if "object_id" in s["values"]
        }
        for obj_id, state in zip(res.object_ids, res.track_states):
            v = objects[int(obj_id)]
            assert v["track_state"] == state
            if int(obj_id) == seq.event_id and first is not None and state == REINITIALISED:
                back = v
            if state != LOST:
                continue
            lost_frames += 1
            first = j if first is None and int(obj_id) == seq.event_id else first
            assert (v["refined"], v["plausibility"], float(v["score"])) == ("false", "unknown", 0.0), (j, obj_id, v)
    assert first is not None and first <= cfg.event_frame + 2, "the moved object was not lost"
    assert pipe.stats.passed_through["lost"] == lost_frames > 0
    assert back is not None and back["refined"] == "true" and back["plausibility"] != "unknown", back
    assert float(back["score"]) > 0.5, back
