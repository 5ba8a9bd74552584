"""The refinement workers without a ROS graph: the spawned worker process runs its numeric libraries on the
thread count the node asks for, and both workers (thread and process) give the same replies for the same
frames, reset their pipeline on a new epoch, and report a dead process."""

from __future__ import annotations

import multiprocessing as mp
import os
import select
import threading
import time
from dataclasses import replace

import pytest
from rclpy.serialization import deserialize_message
from ros_harness import INPUT_CLASSES, bag_frames, frame_msgs, set_stamp, wait_until

from msg_bridge.contract import OUTPUTS, TOPIC_DIAGNOSTICS, TOPIC_REFINED_POSES
from msg_bridge.types import RCLPY_TYPES
from spore_ros.node.worker import (
    ProcessWorker,
    ThreadWorker,
    WorkerConfig,
    WorkerDied,
    WorkerStopped,
    WorkerTimeout,
    make_worker,
)
from spore_ros.params import params_from_values


def _config(backend: str, **extra) -> WorkerConfig:
    p = params_from_values({"refiner.backend": backend, **extra})
    return WorkerConfig.of(p, "spore_refiner")


def _msgs(stamp_ns: int) -> tuple:
    msgs = set_stamp(frame_msgs(bag_frames()[0]), stamp_ns)
    return tuple(msgs[name] for name in INPUT_CLASSES)


@pytest.mark.slow
@pytest.mark.parametrize("threads", [1, 2])
def test_worker_threads_reach_the_child_libraries(threads):
    """1 differs from torch's default on this 2-core machine, so the parameter, not the default, is measured."""
    proc = ProcessWorker(_config("spore", **{"refiner.worker_threads": threads}))
    try:
        info = proc.start()
    finally:
        proc.close()
    assert info["backend"] == "spore" and info["threads"] == threads


def test_make_worker_picks_the_implementation():
    p = params_from_values({"refiner.backend": "init"})
    assert isinstance(make_worker("process", p, "n"), ProcessWorker)
    assert isinstance(make_worker("thread", p, "n"), ThreadWorker)
    assert isinstance(make_worker("process", p, "n", registry=object()), ThreadWorker)  # objects live here
    with pytest.raises(ValueError, match="refiner.worker"):
        make_worker("fork", p, "n")
    cfg = WorkerConfig.of(
        params_from_values({"refiner.worker_nice": 3, "refiner.worker_threads": 2, "refiner.frame_timeout_s": 7}), "n"
    )
    assert (cfg.nice, cfg.threads, cfg.node_name, cfg.frame_timeout_s) == (3, 2, "n", 7.0)
    assert WorkerConfig.of(params_from_values({}), "n").frame_timeout_s == 30.0  # the default budget


def test_thread_worker_refines_resets_on_a_new_epoch_and_stops():
    w = ThreadWorker(_config("init"))
    assert not w.alive() and w.pid is None
    info = w.start()
    assert info["backend"] == "init" and info["objects"] > 0 and info["registry"] == "ycbv"
    assert w.alive() and w.pid == os.getpid() and w.starts == 0 and w.mode == "thread"
    stamp = 1_800_000_000_000_000_000
    first = w.process(_msgs(stamp), 0)
    assert first.ok and first.stamp_ns == stamp and first.refine_ms > 0
    assert isinstance(first.outputs[TOPIC_REFINED_POSES], RCLPY_TYPES.cls(OUTPUTS[TOPIC_REFINED_POSES]))
    older = w.process(_msgs(stamp - 10**9), 0)  # same epoch: an older stamp is out of order
    assert not older.ok and older.reason == "stamp_out_of_order"
    again = w.process(_msgs(stamp - 10**9), 1)  # new epoch (synchroniser reset): the pipeline forgot the stamp
    assert again.ok, again.detail
    w.close()
    with pytest.raises(WorkerStopped):
        w.process(_msgs(stamp + 10**9), 1)
    with pytest.raises(WorkerStopped):
        w.start()


@pytest.mark.slow
def test_process_worker_matches_the_thread_worker_and_reports_its_death():
    stamp = 1_800_000_000_000_000_000
    thread = ThreadWorker(_config("init"))
    thread.start()
    proc = ProcessWorker(_config("init"))
    try:
        info = proc.start()
        assert info["backend"] == "init" and info["registry"] == "ycbv" and proc.starts == 1
        assert proc.alive() and proc.pid not in (None, os.getpid()) and proc.mode == "process"
        for epoch, s in ((0, stamp), (0, stamp - 10**9), (1, stamp - 10**9)):
            a, b = thread.process(_msgs(s), epoch), proc.process(_msgs(s), epoch)
            assert (a.ok, a.reason, a.stamp_ns) == (b.ok, b.reason, b.stamp_ns)
            assert set(a.outputs) == set(b.outputs)
            # outputs come back as CDR bytes, except /diagnostics, decoded for the node's counters
            assert all(isinstance(m, bytes) for t, m in b.outputs.items() if t != TOPIC_DIAGNOSTICS)
            assert isinstance(b.outputs[TOPIC_DIAGNOSTICS], RCLPY_TYPES.cls(OUTPUTS[TOPIC_DIAGNOSTICS]))
            if a.ok:
                poses_cls = RCLPY_TYPES.cls(OUTPUTS[TOPIC_REFINED_POSES])
                assert deserialize_message(b.outputs[TOPIC_REFINED_POSES], poses_cls) == a.outputs[TOPIC_REFINED_POSES]
        pid = proc.pid
        os.kill(pid, 9)
        with pytest.raises(WorkerDied):
            proc.process(_msgs(stamp + 10**9), 1)
        assert not proc.alive()
        proc.start()  # respawn
        assert proc.starts == 2 and proc.pid != pid and proc.process(_msgs(stamp + 2 * 10**9), 1).ok
    finally:
        proc.close()
        thread.close()
    assert not proc.alive()
    with pytest.raises(WorkerStopped):
        proc.start()


def test_bad_backend_is_a_start_up_error():
    w = ThreadWorker(_config("init", **{"objects.registry": "/nonexistent/objects.yaml"}))
    with pytest.raises(ValueError, match="objects.registry"):
        w.start()


@pytest.mark.slow
def test_process_worker_past_the_frame_budget_is_killed_and_respawns():
    """``refiner.frame_timeout_s``: a frame still refining after the budget (ICP takes ~1 s; the budget here is
    10 ms) kills the worker process (WorkerTimeout, a WorkerDied the node counts as ``timeout``)."""
    proc = ProcessWorker(replace(_config("icp"), frame_timeout_s=0.01))
    try:
        proc.start()
        pid = proc.pid
        t0 = time.monotonic()
        with pytest.raises(WorkerTimeout, match="frame_timeout_s"):
            proc.process(_msgs(1_800_000_000_000_000_000), 0)
        assert time.monotonic() - t0 < 5.0 and not proc.alive()
        proc.start()
        assert proc.alive() and proc.pid != pid and proc.starts == 2
    finally:
        proc.close()


def test_thread_worker_cannot_be_killed_so_a_frame_over_the_budget_is_marked_late():
    stamp = 1_800_000_000_000_000_000
    w = ThreadWorker(replace(_config("init"), frame_timeout_s=1e-6))
    w.start()
    reply = w.process(_msgs(stamp), 0)
    assert reply.ok and reply.late  # refined and published all the same, but counted (frames_late)
    w.close()
    on_time = ThreadWorker(_config("init"))  # the default budget: 30 s
    on_time.start()
    assert not on_time.process(_msgs(stamp), 0).late
    on_time.close()


class _ReaderThread(threading.Thread):
    """Stands in for the worker process (``is_alive`` / ``join`` / ``terminate``) around a real pipe end: once
    ``go`` is set it reads messages as the child's loop does, until "stop" or an error."""

    pid, exitcode = 0, None

    def __init__(self, conn) -> None:
        super().__init__(daemon=True)
        self.conn, self.go, self.got = conn, threading.Event(), []

    def run(self) -> None:
        self.go.wait(10.0)
        try:
            while not self.got or self.got[-1] != ("stop",):
                self.got.append(self.conn.recv())
        except Exception as err:  # noqa: BLE001 - what the child would die of is the result
            self.got.append(err)

    def terminate(self) -> None:
        pass

    kill = terminate


def test_shutdown_stop_never_lands_inside_a_frame_being_sent():
    """A frame is megabytes and a pipe holds 64 KiB: while the child has not read it all, the frame's send blocks.
    The shutdown's ("stop",) sent meanwhile from another thread used to land inside it, and the child died
    unpickling garbage (seen as a flaky SIGTERM test). Real pipe, real bytes; the child's reads start only once
    both writers are waiting."""
    parent, child = mp.get_context("spawn").Pipe(duplex=True)
    reader = _ReaderThread(child)
    reader.start()
    w = ProcessWorker(_config("init"), poll_s=0.01)
    w._proc, w._conn = reader, parent
    blob = bytes(range(256)) * (16 * 1024)  # 4 MiB
    outcome = []

    def send_frame() -> None:
        try:
            w._exchange([blob], 3)
        except Exception as err:  # noqa: BLE001
            outcome.append(err)

    sender = threading.Thread(target=send_frame, daemon=True)
    sender.start()
    wait_until(
        lambda: w._send_lock.locked() and not select.select([], [parent.fileno()], [], 0)[1],
        10.0,
        "the frame's send blocked on the full pipe",
    )
    closer = threading.Thread(target=w.close, kwargs={"timeout_s": 5.0}, daemon=True)
    closer.start()
    wait_until(w._closing.is_set, 10.0, "the close begun")
    closer.join(0.2)
    assert closer.is_alive()  # the close is waiting too: for the frame's send to end, not inside it
    reader.go.set()
    for t in (closer, sender, reader):
        t.join(10.0)
    assert reader.got == [("frame", 3, [blob]), ("stop",)]
    assert len(outcome) == 1 and isinstance(outcome[0], WorkerStopped)
