"""The node's bookkeeping without ROS: every frame in is refined or rejected with a reason, the node status
(level, message, values) that /diagnostics carries, the input rate, and the reasons of lost depth images."""

from __future__ import annotations

import threading

import pytest

from msg_bridge.contract import CAMERA_INFO, DEPTH, INITIAL_POSES, INPUTS, MASKS
from msg_bridge.diagnostics import ERROR, OK, WARN, diagnostics_to_dicts, node_status
from msg_bridge.types import rosbags_types
from spore_ros.node.approx_sync import SyncStats
from spore_ros.node.counters import (
    LAST_REJECTION_TTL_S,
    LATENCY_WINDOW_S,
    MAX_DETAIL_CHARS,
    NodeCounters,
    WorkerTotals,
    bounded,
    depth_rejection,
    merge_node_values,
    percentile,
)

NAMES = tuple(INPUTS)


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _stats(**kw) -> SyncStats:
    return SyncStats(
        matched=kw.get("matched", 0),
        dropped=kw.get("dropped", [0] * len(NAMES)),
        duplicates=[0] * len(NAMES),
        out_of_order=[0] * len(NAMES),
        resets=kw.get("resets", 0),
    )


def _summary(c: NodeCounters, **kw):
    return c.summary(kw.pop("sync", _stats()), kw.pop("incidents", {}), kw.pop("silent", []), **kw)


def test_every_frame_in_is_refined_or_rejected_with_a_reason():
    c = NodeCounters(NAMES, worker="process")
    for _ in range(7):
        c.received(DEPTH)
        c.received(CAMERA_INFO)
    c.received(MASKS)
    for ms in (10.0, 30.0):
        c.refined(refine_ms=ms, latency_ms=ms + 5, worker_ms=ms + 2)
    c.rejected("replaced", "newer frame", 1)
    c.rejected("replaced", "newer frame", 2)
    c.rejected("bad_encoding", "rgb8", 3)
    c.rejected("worker_died", "killed", 4)
    c.rejected("stamp_reset", "looped", 5)
    level, message, v = _summary(c, worker_starts=3, worker_pid=4242)
    assert v["frames_in"] == 7 and v["frames_refined"] == 2 and v["frames_rejected"] == 5
    assert v["frames_in"] == v["frames_refined"] + v["frames_rejected"]
    assert v["frames_rejected"] == sum(n for k, n in v.items() if k.startswith("rejected."))
    assert v["frames_replaced"] == v["rejected.replaced"] == 2
    assert v["rejected.bad_encoding"] == v["rejected.worker_died"] == v["rejected.stamp_reset"] == 1
    assert (v["received.depth"], v["received.camera_info"], v["received.masks"], v["received.initial_poses"]) == (
        7,
        7,
        1,
        0,
    )
    assert v["refine_ms_mean"] == "20.0" and v["latency_ms_mean"] == "25.0" and v["latency_ms_last"] == "35.0"
    assert v["worker_ms_mean"] == "22.0"  # the worker's whole time per frame, outputs included
    assert (v["worker"], v["worker_starts"], v["worker_pid"]) == ("process", 3, 4242)
    # the last rejection is reported in full and makes the status a warning
    assert (v["last_rejection.reason"], v["last_rejection.detail"], v["last_rejection.stamp_ns"]) == (
        "stamp_reset",
        "looped",
        5,
    )
    assert (level, message) == (WARN, "last frame rejected: stamp_reset")


def test_status_keys_and_levels():
    c = NodeCounters(NAMES, worker="thread")
    level, message, v = _summary(c, sync=_stats(matched=4, resets=1, dropped=[1, 0, 2, 0]))
    assert (level, message) == (OK, "running")
    expected = [
        "frames_in",
        "frames_refined",
        "frames_rejected",
        "frames_replaced",
        "input_rate_hz",
        "latency_ms_mean",
        "latency_ms_last",
        "refine_ms_mean",
        "worker_ms_mean",
        "stamp_latency_ms_p50",
        "stamp_latency_ms_p99",
        "frames_late",
        "sync_matched",
        "sync_resets",
        "worker",
        "worker_starts",
        "worker_pid",
        "worker_deaths",
        "frames_without_depth",
    ]
    expected += [f"received.{n}" for n in NAMES] + [f"dropped.{n}" for n in NAMES] + ["silent_inputs", "short_inputs"]
    assert list(v) == expected  # the order /diagnostics shows them in
    assert (v["sync_matched"], v["sync_resets"], v["dropped.depth"], v["dropped.masks"]) == (4, 1, 1, 2)
    assert v["latency_ms_last"] == "" and v["input_rate_hz"] == "0.00" and v["worker"] == "thread"
    # only "replaced" keeps the status OK: the node is just busy
    c.rejected("replaced", "newer", 1)
    assert _summary(c)[:2] == (OK, "running")
    # silent inputs warn; incompatible QoS is an error and wins over everything else
    level, message, v = _summary(c, silent=["masks", "camera_info"])
    assert (level, message, v["silent_inputs"]) == (WARN, "no input on camera_info, masks", "camera_info,masks")
    level, message, v = _summary(c, silent=["masks"], incidents={"depth": (2, "RELIABILITY")})
    assert (level, message) == (ERROR, "incompatible QoS on depth")
    assert v["qos_incompatible.depth"] == "2 (RELIABILITY)"


def test_input_rate_over_the_last_five_seconds():
    clock = FakeClock()
    c = NodeCounters(NAMES, clock=clock)
    c.received(DEPTH)
    assert c.input_rate_hz() == 0.0  # one arrival is no rate
    for _ in range(10):  # 10 Hz for one second
        clock.t += 0.1
        c.received(DEPTH)
    assert c.input_rate_hz() == pytest.approx(10.0)
    assert _summary(c)[2]["input_rate_hz"] == "10.00"
    c.received(CAMERA_INFO)  # other inputs are no frames
    assert c.input_rate_hz() == pytest.approx(10.0) and c.frames_in == 11
    clock.t += 4.5  # only the arrivals of the last 5 s count: 0.5 s of them, 6 arrivals
    assert c.input_rate_hz() == pytest.approx(10.0)
    clock.t += 10.0
    assert c.input_rate_hz() == 0.0


def test_lost_inputs_and_frames_without_depth():
    c = NodeCounters(NAMES)
    c.lost(INITIAL_POSES, "overflow", (DEPTH,))  # its depth image never came: a frame the node never saw
    c.lost(INITIAL_POSES, "duplicate", (DEPTH,))  # a duplicate is no extra frame
    c.lost(INITIAL_POSES, "passed_over", (CAMERA_INFO,))  # depth was there
    c.lost(MASKS, "overflow", (DEPTH,))  # one per frame is counted on initial_poses only
    v = _summary(c)[2]
    assert v["frames_without_depth"] == 1
    assert (
        v["lost.initial_poses.overflow"],
        v["lost.initial_poses.duplicate"],
        v["lost.initial_poses.passed_over"],
        v["lost.masks.overflow"],
    ) == (1, 1, 1, 1)
    assert v["frames_in"] == 0 and v["frames_rejected"] == 0  # lost non-depth inputs are no frames
    c.worker_died()
    c.worker_died()
    assert _summary(c)[2]["worker_deaths"] == 2


@pytest.mark.parametrize(
    "why,missing,reason,needle",
    [
        ("out_of_order", (), "stamp_out_of_order", "not newer"),
        ("duplicate", (), "duplicate_stamp", "replaced the first"),
        ("reset", (CAMERA_INFO,), "stamp_reset", "jumped backwards"),
        ("overflow", (CAMERA_INFO, MASKS), "missing_camera_info", "no camera_info within 0.05 s"),
        ("overflow", (MASKS, INITIAL_POSES), "unsynchronised", "missing: masks, initial_poses"),
        ("passed_over", (), "unsynchronised", "none (a better match won)"),
    ],
)
def test_depth_rejection_reasons(why, missing, reason, needle):
    got, detail = depth_rejection(why, missing, 123, 0.05)
    assert got == reason and needle in detail


def test_a_depth_without_any_camera_info_for_its_frame_id_is_missing_camera_info():
    reason, detail = depth_rejection("no_static", (CAMERA_INFO,), 123, 0.05, frame_id="cam_optical")
    assert reason == "missing_camera_info" and "'cam_optical'" in detail and "latest" in detail


def test_stamp_latency_percentiles_over_a_window():
    clock = FakeClock()
    c = NodeCounters(NAMES, clock=clock)
    assert (_summary(c)[2]["stamp_latency_ms_p50"], _summary(c)[2]["stamp_latency_ms_p99"]) == ("", "")
    for ms in range(1, 101):  # 1 .. 100 ms
        c.published(float(ms))
    v = _summary(c)[2]
    assert (v["stamp_latency_ms_p50"], v["stamp_latency_ms_p99"]) == ("51.0", "99.0")
    clock.t += LATENCY_WINDOW_S + 1  # a quiet stretch: old frames leave the window
    c.published(3000.0)  # one stall
    v = _summary(c)[2]
    assert v["stamp_latency_ms_p50"] == v["stamp_latency_ms_p99"] == "3000.0"
    assert percentile([], 50) != percentile([], 50)  # NaN


def test_stale_inputs_are_counted_per_input_and_as_rejected_frames():
    c = NodeCounters(NAMES)
    c.received(DEPTH)
    c.rejected("stale", "depth stamp 1 ns is 3e+08 s old on arrival", 1)
    c.received(MASKS)
    c.lost(MASKS, "stale", ())
    c.received(INITIAL_POSES)
    c.lost(INITIAL_POSES, "stale", ())  # no missing depth named: not a frame whose depth never came
    v = _summary(c)[2]
    assert v["rejected.stale"] == 1 and v["lost.masks.stale"] == 1 and v["lost.initial_poses.stale"] == 1
    assert v["frames_in"] == v["frames_rejected"] == 1 and v["frames_without_depth"] == 0


def test_rejection_detail_is_bounded_and_leaves_the_status_after_a_while():
    clock = FakeClock()
    c = NodeCounters(NAMES, clock=clock)
    huge = "ids " + ", ".join(str(i) for i in range(1_000_000))  # what a mask of a million labels could make
    c.received(DEPTH)
    c.rejected("too_many_objects", huge, 7)
    level, message, v = _summary(c)
    assert len(v["last_rejection.detail"]) <= MAX_DETAIL_CHARS and v["last_rejection.detail"].startswith("ids 0, 1")
    assert f"({len(huge)} chars)" in v["last_rejection.detail"]
    assert (level, message) == (WARN, "last frame rejected: too_many_objects")
    clock.t += LAST_REJECTION_TTL_S + 0.1  # not re-published for ever: the counters stay, the detail goes
    level, message, v = _summary(c)
    assert not any(k.startswith("last_rejection.") for k in v) and v["rejected.too_many_objects"] == 1
    assert (level, message) == (OK, "running")
    assert bounded("short") == "short" and len(bounded("x" * 1000, 50)) == 50


def test_late_frames_are_counted():
    c = NodeCounters(NAMES, worker="thread")
    c.late()
    assert _summary(c)[2]["frames_late"] == 1


def test_counters_are_thread_safe():
    c = NodeCounters(NAMES)

    def work() -> None:
        for _ in range(2000):
            c.received(DEPTH)
            c.rejected("replaced", "", 0)

    threads = [threading.Thread(target=work) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    v = _summary(c)[2]
    assert v["frames_in"] == v["frames_rejected"] == v["received.depth"] == 8000


def test_merge_node_values_overrides_the_pipelines_counts():
    types = rosbags_types()
    pipeline_status = node_status(types, "spore_refiner", OK, "refined", {"frames_in": 3, "objects": 2})
    other = node_status(types, "other", OK, "", {"frames_in": 1})
    msg = types.new("diagnostic_msgs/msg/DiagnosticArray", status=[pipeline_status, other])
    c = NodeCounters(NAMES)
    for _ in range(5):
        c.received(DEPTH)
    merge_node_values(msg, "spore_refiner", _summary(c)[2], types)
    mine, theirs = diagnostics_to_dicts(msg)
    assert mine["values"]["frames_in"] == "5" and mine["values"]["objects"] == "2"  # the node's count wins
    assert [kv.key for kv in msg.status[0].values].count("frames_in") == 1
    assert "silent_inputs" in mine["values"] and theirs["values"] == {"frames_in": "1"}


def test_the_pipelines_lifetime_counts_go_on_over_worker_respawns():
    """A respawned worker's pipeline counts from 0 again; the node adds the earlier workers' last counts to its
    lifetime values (frames_ok, warnings.*, track.losses, ...), also to those the new worker has not counted yet,
    and leaves the per-frame ones (track.tracking)."""
    types = rosbags_types()

    def frame_status(**values):
        return types.new(
            "diagnostic_msgs/msg/DiagnosticArray",
            status=[
                node_status(types, "spore_refiner", OK, "", {k.replace("__", "."): v for k, v in values.items()}),
                node_status(types, "spore_refiner/object_3", OK, "", {"frames_ok": 9}),
            ],
        )

    totals = WorkerTotals()
    seen = []
    for start, values in (
        (1, dict(frames_ok=4, warnings__init_outside_mask=2, track__losses=1, track__tracking=5)),
        (1, dict(frames_ok=5, warnings__init_outside_mask=2, track__losses=1, track__tracking=5)),
        (2, dict(frames_ok=1, track__losses=0, track__tracking=3)),  # respawned
        (2, dict(frames_ok=2, warnings__init_outside_mask=1, track__losses=1, track__tracking=4)),
        (3, dict(frames_ok=1, track__tracking=0)),
    ):  # and again
        msg = frame_status(**values)
        totals.add_earlier(msg, "spore_refiner", start, types)
        mine, obj = diagnostics_to_dicts(msg)
        assert obj["values"] == {"frames_ok": "9"}  # only the node status
        seen.append({k: int(v) for k, v in mine["values"].items()})
    assert [v["frames_ok"] for v in seen] == [4, 5, 6, 7, 8]
    assert [v["warnings.init_outside_mask"] for v in seen] == [2, 2, 2, 3, 3]  # kept while the new one has none
    assert [v["track.losses"] for v in seen[:4]] == [1, 1, 1, 2]
    assert [v["track.tracking"] for v in seen] == [5, 5, 3, 4, 0]
