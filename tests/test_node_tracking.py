"""Tracking mode of the refiner node on a real middleware (a separate ``python -m spore_ros.node.refiner`` process on
an isolated LOCALHOST graph): a depth image with camera_info and nothing else, as a camera driver publishes between
the detector's frames, comes back refined from the last poses, every object with its tracking state; a later
detection re-initialises the objects it names.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from ros_harness import bag_frames, frame_msgs, refiner_session, set_stamp

from msg_bridge.frame import mask_ids
from msg_bridge.images import image_to_labels
from msg_bridge.poses import pose_array_to_matrices

pytestmark = [pytest.mark.ros, pytest.mark.slow]

RESULT_TIMEOUT_S = 60.0
TRACK_STATES = {"tracking", "lost", "reinitialised"}


@pytest.fixture(scope="module")
def tracking_node(tmp_path_factory):
    """(harness, refiner process, bag frames): tracking on, the learned backend (the fastest that refines)."""
    frames = bag_frames()
    h, w = int(frames[0].depth.height), int(frames[0].depth.width)
    with refiner_session(
        tmp_path_factory.mktemp("tracking_node"),
        [
            "-p",
            "tracking.enabled:=true",
            "-p",
            "refiner.backend:=spore",
            "-p",
            f"limits.max_pixels:={h * w}",
            "-p",
            "diagnostics.period_s:=0.2",
            "-p",
            "sync.max_input_age_s:=0.0",
            "-p",
            "outputs.marker_mode:=none",
        ],
    ) as (harness, proc):
        yield harness, proc, frames


def _object_statuses(harness, stamp: int) -> list[dict]:
    diag = harness.wait(lambda: harness.frame_diagnostics(stamp), RESULT_TIMEOUT_S, f"diagnostics at {stamp}")
    return [d for d in diag if "track_state" in d["values"]]


def _states(harness, stamp: int) -> dict[int, str]:
    """object id -> tracking state in the diagnostics of ``stamp``."""
    return {int(d["values"]["object_id"]): d["values"]["track_state"] for d in _object_statuses(harness, stamp)}


def test_depth_only_frames_are_tracked_from_the_last_poses(tracking_node):
    harness, _, frames = tracking_node
    bf = frames[0]
    base = max(f.stamp_ns for f in frames) + 10 * 1_000_000_000
    sent: list[int] = []

    def detection_frame() -> None:  # the module's first frame: the node's subscriptions may not have matched ours
        sent.append(base + len(sent) * 66_666_667)
        harness.publish(set_stamp(frame_msgs(bf), sent[-1]))

    first = harness.publish_until(
        detection_frame, lambda: harness.poses_at(sent[-1]), "the detection frame's poses", 5.0, RESULT_TIMEOUT_S
    )
    stamps = [sent[-1] + k * 66_666_667 for k in range(4)]  # 15 Hz
    detection = frame_msgs(bf)
    n = len(first.poses)
    assert n == len(detection["initial_poses"].poses) > 1
    assert set(_states(harness, stamps[0]).values()) == {"reinitialised"}
    for stamp in stamps[1:]:  # what a driver sends between detections: depth and camera_info only
        harness.publish(set_stamp(frame_msgs(bf), stamp), roles=("depth", "camera_info"))
        tracked = harness.wait(
            lambda stamp=stamp: harness.poses_at(stamp), RESULT_TIMEOUT_S, f"tracked poses at {stamp}"
        )
        assert len(tracked.poses) == n and tracked.header.frame_id == first.header.frame_id
        statuses = _object_statuses(harness, stamp)
        assert len(statuses) == n and {d["values"]["track_state"] for d in statuses} <= TRACK_STATES
    # the same depth image again and again: the tracked poses stay where the detection frame left them
    T_first = pose_array_to_matrices(first)
    T_last = pose_array_to_matrices(harness.poses_at(stamps[-1]))
    assert np.abs(T_last[:, :3, 3] - T_first[:, :3, 3]).max() < 0.02
    assert harness.wait(lambda: harness.counter("frames_refined") >= len(stamps), 30, "frames_refined")


def test_a_new_detection_reinitialises_the_objects_it_names(tracking_node):
    """The objects the detection names come back reinitialised; tracked objects it does not name (those of the
    previous test's frame not in this one) are still reported, with a state of their own."""
    harness, _, frames = tracking_node
    bf = frames[1 % len(frames)]
    named = set(mask_ids(image_to_labels(bf.masks)).tolist())
    base = max(f.stamp_ns for f in frames) + 20 * 1_000_000_000
    stamps = itertools.count(base, 66_666_667)
    s0, s1, s2 = next(stamps), next(stamps), next(stamps)
    harness.publish(set_stamp(frame_msgs(bf), s0))
    harness.wait(lambda: harness.poses_at(s0), RESULT_TIMEOUT_S, "the first detection")
    harness.publish(set_stamp(frame_msgs(bf), s1), roles=("depth", "camera_info"))
    harness.wait(lambda: harness.poses_at(s1), RESULT_TIMEOUT_S, "the tracked frame")
    tracked = _states(harness, s1)
    assert named <= set(tracked) and "reinitialised" not in {tracked[i] for i in named}
    harness.publish(set_stamp(frame_msgs(bf), s2))
    harness.wait(lambda: harness.poses_at(s2), RESULT_TIMEOUT_S, "the second detection")
    again = _states(harness, s2)
    assert {again[i] for i in named} == {"reinitialised"}
    assert set(tracked) <= set(again) and all(again[i] in TRACK_STATES for i in set(again) - named)


def test_a_detection_that_comes_after_its_frame_was_tracked_reinitialises_at_the_next_frame(tracking_node):
    """A detector slower than tracking.sync_wait_s: its mask and poses for frame s1 arrive after s1 was tracked
    (refused by the synchroniser as out of order). They are held, not lost, and re-initialise the ids they name
    at the next frame, s2; the node status counts them in track.late_reinits."""
    harness, _, frames = tracking_node
    bf = frames[2 % len(frames)]
    named = set(mask_ids(image_to_labels(bf.masks)).tolist())
    base = max(f.stamp_ns for f in frames) + 30 * 1_000_000_000
    s0, s1, s2 = base, base + 66_666_667, base + 133_333_334
    harness.publish(set_stamp(frame_msgs(bf), s0))
    harness.wait(lambda: harness.poses_at(s0), RESULT_TIMEOUT_S, "the first detection")
    before = harness.node_values()
    harness.publish(set_stamp(frame_msgs(bf), s1), roles=("depth", "camera_info"))
    harness.wait(lambda: harness.poses_at(s1), RESULT_TIMEOUT_S, "the tracked frame")
    assert "reinitialised" not in {_states(harness, s1)[i] for i in named}
    harness.publish(set_stamp(frame_msgs(bf), s1), roles=("masks", "initial_poses"))  # the detector, late
    harness.publish(set_stamp(frame_msgs(bf), s2), roles=("depth", "camera_info"))
    harness.wait(lambda: harness.poses_at(s2), RESULT_TIMEOUT_S, "the frame after the late detection")
    assert {_states(harness, s2)[i] for i in named} == {"reinitialised"}
    values = harness.frame_diagnostics(s2)[0]["values"]
    assert int(values["track.late_reinits"]) - int(before.get("track.late_reinits", 0)) == len(named)
    after = harness.node_values()
    refused = [k for k in set(before) | set(after) if k.startswith("lost.") and ("out_of_order" in k or "late" in k)]
    assert all(after.get(k) == before.get(k) for k in refused), (before, after)  # held and used, not lost


def test_a_late_detection_the_worker_dies_with_is_counted_not_lost_silently(tracking_node):
    """The worker is killed while it holds a depth frame that carries a late (mask, initial_poses) pair: the pair is
    either used (its ids are reinitialised in that frame's result) or counted as lost with the frame
    (lost.masks.late_frame_lost and lost.initial_poses.late_frame_lost); never neither. The tracks die with the
    worker: the next depth-only frame is rejected no_objects (unless the worker died idle, before the frame reached it,
    and its successor refined the frame), and a detection starts tracking again."""
    import os
    import signal

    harness, _, frames = tracking_node
    bf = frames[1 % len(frames)]
    named = set(mask_ids(image_to_labels(bf.masks)).tolist())
    base = max(f.stamp_ns for f in frames) + 60 * 1_000_000_000
    s0, s1, s2, s3, s4 = (base + k * 66_666_667 for k in range(5))
    harness.publish(set_stamp(frame_msgs(bf), s0))
    harness.wait(lambda: harness.poses_at(s0), RESULT_TIMEOUT_S, "the first detection")
    harness.publish(set_stamp(frame_msgs(bf), s1), roles=("depth", "camera_info"))
    harness.wait(lambda: harness.poses_at(s1), RESULT_TIMEOUT_S, "the tracked frame")
    before = harness.node_values()
    pid, deaths = int(before["worker_pid"]), int(before["worker_deaths"])
    harness.publish(set_stamp(frame_msgs(bf), s1), roles=("masks", "initial_poses"))  # the detector, late
    harness.publish(set_stamp(frame_msgs(bf), s2), roles=("depth", "camera_info"))  # takes the late pair along
    harness.wait_counter("frames_in", int(before["frames_in"]) + 1, 30)
    os.kill(pid, signal.SIGKILL)
    harness.wait(lambda: int(harness.node_values()["worker_deaths"]) > deaths, 90, "the death counted")

    def outcome():  # killed with the frame in it (the usual case), or after it was published
        v = harness.node_values()
        lost = [
            int(v.get(f"lost.{r}.late_frame_lost", 0)) - int(before.get(f"lost.{r}.late_frame_lost", 0))
            for r in ("masks", "initial_poses")
        ]
        if any(lost):
            return "lost", lost
        return ("used", {_states(harness, s2)[i] for i in named}) if harness.poses_at(s2) is not None else None

    kind, what = harness.wait(outcome, 30, "the late pair used or counted lost")
    assert (kind, what) in (("lost", [1, 1]), ("used", {"reinitialised"})), (kind, what)
    # Used: by the old worker (killed after it replied: the tracks die with it), or by its successor (killed while
    # idle, before the frame reached it: the node respawns it and hands it the frame, which starts the tracks anew)
    by_successor = kind == "used" and int(harness.frame_diagnostics(s2)[0]["values"]["worker_pid"]) != pid
    rejected = int(harness.node_values().get("rejected.no_objects", 0))
    harness.publish(set_stamp(frame_msgs(bf), s3), roles=("depth", "camera_info"))
    if by_successor:
        harness.wait(lambda: harness.poses_at(s3), RESULT_TIMEOUT_S, "the frame tracked by the successor")
        assert {_states(harness, s3)[i] for i in named} <= {"tracking", "lost"}
    else:
        harness.wait_counter("rejected.no_objects", rejected + 1, RESULT_TIMEOUT_S)
    harness.publish(set_stamp(frame_msgs(bf), s4))
    harness.wait(lambda: harness.poses_at(s4), RESULT_TIMEOUT_S, "a detection refined by the new worker")
    assert {_states(harness, s4)[i] for i in named} == {"reinitialised"}
