"""The refiner node on a real middleware: started as a separate process (``python -m spore_ros.node.refiner``) on an
isolated LOCALHOST graph, fed the bundled bag's frames by an in-test publisher.

One node process serves the whole module (start-up costs seconds); tests run in file order and use strictly
increasing stamps (:func:`next_stamp`) so that each one starts from a synchroniser in a known state.
"""

from __future__ import annotations

import copy
import itertools

import numpy as np
import pytest
import yaml
from ros_harness import (
    NODE_NAME,
    ROOT,
    Harness,
    RefinerProcess,
    bag_frames,
    frame_msgs,
    now_ns,
    pick_domain_id,
    refiner_session,
    ros_env,
    run_refiner,
    set_stamp,
    stamp_ns,
)

from msg_bridge.contract import OPTIONAL_OUTPUTS, TOPIC_DETECTIONS
from msg_bridge.poses import pose_array_to_matrices
from msg_bridge.types import RCLPY_TYPES
from spore_core.metrics import ad
from spore_core.objects.ycbv_models import ycbv_registry
from spore_ros.param_specs import PARAM_SPECS
from spore_ros.params import params_from_values

RESULT_TIMEOUT_S = 60.0
#: for what the node reports within a status period or two (0.2 s here), with room for a loaded machine
STATUS_TIMEOUT_S = 30.0
_stamps = itertools.count()


def next_stamp(frames) -> int:
    """Fresh stamps, 1 s apart, after every stamp of the bag."""
    return max(f.stamp_ns for f in frames) + (10 + next(_stamps)) * 1_000_000_000


@pytest.fixture(scope="module")
def frames():
    return bag_frames()


@pytest.fixture(scope="module")
def ros(tmp_path_factory, frames):
    """(harness, refiner process): the node runs the ICP backend with a pixel limit of exactly one frame, no input
    age limit (the tests use the bag's 2023 stamps) and a reliable camera_info subscription (the QoS-mismatch
    test offers it a best-effort publisher); the other inputs keep the default, best effort."""
    h, w = int(frames[0].depth.height), int(frames[0].depth.width)
    with refiner_session(
        tmp_path_factory.mktemp("node"),
        [
            "-p",
            "refiner.backend:=icp",
            "-p",
            f"limits.max_pixels:={h * w}",
            "-p",
            "diagnostics.period_s:=0.2",
            "-p",
            "watchdog.timeout_s:=2.0",
            "-p",
            "sync.max_input_age_s:=0.0",
            "-p",
            "qos.camera_info.reliability:=reliable",
        ],
    ) as session:
        yield session


def refine(ros, msgs, stamp: int):
    """Publish one complete frame and wait for its refined_poses."""
    harness, _ = ros
    set_stamp(msgs, stamp)
    harness.publish(msgs)
    return harness.wait(lambda: harness.poses_at(stamp), RESULT_TIMEOUT_S, f"refined_poses at {stamp}")


def publish_until(harness, publish, what: str, every_s: float = 5.0) -> int:
    """``publish(t)`` of a frame stamped ``t`` = now, again with a fresh stamp every ``every_s``, until refined_poses
    at ``t`` arrive; returns that ``t``. For best-effort subscriptions (:meth:`Harness.publish_until`); a frame sent
    again with its old stamp would soon be older than ``sync.max_input_age_s`` and rejected stale."""
    sent: list[int] = []

    def fresh() -> None:
        sent.append(now_ns())
        publish(sent[-1])

    harness.publish_until(fresh, lambda: harness.poses_at(sent[-1]), what, every_s, RESULT_TIMEOUT_S)
    return sent[-1]


@pytest.mark.ros
@pytest.mark.slow
def test_every_bag_frame_comes_back_refined_and_closer_to_ground_truth(ros, frames):
    harness, _proc = ros
    registry = ycbv_registry()
    # a first frame until one comes back (a best-effort sample sent before the node's subscriptions matched is
    # lost), stamped anew each time but before the bag's, which then follow in order, each sent once
    sent: list[int] = []

    def first_frame() -> None:
        sent.append(frames[0].stamp_ns - 10_000_000_000 + len(sent) * 100_000_000)
        harness.publish(set_stamp(frame_msgs(frames[0]), sent[-1]))

    harness.publish_until(first_frame, lambda: harness.poses_at(sent[-1]), "a first frame", 5.0, RESULT_TIMEOUT_S)
    n_before = harness.wait_counter("frames_refined", 1, STATUS_TIMEOUT_S)["frames_refined"]
    n_before, rejected_before = int(n_before), harness.counter("frames_rejected")
    err_init, err_ref = [], []
    for bf in frames:
        msgs = frame_msgs(bf)
        harness.publish(msgs)  # the bag's own stamps
        out = harness.wait(lambda bf=bf: harness.poses_at(bf.stamp_ns), RESULT_TIMEOUT_S, f"frame {bf.stamp_ns}")
        assert out.header.frame_id == msgs["initial_poses"].header.frame_id
        assert len(out.poses) == len(msgs["initial_poses"].poses)
        diag = harness.wait(
            lambda bf=bf: harness.frame_diagnostics(bf.stamp_ns), STATUS_TIMEOUT_S, "per-frame diagnostics"
        )
        objects = [s for s in diag if s["name"] != NODE_NAME]
        ids = [int(i) for i in np.unique(_mask_ids(msgs)) if i != 0]
        assert [int(s["values"]["object_id"]) for s in objects] == ids  # one status per object, mask-id order
        for s in objects:
            assert {"name", "plausibility", "score", "chosen_iteration", "translation_change_mm"} <= set(s["values"])
        T_init = pose_array_to_matrices(msgs["initial_poses"])
        T_ref = pose_array_to_matrices(out)
        T_gt = pose_array_to_matrices(msgs["ground_truth_poses"])
        for obj_id, a, b, g in zip(ids, T_init, T_ref, T_gt):
            err_init.append(ad(a, g, registry[obj_id]))
            err_ref.append(ad(b, g, registry[obj_id]))
    print(
        f"mean AD over {len(err_init)} objects: init {1e3 * np.mean(err_init):.1f} mm -> "
        f"refined {1e3 * np.mean(err_ref):.1f} mm"
    )
    assert np.mean(err_ref) < np.mean(err_init)
    vals = harness.wait_counter("frames_refined", n_before + len(frames), STATUS_TIMEOUT_S)
    assert int(vals["frames_rejected"]) == rejected_before


@pytest.mark.ros
@pytest.mark.slow
def test_node_status_reports_rate_latency_and_counts(ros):
    harness, _ = ros
    vals = harness.node_values()
    for key in (
        "input_rate_hz",
        "latency_ms_mean",
        "frames_in",
        "frames_refined",
        "frames_rejected",
        "frames_replaced",
        "dropped.depth",
        "silent_inputs",
        "stamp_latency_ms_p50",
        "stamp_latency_ms_p99",
        "frames_late",
    ):
        assert key in vals, key
    assert float(vals["latency_ms_mean"]) > 0
    # the bag's stamps are years old: what a user would see as stamp-to-publish latency says so
    assert float(vals["stamp_latency_ms_p99"]) >= float(vals["stamp_latency_ms_p50"]) > 1e3


def _mask_ids(msgs) -> np.ndarray:
    m = msgs["masks"]
    dt = np.dtype(
        np.uint8 if m.encoding in ("mono8", "8UC1") else np.uint16 if m.encoding in ("mono16", "16UC1") else np.int32
    )
    dt = dt.newbyteorder(">" if m.is_bigendian else "<")
    return np.frombuffer(bytes(m.data), dt).reshape(m.height, -1)[:, : m.width]


def _set_mask(msgs, labels: np.ndarray) -> None:
    m = msgs["masks"]
    dt = np.dtype(np.uint16 if m.encoding in ("mono16", "16UC1") else np.uint8)
    m.encoding, m.is_bigendian, m.step = ("mono16" if dt == np.uint16 else "mono8"), 0, labels.shape[1] * dt.itemsize
    m.height, m.width = labels.shape
    m.data = np.ascontiguousarray(labels.astype(dt)).tobytes()


def _drop_pose(msgs):
    msgs["initial_poses"].poses = msgs["initial_poses"].poses[:-1]


def _unknown_id(msgs):
    labels = _mask_ids(msgs).copy()
    labels[:8, :8] = 99  # id 99 is not a YCB-Video object
    _set_mask(msgs, labels)
    msgs["initial_poses"].poses = list(msgs["initial_poses"].poses) + [copy.deepcopy(msgs["initial_poses"].poses[-1])]


def _poses_in_another_frame(msgs):
    msgs["initial_poses"].header.frame_id = "base_link"  # camera-frame values labelled base_link


def _long_frame_id(msgs):
    msgs["initial_poses"].header.frame_id = "f" * 1000  # the outputs would copy it


def _crop_mask(msgs):
    _set_mask(msgs, _mask_ids(msgs)[: msgs["masks"].height // 2, : msgs["masks"].width // 2].copy())


def _bad_encoding(msgs):
    msgs["depth"].encoding = "rgb8"


def _short_data(msgs):
    msgs["depth"].data = bytes(msgs["depth"].data)[: -msgs["depth"].step]


def _too_many_pixels(msgs):
    d = msgs["depth"]  # one column more than max_pixels (= one frame) allows, with consistent data
    img = np.frombuffer(bytes(d.data), np.uint16).reshape(d.height, d.width)
    d.data = np.ascontiguousarray(np.pad(img, ((0, 0), (0, 1)))).tobytes()
    d.width, d.step = d.width + 1, (d.width + 1) * 2


def _nan_quaternion(msgs):
    msgs["initial_poses"].poses[0].orientation.x = float("nan")


def _non_unit_quaternion(msgs):
    q = msgs["initial_poses"].poses[0].orientation
    q.x, q.y, q.z, q.w = 2 * q.x, 2 * q.y, 2 * q.z, 2 * q.w


def _camera_never_seen(msgs):
    for role in ("depth", "masks", "initial_poses"):  # no camera_info has ever come for this frame_id
        msgs[role].header.frame_id = "another_camera_optical_frame"


BAD_INPUTS = [
    ("pose_count_mismatch", _drop_pose, None),
    ("frame_mismatch", _poses_in_another_frame, None),
    ("bad_frame_id", _long_frame_id, None),
    ("size_mismatch", _crop_mask, None),
    ("bad_encoding", _bad_encoding, None),
    ("bad_data_length", _short_data, None),
    ("too_many_pixels", _too_many_pixels, None),
    ("non_finite_pose", _nan_quaternion, None),
    ("bad_quaternion", _non_unit_quaternion, None),
    ("missing_camera_info", _camera_never_seen, ("depth", "masks", "initial_poses")),
]


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.parametrize("reason,mangle,roles", BAD_INPUTS, ids=[c[0] for c in BAD_INPUTS])
def test_bad_input_is_reported_and_next_frame_refined(ros, frames, reason, mangle, roles):
    harness, _ = ros
    good = frames[0]
    before = harness.counter(f"rejected.{reason}")
    bad = set_stamp(frame_msgs(good), next_stamp(frames))
    if mangle is not None:
        mangle(bad)
    harness.publish(bad, roles or tuple(harness.pubs))
    vals = harness.wait_counter(f"rejected.{reason}", before + 1, STATUS_TIMEOUT_S)
    assert vals["last_rejection.reason"] == reason
    assert int(vals["last_rejection.stamp_ns"]) == stamp_ns(bad["depth"])
    assert len(vals["last_rejection.detail"]) <= 256
    refine(ros, frame_msgs(good), next_stamp(frames))
    vals = harness.wait_counter(f"rejected.{reason}", before + 1, STATUS_TIMEOUT_S)
    assert int(vals[f"rejected.{reason}"]) == before + 1
    assert harness.poses_at(stamp_ns(bad["depth"])) is None  # a rejected frame publishes no poses


@pytest.mark.ros
@pytest.mark.slow
def test_an_unknown_id_is_passed_through_and_the_known_objects_refined(ros, frames):
    harness, _ = ros
    good = frames[0]
    msgs = frame_msgs(good)
    _unknown_id(msgs)
    stamp = next_stamp(frames)
    out = refine(ros, msgs, stamp)
    init = pose_array_to_matrices(msgs["initial_poses"])
    got = pose_array_to_matrices(out)
    assert got.shape == init.shape  # every object of the frame comes back, in the input order
    np.testing.assert_array_equal(got[-1], init[-1])  # id 99 (the last, highest id) unchanged
    assert not np.allclose(got[:-1], init[:-1])  # the known objects refined
    diag = harness.wait(lambda: harness.frame_diagnostics(stamp), RESULT_TIMEOUT_S, f"diagnostics at {stamp}")
    assert int(diag[0]["values"]["passed_through.unknown_id"]) >= 1
    assert diag[-1]["values"]["object_id"] == "99" and diag[-1]["values"]["refined"] == "false"


@pytest.mark.ros
@pytest.mark.slow
def test_a_frame_without_camera_info_uses_the_latest_one(ros, frames):
    harness, _ = ros
    msgs = set_stamp(frame_msgs(frames[0]), next_stamp(frames))
    harness.publish(msgs, ("depth", "masks", "initial_poses"))  # sync.camera_info: latest (the default)
    stamp = stamp_ns(msgs["depth"])
    harness.wait(lambda: harness.poses_at(stamp), RESULT_TIMEOUT_S, "the frame refined without its camera_info")


def _one_pixel_depth(msgs, stamp: int):
    d = copy.deepcopy(msgs["depth"])
    d.height, d.width, d.step, d.data = 1, 1, 2, b"\x01\x00"
    d.header.stamp.sec, d.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
    return d


@pytest.mark.ros
@pytest.mark.slow
def test_far_future_depth_before_each_frame_is_rejected_on_arrival_and_the_frames_refined(ros, frames):
    harness, _ = ros
    resets = harness.counter("sync_resets")
    future_before = harness.counter("rejected.future_stamp")
    future = 2_100_000_000 * 1_000_000_000  # the year 2036 (stamp seconds are int32): beyond sync.max_future_s
    for k in range(8):
        msgs = frame_msgs(frames[0])
        harness.pubs["depth"].publish(_one_pixel_depth(msgs, future + k))
        refine(ros, msgs, next_stamp(frames))
    vals = harness.wait_counter("rejected.future_stamp", future_before + 8, STATUS_TIMEOUT_S)
    assert int(vals["sync_resets"]) == resets and vals["last_rejection.reason"] in ("future_stamp", "replaced")
    assert all(harness.poses_at(future + k) is None for k in range(8))  # never published, so never in the latency
    assert float(vals["stamp_latency_ms_p50"]) > 0.0


@pytest.mark.ros
@pytest.mark.slow
def test_stamp_out_of_order_is_reported(ros, frames):
    harness, _ = ros
    before = harness.counter("rejected.stamp_out_of_order")
    t = next_stamp(frames)
    refine(ros, frame_msgs(frames[0]), t)
    late = t - 500_000_000  # half a second back: out of order, too small to be a looped replay
    harness.publish(set_stamp(frame_msgs(frames[0]), late))
    vals = harness.wait_counter("rejected.stamp_out_of_order", before + 1, STATUS_TIMEOUT_S)
    assert vals["last_rejection.reason"] == "stamp_out_of_order"
    resets = int(vals["sync_resets"])
    far = t - 1_500_000_000  # further back than sync.reset_backwards_s, but a single frame: rejected all the same
    harness.publish(set_stamp(frame_msgs(frames[0]), far))
    refine(ros, frame_msgs(frames[0]), next_stamp(frames))  # the next frame ends the backwards run: one frame long
    vals = harness.wait_counter("rejected.stamp_out_of_order", before + 2, STATUS_TIMEOUT_S)
    assert harness.poses_at(late) is None and harness.poses_at(far) is None
    assert int(vals["sync_resets"]) == resets


@pytest.mark.ros
@pytest.mark.slow
def test_tiny_mask_object_passes_through_flagged(ros, frames):
    harness, _ = ros
    msgs = frame_msgs(frames[0])
    labels = _mask_ids(msgs).copy()
    ids = [int(i) for i in np.unique(labels) if i]
    victim = ids[0]
    ys, xs = np.nonzero(labels == victim)
    keep = np.zeros(labels.shape, bool)
    keep[ys[:5], xs[:5]] = True  # five pixels left: below min_mask_pixels (50)
    labels[(labels == victim) & ~keep] = 0
    _set_mask(msgs, labels)
    stamp = next_stamp(frames)
    out = refine(ros, msgs, stamp)
    T_in = pose_array_to_matrices(msgs["initial_poses"])
    T_out = pose_array_to_matrices(out)
    np.testing.assert_allclose(T_out[0], T_in[0], atol=1e-9)  # passed through unrefined
    diag = harness.wait(lambda: harness.frame_diagnostics(stamp), STATUS_TIMEOUT_S, "diagnostics")
    status = next(s for s in diag if s["values"].get("object_id") == str(victim))
    assert status["values"]["refined"] == "false" and "min_mask_pixels" in status["values"]["note"]
    assert status["level"] == 1  # WARN
    refine(ros, frame_msgs(frames[0]), next_stamp(frames))


@pytest.mark.ros
@pytest.mark.slow
def test_frames_arriving_while_busy_are_replaced_and_counted(ros, frames):
    harness, _ = ros

    def settled(at_least: int):
        v = harness.node_values()
        n = int(v.get("frames_in", -1))
        return v if n >= at_least and int(v["frames_refined"]) + int(v["frames_rejected"]) == n else None

    harness.fresh_node_values(STATUS_TIMEOUT_S)  # the newest status postdates the previous test's last frame
    before = harness.wait(lambda: settled(0), STATUS_TIMEOUT_S, "a settled node status")
    burst = frames + frames  # back to back: far faster than one refinement, even when the transport is slow
    stamps = [next_stamp(frames) for _ in burst]
    for bf, t in zip(burst, stamps):
        harness.publish(set_stamp(frame_msgs(bf), t))
    harness.wait(lambda: harness.poses_at(stamps[-1]), RESULT_TIMEOUT_S, "the newest frame")  # never replaced
    n_in = int(before["frames_in"]) + len(burst)
    try:  # every frame in is refined or counted under a reason
        vals = harness.wait(lambda: settled(n_in), STATUS_TIMEOUT_S, "every frame refined or rejected")
    except AssertionError as err:
        raise AssertionError(f"{err}: {harness.node_values()}") from None
    assert int(vals["frames_in"]) == n_in
    assert int(vals["frames_replaced"]) > int(before["frames_replaced"])
    assert int(vals["rejected.replaced"]) == int(vals["frames_replaced"])


@pytest.mark.ros
@pytest.mark.slow
def test_refinement_runs_in_a_worker_process_and_inputs_are_counted(ros, frames):
    harness, proc = ros
    before = harness.wait(
        lambda: (v := harness.node_values()) and "received.depth" in v and v, STATUS_TIMEOUT_S, "a node status"
    )
    stamp = next_stamp(frames)
    refine(ros, frame_msgs(frames[0]), stamp)
    vals = harness.wait(
        lambda: (
            (v := harness.node_values())
            and int(v["received.initial_poses"]) > int(before["received.initial_poses"])
            and v
        ),
        STATUS_TIMEOUT_S,
        "received counts after a frame",
    )
    assert vals["worker"] == "process"
    pid = int(vals["worker_pid"])
    assert pid > 0 and pid != proc.proc.pid  # the pipeline is not in the node process
    for name in ("depth", "camera_info", "masks", "initial_poses"):  # one frame = one message on every input
        assert int(vals[f"received.{name}"]) >= int(before[f"received.{name}"]) + 1, name
    assert int(vals["received.depth"]) == int(vals["frames_in"])


@pytest.mark.ros
@pytest.mark.slow
def test_worker_crash_is_counted_respawned_and_the_node_keeps_refining(ros, frames):
    import os
    import signal

    harness, proc = ros
    ok_stamp = next_stamp(frames)
    refine(ros, frame_msgs(frames[0]), ok_stamp)  # the worker's pipeline has refined at least this one
    ok_diag = harness.wait(lambda: harness.frame_diagnostics(ok_stamp), STATUS_TIMEOUT_S, "its diagnostics")
    ok_before = int(ok_diag[0]["values"]["frames_ok"])
    vals = harness.node_values()
    pid, deaths, starts = int(vals["worker_pid"]), int(vals["worker_deaths"]), int(vals["worker_starts"])
    died = int(vals.get("rejected.worker_died", 0))
    stamp = next_stamp(frames)
    harness.publish(set_stamp(frame_msgs(frames[0]), stamp))
    # counted in frames_in, the frame goes straight to the idle worker, which refines it for about a second (both
    # outcomes of the kill are checked below)
    harness.wait_counter("frames_in", int(vals["frames_in"]) + 1, STATUS_TIMEOUT_S)
    os.kill(pid, signal.SIGKILL)
    harness.publish(set_stamp(frame_msgs(frames[0]), next_stamp(frames)))  # finds the worker dead if stamp was done
    after = harness.wait(
        lambda: (
            (v := harness.node_values()) and int(v["worker_deaths"]) > deaths and int(v["worker_starts"]) > starts and v
        ),
        90,
        "the death counted and a new worker",
    )
    assert int(after["worker_deaths"]) == deaths + 1
    assert int(after["worker_pid"]) != pid

    def outcome():  # the refined poses may still be on their way when the death is already counted
        v = harness.node_values()
        if int(v.get("rejected.worker_died", 0)) > died:
            return ("died", v)
        return ("done", v) if harness.poses_at(stamp) is not None else None

    kind, vals = harness.wait(outcome, STATUS_TIMEOUT_S, "the killed frame rejected or its result")
    if kind == "died":  # killed with the frame in it (the usual case): rejected, not lost
        assert int(vals["rejected.worker_died"]) == died + 1
        proc.wait_log(rf"refinement worker died with frame {stamp} ns", STATUS_TIMEOUT_S)
    else:  # the frame was done before the kill: the next frame finds a dead worker, no frame is lost
        proc.wait_log(rf"refinement worker {pid} died while idle", STATUS_TIMEOUT_S)
    last = next_stamp(frames)
    refine(ros, frame_msgs(frames[0]), last)  # the respawned worker refines the next frame
    # and the pipeline's lifetime counts go on from the dead worker's (WorkerTotals), not from 0
    node = harness.wait(lambda: harness.frame_diagnostics(last), STATUS_TIMEOUT_S, "its diagnostics")[0]["values"]
    assert int(node["frames_ok"]) >= ok_before + 1, (ok_before, node["frames_ok"])


@pytest.mark.ros
@pytest.mark.slow
def test_qos_mismatch_is_logged_with_topic_and_policy(ros):
    harness, proc = ros
    from sensor_msgs.msg import CameraInfo

    from spore_ros.node.qos import make_qos

    # a best-effort publisher cannot serve a reliable subscription (the fixture's camera_info: the default,
    # best effort, accepts both)
    pub = harness.node.create_publisher(CameraInfo, "camera_info", make_qos("best_effort", 5))
    try:
        proc.wait_log(r"incompatible QoS on input 'camera_info'.*RELIABILITY", 30)
        vals = harness.wait_counter("frames_in", 0, 1)
        harness.wait(
            lambda: "qos_incompatible.camera_info" in harness.node_values(),
            STATUS_TIMEOUT_S,
            "qos_incompatible on /diagnostics",
        )
    finally:
        harness.node.destroy_publisher(pub)
    assert vals


@pytest.mark.ros
@pytest.mark.slow
def test_watchdog_names_silent_inputs(ros):
    _, proc = ros
    # nothing has been published for a while: the watchdog (timeout 2 s here) names the inputs, but not
    # camera_info, which with sync.camera_info: latest may be published once (latched) and never again
    m = proc.wait_log(
        r"inputs without messages: .*'/depth' silent for [0-9.]+ s since the last one: "
        r"(\d+) publisher\(s\)[^\n]*",
        30,
    )
    assert int(m.group(1)) >= 1 and "/camera_info" not in m.group(0)


@pytest.mark.ros
@pytest.mark.slow
def test_looped_replay_resets_and_keeps_refining(ros, frames):
    harness, _ = ros
    bf = frames[0]
    refine(ros, frame_msgs(bf), next_stamp(frames))
    resets = harness.counter("sync_resets")
    loop = [bf.stamp_ns + k * 100_000_000 for k in range(3)]  # the bag's first stamp again, far behind: a run
    n = sum(stamp_ns(m) == loop[-1] for m in harness.poses)
    for t in loop:
        harness.publish(set_stamp(frame_msgs(bf), t))
    harness.wait(
        lambda: sum(stamp_ns(m) == loop[-1] for m in harness.poses) > n,
        RESULT_TIMEOUT_S,
        "the looped frames refined again",
    )
    harness.wait(lambda: harness.counter("sync_resets") >= resets + 1, STATUS_TIMEOUT_S, "the reset counted")


@pytest.mark.ros
@pytest.mark.slow
def test_a_dynamic_parameter_set_at_run_time_takes_effect_on_the_next_frame_the_others_are_refused(ros, frames):
    """From this process, as ``ros2 param set`` does (the SetParameters service), on the running node with its
    worker process: limits.min_mask_pixels huge -> the next frame's objects pass through flagged; out of range,
    read-only and unknown names refused, each reason naming the parameter (and the range, the nearest name)."""
    harness, proc = ros
    [ok] = harness.set_parameters(NODE_NAME, {"limits.min_mask_pixels": 1 << 24})
    assert ok.successful, ok.reason
    try:
        stamp = next_stamp(frames)
        refine(ros, frame_msgs(frames[0]), stamp)
        objects = harness.wait(lambda: harness.frame_diagnostics(stamp), STATUS_TIMEOUT_S, "diagnostics")[1:]
        assert objects and all(o["values"]["refined"] == "false" for o in objects), objects
        assert all("min_mask_pixels" in o["values"]["note"] for o in objects), objects
        bad = {"limits.min_init_in_mask": 2.0, "refiner.backend": "init", "limits.min_mask_pixel": 5}
        ranged, read_only, unknown = harness.set_parameters(NODE_NAME, bad)
        assert not ranged.successful and "limits.min_init_in_mask" in ranged.reason and "Max: 1.0" in ranged.reason
        assert not read_only.successful and read_only.reason == "read-only: restart the node to change refiner.backend"
        assert not unknown.successful and "did you mean limits.min_mask_pixels?" in unknown.reason, unknown.reason
    finally:
        [back] = harness.set_parameters(NODE_NAME, {"limits.min_mask_pixels": 50})
    assert back.successful, back.reason
    stamp = next_stamp(frames)
    refine(ros, frame_msgs(frames[0]), stamp)
    objects = harness.wait(lambda: harness.frame_diagnostics(stamp), STATUS_TIMEOUT_S, "diagnostics")[1:]
    assert any(o["values"]["refined"] == "true" for o in objects), objects
    assert "parameters set: limits.min_mask_pixels=16777216" in proc.log()


def test_config_file_matches_parameter_table():
    """config/refiner.yaml (loaded by default) holds exactly the declared parameters, at their defaults."""
    doc = yaml.safe_load((ROOT / "config" / "refiner.yaml").read_text())
    flat = {}

    def walk(prefix, d):
        for k, v in d.items():
            walk(f"{prefix}{k}.", v) if isinstance(v, dict) else flat.__setitem__(prefix + k, v)

    walk("", doc["/**"]["ros__parameters"])
    assert flat == {s.name: s.default for s in PARAM_SPECS}
    params_from_values(flat)  # and they validate


@pytest.mark.parametrize(
    "values,match",
    [
        ({"refiner.backend": "magic"}, "refiner.backend"),
        ({"sync.queue_max_messages": 0}, r"sync.queue_max_messages must be in \[1"),
        ({"sync.queue_size": 5}, "sync.queue_size was replaced by sync.queue_s"),
        ({"sync.max_future_s": -1.0}, "sync.max_future_s"),
        ({"sync.slop_s": "fast"}, "sync.slop_s must be float"),
        ({"sync.slop_s": 0.5, "sync.reset_backwards_s": 0.1}, "reset_backwards_s"),
        ({"qos.depth.reliability": "sometimes"}, "qos.depth.reliability"),
        ({"sync.camera_info": "sometimes"}, "sync.camera_info"),
        ({"sync.max_input_age_s": -1.0}, "sync.max_input_age_s"),
        ({"objects.registry": " "}, "objects.registry"),
        ({"no.such": 1}, "unknown parameter"),
    ],
)
def test_bad_parameters_are_rejected_with_the_name(values, match):
    with pytest.raises(ValueError, match=match):
        params_from_values(values)


@pytest.mark.ros
@pytest.mark.slow
def test_defaults_take_reliable_and_best_effort_publishers_drop_stale_inputs_and_reset_on_a_loop(tmp_path, frames):
    """The node at its defaults (but backend ``init`` and ``refiner.worker: thread``, the same code path as the
    process worker with the pipeline in the node): best-effort subscriptions (REP 2003) hear reliable and
    best-effort publishers, camera_info is the latest per frame_id, inputs older than 5 s are dropped and counted,
    and a looped stream (stamps 3 s back, a run of backwards stamps) resets the synchroniser and the pipeline."""
    from spore_ros.node.qos import make_qos

    domain = pick_domain_id()
    harness = Harness(domain)
    proc = RefinerProcess(
        tmp_path / "defaults.log",
        ros_env(domain),
        ["-p", "refiner.backend:=init", "-p", "refiner.worker:=thread", "-p", "diagnostics.period_s:=0.2"],
    )
    best_effort = {
        r: harness.node.create_publisher(type(m), r, make_qos("best_effort", 5))
        for r, m in frame_msgs(frames[0]).items()
        if r in harness.pubs
    }
    detections: list = []  # vision_msgs is built into the venv by make install (or a ROS install's)
    harness.node.create_subscription(
        RCLPY_TYPES.cls(OPTIONAL_OUTPUTS[TOPIC_DETECTIONS]), TOPIC_DETECTIONS, harness._rec(detections), 10
    )
    try:
        proc.wait_log(r"\(worker: thread\)", 90)
        harness.wait_connected(30)

        def best_effort_frame(t: int) -> None:  # sensor data
            msgs = set_stamp(frame_msgs(frames[1]), t)
            for r, pub in best_effort.items():
                pub.publish(msgs[r])

        def reliable_frame(t: int, roles: tuple[str, ...] = ()) -> None:
            harness.publish(set_stamp(frame_msgs(frames[0]), t), roles or tuple(harness.pubs))

        publish_until(harness, reliable_frame, "the reliable frame")
        publish_until(harness, best_effort_frame, "the best-effort frame")
        last = publish_until(
            harness, lambda t: reliable_frame(t, ("depth", "masks", "initial_poses")), "the frame without camera_info"
        )  # camera_info: the latest one

        # the loop, right after: three frames backwards by more than reset_backwards_s (1 s), yet not stale (under
        # 5 s old); one alone would be rejected out of order
        for k in range(2):
            harness.publish(set_stamp(frame_msgs(frames[0]), last - 3_000_000_000 + k * 100_000_000))
        refine((harness, proc), frame_msgs(frames[0]), last - 2_800_000_000)

        harness.publish(frame_msgs(frames[0]))  # the bag's 2023 stamps: stale on arrival
        vals = harness.wait_counter("rejected.stale", 1, STATUS_TIMEOUT_S)
        harness.wait(
            lambda: int(harness.node_values().get("lost.masks.stale", 0)) >= 1, STATUS_TIMEOUT_S, "lost.masks.stale"
        )
        assert vals["last_rejection.reason"] == "stale" and "sync.max_input_age_s" in vals["last_rejection.detail"]
        vals = harness.wait(
            lambda: (v := harness.node_values()) and int(v["frames_refined"]) >= 4 and v,
            STATUS_TIMEOUT_S,
            "four frames counted",
        )
        assert vals["worker"] == "thread" and int(vals["worker_pid"]) == proc.proc.pid
        assert int(vals["worker_starts"]) == 0 and int(vals["sync_resets"]) >= 1
        assert int(vals["frames_in"]) == int(vals["frames_refined"]) + int(vals["frames_rejected"])
        assert not any(k.startswith("qos_incompatible.") for k in vals)
        assert float(vals["stamp_latency_ms_p50"]) < 5000.0
        assert harness.poses_at(frames[0].stamp_ns) is None  # the stale frame published nothing
        det, poses = harness.wait(
            lambda: next(((d, p) for d in detections for p in harness.poses if stamp_ns(d) == stamp_ns(p)), None),
            RESULT_TIMEOUT_S,
            "refined_detections of a refined frame",
        )
        assert len(det.detections) == len(poses.poses) > 0 and det.header == poses.header
    finally:
        harness.close()
        code = proc.stop()
    log = proc.log()
    assert code == 0 and "Traceback" not in log, log
    assert "/refined_detections" in log and "not publishing refined_detections" not in log
    assert "camera_info latest" in log and "QoS depth auto (" in log and "Fast DDS" in log


def _params_file(tmp_path, text: str):
    path = tmp_path / "params.yaml"
    path.write_text("/**:\n  ros__parameters:\n" + text)
    return path


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.parametrize(
    "case",
    [
        "typo in a params file",
        "wrong-typed -p over the default file",
        "wrong-typed value in a params file",
        "two errors in a params file",
    ],
)
def test_unknown_or_wrong_typed_parameters_stop_the_node_naming_them(tmp_path, case):
    if case == "typo in a params file":
        args, names = ["--params-file", str(_params_file(tmp_path, "    sync:\n      slop_sec: 0.1\n"))], ["slop_sec"]
    elif case == "wrong-typed -p over the default file":  # rcl alone drops this -p without a word
        args, names = ["-p", "sync.slop_s:=fast"], ["sync.slop_s"]
    elif case == "wrong-typed value in a params file":
        args, names = (
            ["--params-file", str(_params_file(tmp_path, "    limits:\n      max_objects: many\n"))],
            ["limits.max_objects"],
        )
    else:  # an unknown name and a value out of range: one error names both
        text = "    sync:\n      slop_sec: 0.1\n    limits:\n      max_objects: 0\n"
        args, names = ["--params-file", str(_params_file(tmp_path, text))], ["sync.slop_sec", "limits.max_objects"]
    res = run_refiner(ros_env(pick_domain_id()), ["-p", "refiner.backend:=init", *args])
    assert res.returncode == 2, res.stdout + res.stderr
    assert all(name in res.stderr for name in names) and "cannot start" in res.stderr, res.stderr
    assert "Traceback" not in res.stderr and "undeclared" not in res.stderr


@pytest.mark.parametrize(
    "given,problem",
    [
        ({"sync.slop_sec": 0.1}, "unknown parameter sync.slop_sec (did you mean sync.slop_s?)"),
        ({"sync.slop_s": "fast"}, "parameter sync.slop_s must be float, got str 'fast'"),
        ({"outputs.plane": 1}, "parameter outputs.plane must be bool"),
        ({"sync.queue_max_messages": 2.5}, "parameter sync.queue_max_messages must be int"),
        ({"sync.queue_size": 5}, "parameter sync.queue_size was replaced by sync.queue_s"),
    ],
)
def test_check_given_names_unknown_and_wrong_typed_parameters(given, problem):
    from spore_ros.params import check_given

    values, problems = check_given(given)
    assert values == {} and len(problems) == 1 and problem in problems[0]


def test_check_given_allows_ros_standard_names_and_ints_for_floats():
    from spore_ros.params import check_given, command_line_problems

    values, problems = check_given(
        {
            "use_sim_time": True,
            "qos_overrides./depth.subscription.depth": 3,
            "sync.slop_s": 1,
            "sync.camera_info": "stamp",
        }
    )
    assert problems == [] and values == {"sync.slop_s": 1.0, "sync.camera_info": "stamp"}
    assert isinstance(values["sync.slop_s"], float)
    argv = [
        "refiner",
        "--ros-args",
        "-p",
        "sync.slop_s:=1e-2",
        "-p",
        "other_node:bogus:=1",
        "-p",
        "spore_refiner:limits.max_objects:=many",
        "--",
        "-p",
        "not.ros:=1",
    ]
    assert command_line_problems(argv) == ["-p parameter limits.max_objects must be int, got str 'many'"]
