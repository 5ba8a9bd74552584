"""The ``refiner`` ROS 2 node: synchronised depth + camera_info + masks + initial_poses in, refined poses,
per-object diagnostics and markers out (topics and types: :mod:`msg_bridge.contract`).

The node holds no pose math and no message conversion: it wires rclpy to a refinement worker through

- :func:`spore_ros.node.static_sync.make_input_sync` (matching by stamp, camera_info the latest per frame_id,
  resets; :mod:`spore_ros.node.approx_sync`), :class:`spore_ros.node.late_detections.LateDetections` (tracking:
  masks and initial_poses after their frame),
- :class:`spore_ros.node.keep_latest.KeepLatestWorker` (refinement off the executor thread, one pending frame),
- :class:`spore_ros.node.worker.Worker` (``refiner.worker: process``, the default, runs the pipeline in a spawned
  worker process with its own GIL, so a CPU-heavy backend cannot keep the executor from taking messages; a dead
  worker is logged, its frame rejected as ``worker_died``, and the worker respawned by
  :class:`spore_ros.node.supervisor.WorkerSupervisor`. ``thread`` runs it here),
- :class:`spore_ros.node.counters.NodeCounters` (what came in, was refined, was rejected and why),
- :mod:`spore_ros.node.topics` (subscriptions, publishers, what is published) and :mod:`spore_ros.node.qos`
  (per-input QoS from parameters, incompatible-QoS warnings, silent-input watchdog),
- :mod:`spore_ros.params` (declared parameters with descriptions and ranges, ``config/refiner.yaml``).

Every frame in (a ``depth`` message) ends as a published result or as a counted, logged rejection whose
reason code appears on ``/diagnostics``, so that ``frames_in == frames_refined + frames_rejected`` once idle
(``tracking.enabled``: a depth frame nothing matched is refined alone ``tracking.sync_wait_s`` after it arrived).
``received.<input>`` counts every message each subscription delivered (a publisher's count minus it was lost).
Outputs carry the input header, never ``now()``. Inputs older than ``sync.max_input_age_s`` on arrival are dropped
(``rejected.stale``), and an image whose header already rejects it (``too_many_pixels``) before it is stored or
copied to the worker; ``stamp_latency_ms_p50`` / ``_p99``: node clock at publish minus input stamp.

Run: ``ros2 run spore_ros refiner``, ``.venv/bin/refiner`` or ``python -m spore_ros.node.refiner``; the share
directory's ``config/refiner.yaml`` loads first unless ``--params-file`` is given, ``config/fastdds.xml`` is the
Fast DDS profile unless the environment names one (:mod:`spore_ros.node.startup`, which also starts the worker).
"""

from __future__ import annotations

import functools
import os
import sys
import time
from typing import Any

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from msg_bridge.contract import (
    CAMERA_INFO,
    DEPTH,
    INITIAL_POSES,
    MASKS,
    NODE_NAME,
    TOPIC_DIAGNOSTICS,
    TOPIC_REFINED_POSES,
)
from spore_core.refiner_api import RejectReason
from spore_ros import params as node_params
from spore_ros.node.approx_sync import stamp_to_ns
from spore_ros.node.counters import NodeCounters, arrival_problem, bounded, depth_rejection
from spore_ros.node.keep_latest import KeepLatestWorker
from spore_ros.node.late_detections import LateDetections
from spore_ros.node.qos import InputWatchdog, QosIncidents
from spore_ros.node.startup import ros_args, start_worker
from spore_ros.node.static_sync import make_input_sync
from spore_ros.node.supervisor import WorkerSupervisor
from spore_ros.node.topics import (
    InputSubscriptions,
    describe_topics,
    make_publishers,
    node_status_message,
    publish_outputs,
)


class RefinerNode(Node):
    """The refiner node; parameters as in :data:`spore_ros.params.PARAM_SPECS`.

    Args:
        node_name: ROS node name (remappable with ``-r __node:=...``).
        registry: object registry to use instead of loading ``objects.registry`` (tests, embedding).
        backend: refinement backend to use instead of building ``refiner.backend``. Objects given here live in
            this process, so either one implies ``refiner.worker: thread``.
        **node_kwargs: passed to :class:`rclpy.node.Node` (e.g. ``parameter_overrides``); the overrides are
            always declared (``automatically_declare_parameters_from_overrides``) so that unknown names and wrong
            types are found.

    Raises:
        ValueError: unknown or wrong-typed parameters, bad values or combinations, or an object registry that
            cannot be loaded.
    """

    def __init__(
        self, node_name: str = NODE_NAME, *, registry: Any = None, backend: Any = None, **node_kwargs: Any
    ) -> None:
        node_kwargs["automatically_declare_parameters_from_overrides"] = True
        super().__init__(node_name, **node_kwargs)
        self.params = p = node_params.declare(self)
        log = self.get_logger()
        self.refiner = start_worker(p, self.get_name(), log, registry=registry, backend=backend)
        self.worker_mode = self.refiner.mode

        self.counters = NodeCounters(tuple(p.inputs), worker=self.worker_mode)
        self._supervisor = WorkerSupervisor(self.refiner, self.counters, log, self._on_lost)
        self._late = LateDetections(
            MASKS, INITIAL_POSES, int(p.slop_s * 1e9), on_discard=self._on_discard, enabled=p.tracking is not None
        )  # detections after their frame was tracked
        self._sync = make_input_sync(
            p, len(p.inputs), CAMERA_INFO, DEPTH, callback=self._on_matched, on_discard=self._late.filter
        )
        self._queue = KeepLatestWorker(
            self._process, on_replaced=self._on_replaced, on_error=self._on_worker_error, name="spore-refine"
        )
        once = ("camera_info",) if p.camera_info == "latest" else ()  # static camera_info may stay silent
        self._watchdog = InputWatchdog(p.inputs, p.watchdog_timeout_s, once=once)
        self._incidents = QosIncidents()
        self._inputs = InputSubscriptions(self, p, self._on_input, self._incidents)  # qos auto: re-subscribes
        self._subs = self._inputs.subs
        self._pubs = make_publishers(self, p, self._incidents)
        self._diag_timer = self.create_timer(p.diagnostics_period_s, self._publish_node_status)
        self._watchdog_timer = self.create_timer(max(0.1, p.watchdog_timeout_s / 2), self._check_inputs)
        if p.tracking is not None:  # a depth frame nothing matched is tracked alone sync_wait_s after it arrived
            self._release_timer = self.create_timer(
                max(0.01, p.tracking_sync_wait_s / 2),
                functools.partial(self._sync.release_waited, DEPTH, p.tracking_sync_wait_s, (MASKS, INITIAL_POSES)),
            )
        log.info(f"share dir {node_params.share_dir()}; module {__file__}")
        log.info(describe_topics(self._inputs, self._pubs, p))

    # ------------------------------------------------------------------------------------------ inputs
    def _on_input(self, index: int, msg: Any) -> None:
        name = self.counters.inputs[index]
        self._watchdog.note(name)
        self.counters.received(index)
        stamp = stamp_to_ns(msg.header.stamp)
        age_s = (self.get_clock().now().nanoseconds - stamp) * 1e-9
        p = self.params  # stale, or an image its header rejects (too_many_pixels): dropped before it is stored
        problem = arrival_problem(index, msg, age_s, p.max_input_age_s, p.max_pixels, self.counters.inputs)
        if problem is not None:
            if index == DEPTH:
                self._reject(*problem, stamp)
            else:
                self.counters.lost(index, str(problem[0]), ())
                self.get_logger().warning(bounded(problem[1]), throttle_duration_sec=1.0)
            return
        self._sync.add(index, stamp, msg)

    def _on_matched(self, *msgs: Any) -> None:
        # runs on the executor thread, outside the synchroniser's lock; the worker does the refinement
        self._queue.submit((msgs, time.monotonic(), self._sync.stats().resets))

    def _on_discard(self, index: int, msg: Any, why: str, missing: tuple[int, ...]) -> None:
        if index != DEPTH:
            self.counters.lost(index, why, missing)
            return
        stamp = stamp_to_ns(msg.header.stamp)
        reason, detail = depth_rejection(
            why, missing, stamp, self.params.slop_s, self.counters.inputs, frame_id=bounded(msg.header.frame_id, 64)
        )
        self._reject(reason, detail, stamp)

    def _on_replaced(self, item: Any) -> None:
        stamp = stamp_to_ns(item[0][DEPTH].header.stamp)
        self._reject(
            RejectReason.REPLACED, f"frame {stamp} ns replaced by a newer one while refining", stamp, log=False
        )

    def _on_worker_error(self, item: Any, err: BaseException) -> None:
        stamp = stamp_to_ns(item[0][DEPTH].header.stamp)
        self._reject(RejectReason.INTERNAL_ERROR, f"{type(err).__name__}: {err}", stamp)

    def _reject(self, reason: RejectReason, detail: str, stamp_ns: int, log: bool = True) -> None:
        self.counters.rejected(reason, detail, stamp_ns)
        if log:
            self.get_logger().warning(
                f"frame {stamp_ns} ns rejected [{reason}]: {bounded(detail)}", throttle_duration_sec=1.0
            )

    # ------------------------------------------------------------------------------------------ worker
    def _process(self, item: tuple[tuple[Any, ...], float, int]) -> None:
        msgs, t_matched, epoch = item
        msgs = self._late.attach(msgs)  # tracking: with the newest late detection
        t0 = time.monotonic()
        reply = self._supervisor.refine(msgs, epoch)
        if reply is None:
            return
        stamp = stamp_to_ns(msgs[DEPTH].header.stamp)
        if reply.late:
            self.counters.late()
        if reply.ok:
            now = time.monotonic()
            self.counters.refined(reply.refine_ms, (now - t_matched) * 1e3, worker_ms=(now - t0) * 1e3)
        else:
            self._reject(str(reply.reason), str(reply.detail), stamp)
        if not self.context.ok():  # shut down while refining: nothing can be published any more
            return
        if reply.ok and TOPIC_REFINED_POSES in self._pubs:  # what the user sees: stamp to publish, node clock
            self.counters.published((self.get_clock().now().nanoseconds - stamp) * 1e-6)
        publish_outputs(self._pubs, reply.outputs, self.get_name(), lambda: self._node_summary()[2])
        if not reply.ok and TOPIC_DIAGNOSTICS not in reply.outputs:
            self._publish_node_status()  # the rejection reaches /diagnostics now, not a period later

    def _on_lost(self, msgs: tuple[Any, ...], reason: RejectReason, detail: str) -> None:
        """The worker died with the frame ``msgs`` or was killed for it (:class:`WorkerSupervisor`)."""
        self._reject(reason, detail, stamp_to_ns(msgs[DEPTH].header.stamp), log=False)
        self._late.lost_with(msgs)
        if self.context.ok():
            self._publish_node_status()

    # ------------------------------------------------------------------------------------------ status
    def _node_summary(self) -> tuple[int, str, dict[str, Any]]:
        return self.counters.summary(
            self._sync.stats(),
            self._incidents.snapshot(),
            list(self._watchdog.silent()),
            worker_starts=self.refiner.starts,
            worker_pid=self.refiner.pid or 0,
            short=self._inputs.short(),
            transport=self._inputs.values(),
        )

    def _publish_node_status(self) -> None:
        pub = self._pubs.get(TOPIC_DIAGNOSTICS)
        if pub is None:
            return
        pub.publish(node_status_message(self.get_name(), self.get_clock().now().nanoseconds, self._node_summary()))

    def _check_inputs(self) -> None:
        text = self._watchdog.report(lambda name: self._subs[name].topic_name, self.count_publishers)
        if text is not None:
            self.get_logger().warning(text, throttle_duration_sec=self.params.watchdog_timeout_s)
        short = self._inputs.short()
        if short:
            self.get_logger().warning("inputs losing messages: " + "; ".join(short), throttle_duration_sec=5.0)

    def destroy_node(self) -> None:
        # a shutdown (SIGINT / SIGTERM) must not wait for a refinement that can take seconds: the worker process is
        # told to stop and killed after 0.3 s, the thread is a daemon, a frame still refining is dropped
        self.refiner.close(timeout_s=0.3)
        self._queue.stop(timeout_s=0.5)
        if not self._queue.idle():
            self.get_logger().warning("shutting down while a frame is being refined: its result is dropped")
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    """Entry point of ``refiner`` / ``python -m spore_ros.node.refiner``; returns the exit status."""
    prepared = ros_args(list(sys.argv if args is None else args))
    if prepared is None:
        return 2
    init_args, profile = prepared
    rclpy.init(args=init_args)
    node = None
    try:
        try:
            node = RefinerNode()
        except Exception as err:  # noqa: BLE001 - any start-up failure is a configuration error to the user
            print(f"refiner: cannot start: {type(err).__name__}: {err}", file=sys.stderr)
            return 2
        node.get_logger().info(profile)
        rclpy.spin(node)  # callbacks only queue work: refinement runs in the worker process (or thread)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    status = main()
    # skip interpreter teardown (1-2 s with Open3D / torch loaded, and a daemon worker may still be inside
    # native code): everything that must be flushed or closed was, in main()
    sys.stdout.flush(), sys.stderr.flush()
    os._exit(status)
