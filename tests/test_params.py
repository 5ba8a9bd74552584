"""The parameter table as the one source: NodeParams made from it, every problem of a set of values named at once,
changes at run time judged (dynamic or read-only), and a change reaching the pipeline and the synchroniser between
two frames. No ROS graph (tests/test_node.py and tests/test_lifecycle.py run the node)."""

from __future__ import annotations

import os
from dataclasses import fields

import pytest
from ros_harness import INPUT_CLASSES, bag_frames, frame_msgs, set_stamp

from msg_bridge.contract import TOPIC_MARKERS, TOPIC_REFINED_POSES
from spore_ros.node.approx_sync import ApproximateTimeSync
from spore_ros.node.late_detections import LateDetections
from spore_ros.node.live_params import retune_sync
from spore_ros.node.static_sync import StaticInputSync
from spore_ros.node.worker import ThreadWorker, WorkerConfig
from spore_ros.param_specs import PARAM_SPECS
from spore_ros.params import NodeParams, change_problems, params_from_values, with_values

RESTART = "restart the node"


def test_node_params_are_the_table_and_take_its_defaults():
    simple = {s.field for s in PARAM_SPECS if s.field is not None}
    assert {f.name for f in fields(NodeParams)} == simple | {"qos", "tracking", "values"}
    p = params_from_values({"tracking.enabled": True})
    for s in PARAM_SPECS:
        assert p.values[s.name] == (True if s.name == "tracking.enabled" else s.default)
        if s.field is not None:
            assert getattr(p, s.field) == s.default, s.name  # tracking_iterations 0, polish 4: one default
        elif s.name.startswith("tracking.") and s.name not in ("tracking.enabled", "tracking.lost_statuses"):
            assert getattr(p.tracking, s.name.removeprefix("tracking.")) == s.default, s.name


def test_every_problem_of_a_set_of_values_is_named_at_once():
    with pytest.raises(ValueError) as err:
        params_from_values({"sync.slop_sec": 0.1, "limits.max_objects": 0, "outputs.tf": "all"})
    text = str(err.value)
    assert "unknown parameter sync.slop_sec (did you mean sync.slop_s?)" in text
    assert "limits.max_objects must be in [1, 4096], got 0" in text
    assert "outputs.tf must be one of ['refined', 'plausible', 'none'], got 'all'" in text


@pytest.mark.parametrize(
    "changes,live,problem",
    [
        ({"limits.min_mask_pixels": 500}, True, None),
        ({"outputs.marker_mode": "none", "sync.slop_s": 0.1}, True, None),
        ({"refiner.backend": "icp"}, True, "read-only: restart the node to change refiner.backend"),
        ({"refiner.backend": "icp"}, False, None),  # not running (a managed node, unconfigured): taken at configure
        ({"limits.min_mask_pixels": -1}, True, "limits.min_mask_pixels must be in [0, 16777216], got -1"),
        ({"outputs.marker_mode": "cubes"}, True, "outputs.marker_mode must be one of ['mesh', 'points', 'none']"),
        ({"sync.slop_s": 2.0}, True, "sync.reset_backwards_s (1.0) must be >= sync.slop_s (2.0)"),
        ({"sync.slop_s": 2.0}, True, "sync.queue_s (1.0) must be >= sync.slop_s (2.0)"),
        ({"tracking.lost_statuses": "wobbly"}, True, "tracking.lost_statuses: unknown status(es) ['wobbly']"),
        ({"limits.min_mask_pixel": 5}, True, "unknown parameter limits.min_mask_pixel (did you mean"),
        ({"use_sim_time": True}, True, None),  # rclpy's own
    ],
)
def test_a_change_at_run_time_is_judged_by_the_table(changes, live, problem):
    problems = change_problems(params_from_values({}).values, changes, live=live, restart=RESTART)
    assert (problems == []) if problem is None else any(problem in text for text in problems), problems


def test_a_dynamic_change_reaches_the_next_frame_of_the_thread_worker():
    """outputs.marker_mode none -> no markers; limits.min_mask_pixels huge -> every object passes through
    flagged tiny_mask; the worker's config (a respawn's) holds the new values too."""
    p = params_from_values({"refiner.backend": "init"})
    w = ThreadWorker(WorkerConfig.of(p, "spore_refiner"))
    w.start()
    stamp = 1_800_000_000_000_000_000

    def frame(t: int):
        msgs = set_stamp(frame_msgs(bag_frames()[0]), t)
        return w.process(tuple(msgs[name] for name in INPUT_CLASSES), 0)

    first = frame(stamp)
    assert first.ok and TOPIC_MARKERS in first.outputs
    changes = {"outputs.marker_mode": "none", "limits.min_mask_pixels": 1 << 24}
    w.set_params(with_values(p, changes), changes)
    second = frame(stamp + 1)
    assert second.ok and TOPIC_MARKERS not in second.outputs and TOPIC_REFINED_POSES in second.outputs
    notes = [kv.value for st in second.outputs["/diagnostics"].status[1:] for kv in st.values if kv.key == "note"]
    assert notes and all("min_mask_pixels" in n for n in notes), notes
    assert w.config.params.min_mask_pixels == 1 << 24 and w.config.params.marker_mode == "none"
    w.close()


@pytest.mark.parametrize("static", [True, False])
def test_a_new_slop_matches_the_next_arrivals(static):
    got = []
    kind = (
        StaticInputSync(3, static=1, key=0, frame_id=lambda m: "", callback=lambda *m: got.append(m))
        if static
        else None
    )
    sync = kind or ApproximateTimeSync(2, callback=lambda *m: got.append(m))
    inner = getattr(sync, "_sync", sync)
    late = LateDetections(2, 3, lambda: inner.slop_ns, on_discard=lambda *a: None)  # as the node pairs them
    others = (0, 2) if static else (0, 1)
    if static:
        sync.add(1, 0, "info")

    def pair(t: int, dt: int) -> None:
        sync.add(others[0], t, "depth")
        sync.add(others[1], t + dt, "mask")

    pair(10**9, 80_000_000)  # 80 ms apart: beyond the automatic slop (at most 50 ms)
    assert got == []
    retune_sync(sync, 0.1)
    pair(3 * 10**9, 80_000_000)
    assert len(got) == 1 and late.slop_ns() == 100_000_000 and not inner.auto_slop
    retune_sync(sync, 0.0)  # back to automatic
    assert inner.auto_slop and inner.slop_ns <= 50_000_000


def test_worker_threads_default_to_half_the_cores_and_minus_one_to_the_libraries_own():
    from spore_ros.node.frame_runner import library_threads

    cores = len(os.sched_getaffinity(0))
    assert library_threads(0) == max(1, cores // 2) and library_threads(3) == 3 and library_threads(-1) == 0
    assert WorkerConfig.of(params_from_values({}), "n").threads == max(1, cores // 2)
    assert WorkerConfig.of(params_from_values({"refiner.worker_threads": -1}), "n").threads == 0  # as they are
