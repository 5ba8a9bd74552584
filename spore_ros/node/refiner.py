"""The ``refiner`` ROS 2 node: synchronised depth + camera_info + masks + objects in, refined poses, detections,
TF, per-object diagnostics and markers out (topics and types: :mod:`msg_bridge.contract`).

The node holds no pose math and no message conversion: it wires rclpy to a refinement worker through the
synchroniser (:mod:`spore_ros.node.static_sync`, :mod:`spore_ros.node.approx_sync`; late detections:
:mod:`spore_ros.node.late_detections`), the keep-latest slot (:mod:`spore_ros.node.keep_latest`), the worker
(:mod:`spore_ros.node.worker`, respawned by :mod:`spore_ros.node.supervisor`), the counters
(:mod:`spore_ros.node.counters`), the topics and QoS (:mod:`spore_ros.node.topics`, :mod:`spore_ros.node.qos`) and
the parameters (:mod:`spore_ros.params`; changed at run time: :mod:`spore_ros.node.live_params`).
:class:`RefinerParts` is all of it, shared with the managed node (:mod:`spore_ros.node.lifecycle`);
:class:`RefinerNode` configures and activates it at once.

Every frame in (a ``depth`` message) ends as a published result or as a counted, logged rejection whose reason code
appears on ``/diagnostics``, so that ``frames_in == frames_refined + frames_rejected`` once idle. Inputs stale,
stamped too far ahead or with a header that already rejects them are dropped on arrival, before they are stored.
Run: ``ros2 run spore_ros refiner`` or ``python -m spore_ros.node.refiner`` (:mod:`spore_ros.node.startup`).
"""

from __future__ import annotations

import functools
import os
import sys
import threading
import time
from typing import Any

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
from spore_ros.node import live_params
from spore_ros.node.approx_sync import stamp_to_ns
from spore_ros.node.counters import NodeCounters, arrival_problem, bounded, depth_rejection
from spore_ros.node.keep_latest import KeepLatestWorker
from spore_ros.node.late_detections import LateDetections
from spore_ros.node.qos import InputWatchdog, QosIncidents
from spore_ros.node.startup import run_node, start_worker
from spore_ros.node.static_sync import make_input_sync
from spore_ros.node.supervisor import WorkerSupervisor
from spore_ros.node.topics import (
    InputSubscriptions,
    describe_topics,
    make_publishers,
    node_status_message,
    publish_outputs,
)


class RefinerParts:
    """The node, as a mixin of an rclpy node class: parameters (:meth:`_declare`, :meth:`_on_params_set`), the
    worker and what frames go through (:meth:`_configure` / :meth:`_cleanup`), topics and timers (:meth:`_activate`),
    and every callback."""

    params: Any = None  #: :class:`spore_ros.params.NodeParams` of the configured node
    refiner: Any = None  #: its worker (:mod:`spore_ros.node.worker`); None: not configured
    _active = False  #: subscribed and publishing; False: input ignored, frames in flight dropped (inactive)

    def _declare(self, restart: str) -> list[str]:
        """Declare the parameters and judge their changes (:mod:`spore_ros.node.live_params`); returns the
        problems of what the node was given (:func:`spore_ros.params.declare_specs`)."""
        self._publish_lock = threading.RLock()  # a publisher is not destroyed while a frame is being published
        self._subs: dict[str, Any] = {}
        self._pubs: dict[str, Any] = {}
        self._own_timers: list[Any] = []  # not ``_timers``: rclpy's Node keeps every timer of the node there
        problems = node_params.declare_specs(self)
        live_params.install(self, live=lambda: self.refiner is not None, restart=restart, apply=self._on_params_set)
        return problems

    def _configure(self, *, registry: Any = None, backend: Any = None) -> None:
        """Start the worker (registry, backend) and what frames go through, for :attr:`params`. Raises ValueError
        for a registry or backend that cannot be loaded."""
        p, log = self.params, self.get_logger()
        self.refiner = start_worker(p, self.get_name(), log, registry=registry, backend=backend)
        self.worker_mode = self.refiner.mode
        self.counters = NodeCounters(tuple(p.inputs), worker=self.worker_mode)
        self._supervisor = WorkerSupervisor(self.refiner, self.counters, log, self._on_lost)
        self._late = LateDetections(  # detections after their frame was tracked, paired within the current slop
            MASKS, INITIAL_POSES, self._slop_ns, on_discard=self._on_discard, enabled=p.tracking is not None
        )
        self._sync = make_input_sync(
            p, len(p.inputs), CAMERA_INFO, DEPTH, callback=self._on_matched, on_discard=self._late.filter
        )
        self._queue = KeepLatestWorker(
            self._process, on_replaced=self._on_replaced, on_error=self._on_worker_error, name="spore-refine"
        )
        self._incidents = QosIncidents()

    def _activate(self) -> None:
        """Subscribe, publish, start the timers."""
        p = self.params
        once = ("camera_info",) if p.camera_info == "latest" else ()  # static camera_info may stay silent
        self._watchdog = InputWatchdog(p.inputs, p.watchdog_timeout_s, once=once)
        self._inputs = InputSubscriptions(self, p, self._on_input, self._incidents)  # qos auto: re-subscribes
        self._subs = self._inputs.subs
        self._pubs = make_publishers(self, p, self._incidents)
        self._own_timers = [
            self.create_timer(p.diagnostics_period_s, self._publish_node_status),
            self.create_timer(max(0.1, p.watchdog_timeout_s / 2), self._check_inputs),
        ]
        if p.tracking is not None:  # a depth frame nothing matched is tracked alone sync_wait_s after it arrived
            wait = functools.partial(self._sync.release_waited, DEPTH, p.tracking_sync_wait_s, (MASKS, INITIAL_POSES))
            self._own_timers.append(self.create_timer(max(0.01, p.tracking_sync_wait_s / 2), wait))
        self._active = True
        self.get_logger().info(f"share dir {node_params.share_dir()}; module {__file__}")
        self.get_logger().info(describe_topics(self._inputs, self._pubs, p))

    def _cleanup(self) -> None:
        """Free the worker without waiting for a refinement that can take seconds (SIGINT / SIGTERM): the process
        is told to stop and killed after 0.3 s, the thread is a daemon, a frame still refining is dropped."""
        if self.refiner is None:
            return
        self.refiner.close(timeout_s=0.3)
        self._queue.stop(timeout_s=0.5)
        if not self._queue.idle():
            self.get_logger().warning("shutting down while a frame is being refined: its result is dropped")
        self.refiner = None

    def _on_params_set(self, changes: dict[str, Any]) -> None:
        """Accepted changes (name -> value): from the next frame on (the worker's: between two frames)."""
        if self.refiner is None:
            return
        self.params = p = node_params.with_values(self.params, changes)
        self.refiner.set_params(p, changes)
        live_params.retune_sync(self._sync, p.slop_s)
        with self._publish_lock:
            if self._active and live_params.outputs_changed(changes):
                self._pubs = make_publishers(self, p, self._incidents, self._pubs)
        self.get_logger().info(f"parameters set: {', '.join(f'{k}={v!r}' for k, v in changes.items())}")

    def _on_input(self, index: int, msg: Any) -> None:
        if not self._active:  # taken before the subscriptions were destroyed
            return
        name = self.counters.inputs[index]
        self._watchdog.note(name)
        self.counters.received(index)
        stamp = stamp_to_ns(msg.header.stamp)
        age_s = (self.get_clock().now().nanoseconds - stamp) * 1e-9
        p = self.params  # stale, future, or an image its header rejects (too_many_pixels): dropped before stored
        problem = arrival_problem(
            index, msg, age_s, p.max_input_age_s, p.max_pixels, self.counters.inputs, max_future_s=p.max_future_s
        )
        if problem is not None:
            if index == DEPTH:
                self._reject(*problem, stamp)
            else:
                self.counters.lost(index, str(problem[0]), ())
                self.get_logger().warning(bounded(problem[1]), throttle_duration_sec=1.0)
            return
        self._sync.add(index, stamp, msg)

    def _on_matched(self, *msgs: Any) -> None:  # executor thread, outside the synchroniser's lock
        self._queue.submit((msgs, time.monotonic(), self._sync.stats().resets))

    def _on_discard(self, index: int, msg: Any, why: str, missing: tuple[int, ...]) -> None:
        if index != DEPTH:
            self.counters.lost(index, why, missing)
            return
        stamp = stamp_to_ns(msg.header.stamp)
        reason, detail = depth_rejection(
            why, missing, stamp, self._slop_ns() * 1e-9, self.counters.inputs, frame_id=bounded(msg.header.frame_id, 64)
        )
        self._reject(reason, detail, stamp)

    def _slop_ns(self) -> int:
        """The synchroniser's current slop, ns (automatic with ``sync.slop_s: 0``)."""
        return self._sync.slop_ns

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

    def _process(self, item: tuple[tuple[Any, ...], float, int]) -> None:
        msgs, t_matched, epoch = item
        msgs = self._late.attach(msgs)  # tracking: with the newest late detection
        t0 = time.monotonic()
        reply = self._supervisor.refine(msgs, epoch)
        if reply is None:
            return
        stamp = stamp_to_ns(msgs[DEPTH].header.stamp)
        with self._publish_lock:
            if not self._active:  # deactivated meanwhile: nothing is published
                self._reject(RejectReason.INACTIVE, f"frame {stamp} ns dropped: the node was deactivated", stamp)
                return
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
        with self._publish_lock:
            pub = self._pubs.get(TOPIC_DIAGNOSTICS)
            if pub is not None:
                now = self.get_clock().now().nanoseconds
                pub.publish(node_status_message(self.get_name(), now, self._node_summary()))

    def _check_inputs(self) -> None:
        text = self._watchdog.report(lambda name: self._subs[name].topic_name, self.count_publishers)
        if text is not None:
            self.get_logger().warning(text, throttle_duration_sec=self.params.watchdog_timeout_s)
        short = self._inputs.short()
        if short:
            self.get_logger().warning("inputs losing messages: " + "; ".join(short), throttle_duration_sec=5.0)

    def destroy_node(self) -> None:
        self._cleanup()
        super().destroy_node()


class RefinerNode(RefinerParts, Node):
    """The refiner node, configured and active from its start; parameters: :data:`spore_ros.params.PARAM_SPECS`.

    Args:
        node_name: ROS node name (remappable with ``-r __node:=...``).
        registry, backend: objects to use instead of loading ``objects.registry`` / building ``refiner.backend``
            (tests, embedding); either one implies ``refiner.worker: thread``.
        **node_kwargs: passed to :class:`rclpy.node.Node` (e.g. ``parameter_overrides``); the overrides are
            always declared (``automatically_declare_parameters_from_overrides``) so that unknown names and wrong
            types are found, and undeclared names allowed, so that the node itself refuses a change to one.

    Raises:
        ValueError: every bad parameter (unknown, wrong type or value, combination: one error), or a registry or
            backend that cannot be loaded.
    """

    def __init__(
        self, node_name: str = NODE_NAME, *, registry: Any = None, backend: Any = None, **node_kwargs: Any
    ) -> None:
        node_kwargs.update(automatically_declare_parameters_from_overrides=True, allow_undeclared_parameters=True)
        super().__init__(node_name, **node_kwargs)
        self.params = node_params.node_params(self, self._declare("restart the node"))
        self._configure(registry=registry, backend=backend)
        self._activate()


def main(args: list[str] | None = None) -> int:
    """Entry point of ``refiner`` / ``python -m spore_ros.node.refiner``; returns the exit status."""
    return run_node(RefinerNode, args, "refiner")


if __name__ == "__main__":
    status = main()
    # skip interpreter teardown (1-2 s with Open3D / torch loaded, and a daemon worker may still be inside
    # native code): everything that must be flushed or closed was, in main()
    sys.stdout.flush(), sys.stderr.flush()
    os._exit(status)
