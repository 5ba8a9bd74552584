"""The ``refiner`` ROS 2 node: synchronised depth + camera_info + masks + initial_poses in, refined poses,
per-object diagnostics and markers out (topics and types: :mod:`msg_bridge.contract`).

The node holds no pose math and no message conversion: it wires rclpy to a refinement worker through

- :class:`spore_ros.node.sync.ApproximateTimeSync` (approximate-time matching by stamp, reset on backwards jumps),
- :class:`spore_ros.node.sync.KeepLatestWorker` (refinement off the executor thread, one pending frame, replaced
  frames counted and reported),
- :class:`spore_ros.node.worker.Worker` (``refiner.worker: process``, the default, runs the pipeline in a spawned
  worker process with its own GIL, so a CPU-heavy backend cannot keep the executor from taking messages; a dead
  worker is logged, its frame rejected as ``worker_died``, and the worker respawned. ``thread`` runs it here),
- :class:`spore_ros.node.counters.NodeCounters` (what came in, was refined, was rejected and why),
- :mod:`spore_ros.node.qos` (per-input QoS from parameters, incompatible-QoS warnings, silent-input watchdog),
- :mod:`spore_ros.params` (declared parameters with descriptions and ranges, ``config/refiner.yaml``).

Every frame in (a ``depth`` message) ends as a published result or as a counted, logged rejection whose
reason code appears on ``/diagnostics`` (``rejected.<reason>`` counters and ``last_rejection.*``), so that
``frames_in == frames_refined + frames_rejected`` once the node is idle. ``received.<input>`` counts every
message each subscription delivered: a publisher's count minus it is what the middleware lost.
Outputs carry the input header (stamp and frame id), never ``now()``.

Run: ``python -m spore_ros.node.refiner [--ros-args ...]``, ``.venv/bin/refiner`` or ``ros2 run spore_ros refiner``.
``config/refiner.yaml`` from the package share directory is loaded first unless ``--params-file`` is given.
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

from msg_bridge.contract import DEPTH, INPUTS, NODE_NAME, OUTPUTS, TOPIC_DIAGNOSTICS, TOPIC_MARKERS, TOPIC_PLANE
from msg_bridge.diagnostics import node_status
from msg_bridge.headers import make_header
from msg_bridge.types import RCLPY_TYPES

from spore_ros import params as node_params
from spore_ros.node.counters import NodeCounters, depth_rejection, merge_node_values
from spore_ros.node.qos import InputWatchdog, QosIncidents, make_qos, publisher_events, subscription_events
from spore_ros.node.sync import ApproximateTimeSync, KeepLatestWorker, stamp_to_ns
from spore_ros.node.worker import WorkerDied, WorkerReply, WorkerStopped, make_worker


class RefinerNode(Node):
    """The refiner node; parameters as in :data:`spore_ros.params.PARAM_SPECS`.

    Args:
        node_name: ROS node name (remappable with ``-r __node:=...``).
        registry: object registry to use instead of loading ``objects.registry`` (tests, embedding).
        backend: refinement backend to use instead of building ``refiner.backend``. Objects given here live in
            this process, so either one implies ``refiner.worker: thread``.
        **node_kwargs: passed to :class:`rclpy.node.Node` (e.g. ``parameter_overrides``).

    Raises:
        ValueError: bad parameter values or combinations, or an object registry that cannot be loaded.
    """

    def __init__(self, node_name: str = NODE_NAME, *, registry: Any = None, backend: Any = None,
                 **node_kwargs: Any) -> None:
        super().__init__(node_name, **node_kwargs)
        self.params = p = node_params.declare(self)
        log = self.get_logger()
        t0 = time.monotonic()
        self.refiner = make_worker(p.worker, p, self.get_name(), registry=registry, backend=backend, log=log.info)
        self.worker_mode = self.refiner.mode
        info = self.refiner.start()  # ValueError (bad registry / backend) -> start-up error
        if info["registry"]:
            log.info(f"objects.registry {p.registry!r} -> {info['registry']}: {info['objects']} object models")
        log.info(f"backend {info['backend']!r} ready in {time.monotonic() - t0:.1f} s (worker: {self.worker_mode})")

        self.counters = NodeCounters(tuple(INPUTS), worker=self.worker_mode)
        self._sync = ApproximateTimeSync(
            len(INPUTS), queue_size=p.queue_size, slop_ns=int(round(p.slop_s * 1e9)),
            reset_backwards_ns=int(round(p.reset_backwards_s * 1e9)),
            callback=self._on_matched, on_discard=self._on_discard)
        self._queue = KeepLatestWorker(self._process, on_replaced=self._on_replaced,
                                       on_error=self._on_worker_error, name="spore-refine")
        self._watchdog = InputWatchdog(INPUTS, p.watchdog_timeout_s)
        self._incidents = QosIncidents()
        warn = log.warning
        self._subs = {
            name: self.create_subscription(
                RCLPY_TYPES.cls(typename), name, functools.partial(self._on_input, i),
                make_qos(p.qos[name].reliability, p.qos[name].depth),
                event_callbacks=subscription_events(name, warn, self._incidents))
            for i, (name, typename) in enumerate(INPUTS.items())
        }
        skip = {TOPIC_MARKERS} if p.marker_mode == "none" else set()
        skip |= set() if p.publish_plane else {TOPIC_PLANE}
        out_qos = make_qos("reliable", p.output_qos_depth)
        self._pubs = {
            topic: self.create_publisher(RCLPY_TYPES.cls(typename), topic, out_qos,
                                         event_callbacks=publisher_events(topic, warn, self._incidents))
            for topic, typename in OUTPUTS.items() if topic not in skip
        }
        self._diag_timer = self.create_timer(p.diagnostics_period_s, self._publish_node_status)
        self._watchdog_timer = self.create_timer(max(0.1, p.watchdog_timeout_s / 2), self._check_inputs)
        log.info(f"share dir {node_params.share_dir()}; module {__file__}")
        log.info(
            f"subscribed {', '.join(self._subs[n].topic_name for n in INPUTS)}; publishing "
            f"{', '.join(pub.topic_name for pub in self._pubs.values())}; slop {p.slop_s} s, queue {p.queue_size}"
        )

    # ------------------------------------------------------------------------------------------ inputs
    def _on_input(self, index: int, msg: Any) -> None:
        name = self.counters.inputs[index]
        self._watchdog.note(name)
        self.counters.received(index)
        self._sync.add(index, stamp_to_ns(msg.header.stamp), msg)

    def _on_matched(self, *msgs: Any) -> None:
        # runs on the executor thread, outside the synchroniser's lock; the worker does the refinement
        self._queue.submit((msgs, time.monotonic(), self._sync.stats().resets))

    def _on_discard(self, index: int, msg: Any, why: str, missing: tuple[int, ...]) -> None:
        if index != DEPTH:
            self.counters.lost(index, why, missing)
            return
        stamp = stamp_to_ns(msg.header.stamp)
        reason, detail = depth_rejection(why, missing, stamp, self.params.slop_s, self.counters.inputs)
        self._reject(reason, detail, stamp)

    def _on_replaced(self, item: Any) -> None:
        stamp = stamp_to_ns(item[0][DEPTH].header.stamp)
        self._reject("replaced", f"frame {stamp} ns replaced by a newer one while refining", stamp, log=False)

    def _on_worker_error(self, item: Any, err: BaseException) -> None:
        stamp = stamp_to_ns(item[0][DEPTH].header.stamp)
        self._reject("internal_error", f"{type(err).__name__}: {err}", stamp)

    def _reject(self, reason: str, detail: str, stamp_ns: int, log: bool = True) -> None:
        self.counters.rejected(reason, detail, stamp_ns)
        if log:
            self.get_logger().warning(f"frame {stamp_ns} ns rejected [{reason}]: {detail}",
                                      throttle_duration_sec=1.0)

    # ------------------------------------------------------------------------------------------ worker
    def _process(self, item: tuple[tuple[Any, ...], float, int]) -> None:
        msgs, t_matched, epoch = item
        reply = self._refine(msgs, epoch)
        if reply is None:
            return
        if reply.ok:
            self.counters.refined(reply.refine_ms, (time.monotonic() - t_matched) * 1e3)
        else:
            self._reject(str(reply.reason), str(reply.detail), stamp_to_ns(msgs[DEPTH].header.stamp))
        if not self.context.ok():  # shut down while refining: nothing can be published any more
            return
        for topic, msg in reply.outputs.items():
            pub = self._pubs.get(topic)
            if pub is not None and msg is not None:
                if topic == TOPIC_DIAGNOSTICS:
                    merge_node_values(msg, self.get_name(), self._node_summary()[2], RCLPY_TYPES)
                pub.publish(msg)  # message objects, or CDR bytes from the worker process (published raw)
        if not reply.ok and TOPIC_DIAGNOSTICS not in reply.outputs:
            self._publish_node_status()  # the rejection reaches /diagnostics now, not a period later

    def _refine(self, msgs: tuple[Any, ...], epoch: int) -> WorkerReply | None:
        """One frame through the worker, or None when there is nothing to publish: the node is shutting down (the
        frame is dropped with its publishers), or the worker process died with the frame (rejected here as
        ``worker_died``, and the worker respawned)."""
        worker, log = self.refiner, self.get_logger()
        stamp = stamp_to_ns(msgs[DEPTH].header.stamp)
        try:
            if not worker.alive():
                if worker.pid is not None:  # died between frames: no frame lost, but a death all the same
                    self.counters.worker_died()
                    log.error(f"refinement worker {worker.pid} died while idle (exit code {worker.exitcode}); "
                              "respawning it")
                worker.start()  # also retries a respawn that failed after an earlier death
            return worker.process(msgs, epoch)
        except WorkerStopped:
            return None
        except (WorkerDied, ValueError) as err:
            self.counters.worker_died()
            log.error(f"refinement worker died with frame {stamp} ns ({err}); respawning it")
            self._reject("worker_died", str(err), stamp, log=False)  # counted before the (seconds long) respawn
            if self.context.ok():
                self._publish_node_status()
        try:
            worker.start()
        except WorkerStopped:
            pass
        except Exception as start_err:  # noqa: BLE001 - retried with the next frame
            log.error(f"refinement worker respawn failed: {start_err}")
        return None

    # ------------------------------------------------------------------------------------------ status
    def _node_summary(self) -> tuple[int, str, dict[str, Any]]:
        return self.counters.summary(self._sync.stats(), self._incidents.snapshot(), list(self._watchdog.silent()),
                                     worker_starts=self.refiner.starts, worker_pid=self.refiner.pid or 0)

    def _publish_node_status(self) -> None:
        pub = self._pubs.get(TOPIC_DIAGNOSTICS)
        if pub is None:
            return
        level, message, values = self._node_summary()
        # not derived from an input frame, so the node clock is the right stamp here (as diagnostic_updater)
        header = make_header(RCLPY_TYPES, self.get_clock().now().nanoseconds, "")
        status = node_status(RCLPY_TYPES, self.get_name(), level, message, values)
        pub.publish(RCLPY_TYPES.new(OUTPUTS[TOPIC_DIAGNOSTICS], header=header, status=[status]))

    def _check_inputs(self) -> None:
        text = self._watchdog.report(lambda name: self._subs[name].topic_name, self.count_publishers)
        if text is not None:
            self.get_logger().warning(text, throttle_duration_sec=self.params.watchdog_timeout_s)

    def destroy_node(self) -> None:
        # a shutdown (SIGINT / SIGTERM) must not wait for a refinement that can take seconds: the worker process
        # is told to stop and killed after 0.3 s, the worker thread is a daemon, and a frame still refining is
        # dropped (its publishers are gone anyway)
        self.refiner.close(timeout_s=0.3)
        self._queue.stop(timeout_s=0.5)
        if not self._queue.idle():
            self.get_logger().warning("shutting down while a frame is being refined: its result is dropped")
        super().destroy_node()


def with_default_params(argv: list[str]) -> list[str]:
    """``argv`` with ``--ros-args --params-file <share>/config/refiner.yaml --`` inserted after the program
    name, unless ``argv`` already names a params file or the default file is missing. Later params files and
    ``-p`` overrides take precedence, so user arguments still win."""
    if "--params-file" in argv:
        return list(argv)
    default = node_params.default_params_file()
    if not default.is_file():
        return list(argv)
    return list(argv[:1]) + ["--ros-args", "--params-file", str(default), "--"] + list(argv[1:])


def main(args: list[str] | None = None) -> int:
    """Entry point of ``refiner`` / ``python -m spore_ros.node.refiner``; returns the exit status."""
    argv = list(sys.argv if args is None else args)
    rclpy.init(args=with_default_params(argv))
    node = None
    try:
        try:
            node = RefinerNode()
        except Exception as err:  # noqa: BLE001 - any start-up failure is a configuration error to the user
            print(f"refiner: cannot start: {type(err).__name__}: {err}", file=sys.stderr)
            return 2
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
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(status)
