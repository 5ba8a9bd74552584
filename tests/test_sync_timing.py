"""The synchroniser in time: queues that span seconds of stamps (a detector a few frames late still finds its depth
frame), the automatic slop from the measured depth period, and the one stamp rule (a single frame far back is
rejected, never published; a stamp far in the future is dropped on arrival). No ROS: stamps are fed, sets read."""

from __future__ import annotations

import random
from types import SimpleNamespace

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from msg_bridge.contract import CAMERA_INFO, DEPTH, INITIAL_POSES, MASKS
from spore_core.refiner_api import RejectReason
from spore_ros.node.approx_sync import AUTO_SLOP_MAX_NS, ApproximateTimeSync
from spore_ros.node.counters import NodeCounters, arrival_problem, depth_rejection
from spore_ros.node.stamp_period import DEFAULT_PERIOD_NS, StampPeriod
from spore_ros.node.static_sync import make_input_sync
from spore_ros.params import params_from_values

MS = 1_000_000
PERIOD_30HZ = 1_000_000_000 // 30


def _msg(name: str, stamp_ns: int) -> SimpleNamespace:
    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    return SimpleNamespace(
        name=name, header=SimpleNamespace(stamp=SimpleNamespace(sec=sec, nanosec=nanosec), frame_id="cam")
    )


def _late_detector(n: int, delays_ms: list[float], period: int = PERIOD_30HZ) -> list[tuple[float, int, int]]:
    """(arrival s, input, stamp) of ``n`` frames: depth on time, masks and initial_poses ``delays_ms[k]`` later, in
    frame order (one detector publishes them one after the other)."""
    events, due = [], 0.0
    for k in range(n):
        stamp = 10**12 + k * period
        t = k * period * 1e-9
        due = max(due, t + delays_ms[k] * 1e-3)
        events += [(t, DEPTH, stamp), (due, MASKS, stamp), (due + 1e-4, INITIAL_POSES, stamp)]
    return sorted(events)


def _node_sync(values: dict | None = None):
    """The node's synchroniser at its parameters (defaults unless ``values``), with what it emitted and discarded."""
    got, lost = [], []
    sync = make_input_sync(
        params_from_values(values or {}),
        4,
        CAMERA_INFO,
        DEPTH,
        callback=lambda *m: got.append(m),
        on_discard=lambda i, m, why, missing: lost.append((i, m.name, why)),
    )
    sync.add(CAMERA_INFO, 0, _msg("info", 0))
    return sync, got, lost


def _unmatched_share(delays_ms: list[float], values: dict | None = None) -> float:
    sync, got, _ = _node_sync(values)
    for _, i, stamp in _late_detector(len(delays_ms), delays_ms):
        sync.add(i, stamp, _msg(f"{i}:{stamp}", stamp))
    assert all(len({m.header.stamp.nanosec for m in s if m.name != "info"}) == 1 for s in got)  # whole frames
    assert [s[DEPTH].name for s in got] == sorted(s[DEPTH].name for s in got)  # in order
    return 1.0 - len(got) / len(delays_ms)


def test_detections_100_to_300_ms_late_at_30_hz_match_at_the_default_parameters():
    rng = random.Random(0)
    delays = [rng.uniform(100, 300) for _ in range(300)]
    assert _unmatched_share(delays) <= 0.05
    # a queue of 5 messages (167 ms at 30 Hz), the old default, loses most of them: the test can fail
    assert _unmatched_share(delays, {"sync.queue_max_messages": 5}) > 0.5


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), lo=st.floats(0, 400), spread=st.floats(0, 100))
def test_detections_up_to_500_ms_late_match_at_the_default_parameters(seed, lo, spread):
    rng = random.Random(seed)
    delays = [rng.uniform(lo, lo + spread) for _ in range(60)]
    assert _unmatched_share(delays) <= 0.05


def test_queues_span_seconds_of_stamps_and_a_message_cap():
    lost: list[tuple[int, str, str]] = []
    sync = ApproximateTimeSync(
        2, queue_ns=100, max_messages=3, slop_ns=0, on_discard=lambda i, m, why, _: lost.append((i, m, why))
    )
    for t in (0, 50, 100):  # 100 ns of stamps: all three stay
        sync.add(0, t, f"d{t}")
    assert sync.pending() == [3, 0] and lost == []
    sync.add(0, 151, "d151")  # 0 and 50 are more than 100 ns before it
    assert sync.pending() == [2, 0] and lost == [(0, "d0", "overflow"), (0, "d50", "overflow")]
    for t in (160, 170):  # four within 100 ns, cap 3: the one that arrived first leaves
        sync.add(0, t, f"d{t}")
    assert sync.pending() == [3, 0] and lost[-1] == (0, "d100", "overflow")
    assert sync.add(1, 151, "m151") == ("d151", "m151")  # what stayed still matches
    assert sync.stats().dropped == [3, 0] and sync.pending() == [2, 0]


def test_automatic_slop_is_half_the_measured_depth_period_at_most_50_ms():
    sync = ApproximateTimeSync(2, slop_ns=None, period_input=0)
    assert sync.slop_ns == DEFAULT_PERIOD_NS // 2  # 30 Hz until measured
    for k in range(20):  # 60 Hz depth
        sync.add(0, k * 16_666_667, k)
    assert sync.slop_ns == 16_666_667 // 2
    slow = ApproximateTimeSync(2, slop_ns=None)
    for k in range(5):  # 5 Hz: half the period would be 100 ms
        slow.add(0, k * 200 * MS, k)
    assert slow.slop_ns == AUTO_SLOP_MAX_NS
    assert ApproximateTimeSync(2, slop_ns=7).slop_ns == 7  # an explicit slop stays


def test_a_late_mask_pairs_with_its_own_frame_not_the_next_one_at_the_default_slop():
    """Depth k lost (never sent): its mask, within a 50 ms slop of depth k+1 at 30 Hz, would be refined on the wrong
    frame; the automatic slop (16.7 ms) leaves it unmatched and depth k+1 waits for its own."""
    for values, wrong in (({"sync.slop_s": 0.05}, True), ({}, False)):
        sync, got, _ = _node_sync(values)
        for k in range(10):
            sync.add(DEPTH, k * PERIOD_30HZ, _msg(f"d{k}", k * PERIOD_30HZ))
            for i in (MASKS, INITIAL_POSES):
                sync.add(i, k * PERIOD_30HZ, _msg(f"{i}{k}", k * PERIOD_30HZ))
        sync.add(DEPTH, 11 * PERIOD_30HZ, _msg("d11", 11 * PERIOD_30HZ))  # depth 10 never came
        for i in (MASKS, INITIAL_POSES):
            sync.add(i, 10 * PERIOD_30HZ, _msg(f"{i}10", 10 * PERIOD_30HZ))
        assert (got[-1][DEPTH].name == "d11") == wrong, values


def test_stamp_period_ignores_steps_back_and_a_skipped_frame():
    p = StampPeriod()
    assert p.period_ns() == DEFAULT_PERIOD_NS
    for t in (0, 10, 20, 40, 50, 5, 60, 70):  # 20 -> 40 a skipped frame, 5 a stamp back
        p.add(t)
    assert p.period_ns() == 10


def test_a_single_frame_1_5_s_back_is_rejected_out_of_order_and_never_emitted():
    sync, got, lost = _node_sync()
    t = 100 * 10**9
    frames = [t, t - 1_500_000_000, t + PERIOD_30HZ, t + 2 * PERIOD_30HZ]
    for stamp in frames:
        for i in (DEPTH, MASKS, INITIAL_POSES):
            sync.add(i, stamp, _msg(f"{i}:{stamp}", stamp))
    assert [s[DEPTH].name for s in got] == [f"{DEPTH}:{s}" for s in (t, t + PERIOD_30HZ, t + 2 * PERIOD_30HZ)]
    assert sync.stats().resets == 0
    assert (DEPTH, f"{DEPTH}:{t - 1_500_000_000}", "out_of_order") in lost
    reason, _ = depth_rejection("out_of_order", (), t - 1_500_000_000, 0.0167)
    assert reason == RejectReason.STAMP_OUT_OF_ORDER
    # three frames back are a clock that jumped (a looped bag): a reset, the run's frames matched afresh
    for k in range(3):
        for i in (DEPTH, MASKS, INITIAL_POSES):
            sync.add(i, k * PERIOD_30HZ, _msg(f"loop{k}", k * PERIOD_30HZ))
    assert sync.stats().resets == 1 and got[-1][DEPTH].name == "loop2"


def test_a_stamp_beyond_max_future_s_is_dropped_on_arrival_and_kept_out_of_the_latency():
    depth = _msg("d", 0)
    assert arrival_problem(DEPTH, depth, -2.0, 0.0, 10**6, max_future_s=1.0)[0] == RejectReason.FUTURE_STAMP
    assert arrival_problem(MASKS, depth, -2.0, 0.0, 10**6, max_future_s=1.0)[0] == RejectReason.FUTURE_STAMP
    assert arrival_problem(CAMERA_INFO, depth, -0.5, 0.0, 10**6, max_future_s=1.0) is None  # clocks a little apart
    assert arrival_problem(CAMERA_INFO, depth, -200.0, 0.0, 10**6, max_future_s=0.0) is None  # 0 = no limit
    assert "sync.max_future_s" in arrival_problem(DEPTH, depth, -91.0, 0.0, 10**6, max_future_s=1.0)[1]
    c = NodeCounters()
    c.received(DEPTH)
    c.rejected(RejectReason.FUTURE_STAMP, "ahead", 0)  # what the node does with it: no published() call
    c.received(DEPTH)
    c.refined(1.0, 1.0)
    c.published(40.0)
    _, _, values = c.summary(SimpleNamespace(matched=1, resets=0, dropped=[0, 0, 0, 0]), {}, [])
    assert values["stamp_latency_ms_p50"] == "40.0" and values["rejected.future_stamp"] == 1


def test_retired_queue_size_names_its_replacement():
    with pytest.raises(ValueError, match=r"sync.queue_size was replaced by sync.queue_s .* sync.queue_max_messages"):
        params_from_values({"sync.queue_size": 5})
    with pytest.raises(ValueError, match="sync.queue_s .* must be >= sync.slop_s"):
        params_from_values({"sync.queue_s": 0.01, "sync.slop_s": 0.05})
