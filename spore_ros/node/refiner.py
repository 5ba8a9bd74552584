"""The ``refiner`` ROS 2 node: synchronised depth + camera_info + masks + initial_poses in, refined poses,
per-object diagnostics and markers out.

The node holds no pose math and no message conversion: it wires rclpy to
:class:`spore_ros.pipeline.RefinePipeline` (the same object ``spore replay`` runs) through

- :class:`spore_ros.node.sync.ApproximateTimeSync` (approximate-time matching by stamp, reset on backwards jumps),
- :class:`spore_ros.node.sync.KeepLatestWorker` (refinement off the executor thread, one pending frame, replaced
  frames counted and reported),
- :class:`spore_ros.node.worker.ProcessRefiner` (``refiner.worker: process``, the default: the pipeline runs
  in a spawned worker process with its own GIL, so a CPU-heavy backend cannot keep the executor from taking
  messages; a dead worker is logged, its frame rejected as ``worker_died``, and the worker respawned),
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

import collections
import os
import sys
import threading
import time
from dataclasses import asdict
from typing import Any, Sequence

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseArray
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, Image
from visualization_msgs.msg import Marker, MarkerArray

from msg_bridge.diagnostics import ERROR, OK, WARN, node_status
from msg_bridge.headers import make_header
from msg_bridge.types import RCLPY_TYPES

from spore_ros import params as node_params
from spore_ros.node.qos import InputWatchdog, QosIncidents, make_qos, publisher_events, subscription_events
from spore_ros.node.worker import ProcessRefiner, WorkerConfig, WorkerDied, WorkerStopped
from spore_ros.node.sync import ApproximateTimeSync, KeepLatestWorker, stamp_to_ns

NODE_NAME = "spore_refiner"

#: input name (relative topic) -> message class, in synchroniser order
INPUT_TYPES: dict[str, type] = {
    "depth": Image,
    "camera_info": CameraInfo,
    "masks": Image,
    "initial_poses": PoseArray,
}
DEPTH, CAMERA_INFO, POSES = 0, 1, 3

#: output topic -> message class
OUTPUT_TYPES: dict[str, type] = {
    "refined_poses": PoseArray,
    "/diagnostics": DiagnosticArray,
    "refined_markers": MarkerArray,
    "plane": Marker,
}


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
        from spore_ros.pipeline import RefinePipeline, make_backend  # heavy imports after rclpy init

        self.params = node_params.declare(self)
        p = self.params
        log = self.get_logger()
        t0 = time.monotonic()
        self.worker_mode = "thread" if (registry is not None or backend is not None) else p.worker
        self.pipeline = None
        self._refiner_proc: ProcessRefiner | None = None
        if self.worker_mode == "process":
            spec = node_params.resolve_registry(p.registry)
            self._refiner_proc = ProcessRefiner(
                WorkerConfig(spec, p.backend, _backend_kwargs(p), asdict(_pipeline_params(p, self.get_name())),
                             nice=p.worker_nice, threads=p.worker_threads),
                log=log.info)
            info = self._refiner_proc.start()  # ValueError (bad registry / backend) -> start-up error
            log.info(f"objects.registry {p.registry!r} -> {spec}: {info['objects']} object models")
            backend_name = info["backend"]
        else:
            if registry is None:
                from spore_core.objects.model_io import load_registry

                spec = node_params.resolve_registry(p.registry)
                registry = load_registry(spec)
                log.info(f"objects.registry {p.registry!r} -> {spec}: {len(registry)} object models")
            if backend is None:
                backend = make_backend(p.backend, registry, **_backend_kwargs(p))
            self.pipeline = RefinePipeline(registry, backend, _pipeline_params(p, self.get_name()))
            backend_name = getattr(backend, "name", p.backend)
        self.registry = registry
        self._pipeline_epoch = 0  # synchroniser resets seen by the worker (see _process)
        log.info(f"backend {backend_name!r} ready in {time.monotonic() - t0:.1f} s (worker: {self.worker_mode})")

        self._lock = threading.Lock()  # guards the counters below
        self._frames_in = 0
        self._refined = 0
        self._rejected: collections.Counter[str] = collections.Counter()
        self._last_rejection: tuple[str, str, int] | None = None  # reason, detail, stamp_ns
        self._lost_inputs: collections.Counter[str] = collections.Counter()  # non-depth inputs left unmatched
        self._received: collections.Counter[str] = collections.Counter()  # messages per input, as delivered
        self._worker_deaths = 0
        self._depthless = 0  # initial_poses that left unmatched with no depth near their stamp
        self._arrivals: collections.deque[float] = collections.deque(maxlen=200)  # depth receive times, s
        self._latency_ms: collections.deque[float] = collections.deque(maxlen=100)
        self._refine_ms: collections.deque[float] = collections.deque(maxlen=100)

        names = list(INPUT_TYPES)
        self._sync = ApproximateTimeSync(
            len(names),
            queue_size=p.queue_size,
            slop_ns=int(round(p.slop_s * 1e9)),
            reset_backwards_ns=int(round(p.reset_backwards_s * 1e9)),
            callback=self._on_matched,
            on_discard=self._on_discard,
        )
        self._worker = KeepLatestWorker(self._process, on_replaced=self._on_replaced,
                                        on_error=self._on_worker_error, name="spore-refine")
        self._watchdog = InputWatchdog(names, p.watchdog_timeout_s)
        self._incidents = QosIncidents()
        warn = log.warning

        self._subs = {}
        for i, (name, cls) in enumerate(INPUT_TYPES.items()):
            q = p.qos[name]
            self._subs[name] = self.create_subscription(
                cls, name, lambda msg, i=i, name=name: self._on_input(i, name, msg),
                make_qos(q.reliability, q.depth),
                event_callbacks=subscription_events(name, warn, self._incidents),
            )
        out_qos = make_qos("reliable", p.output_qos_depth)
        self._pubs = {}
        for topic, cls in OUTPUT_TYPES.items():
            if (topic == "refined_markers" and p.marker_mode == "none") or (topic == "plane" and not p.publish_plane):
                continue
            self._pubs[topic] = self.create_publisher(
                cls, topic, out_qos, event_callbacks=publisher_events(topic, warn, self._incidents))
        self._diag_timer = self.create_timer(p.diagnostics_period_s, self._publish_node_status)
        self._watchdog_timer = self.create_timer(max(0.1, p.watchdog_timeout_s / 2), self._check_inputs)
        log.info(f"share dir {node_params.share_dir()}; module {__file__}")
        log.info(
            f"subscribed {', '.join(self._subs[n].topic_name for n in names)}; publishing "
            f"{', '.join(pub.topic_name for pub in self._pubs.values())}; slop {p.slop_s} s, queue {p.queue_size}"
        )

    # ------------------------------------------------------------------------------------------ inputs
    def _on_input(self, index: int, name: str, msg: Any) -> None:
        self._watchdog.note(name)
        with self._lock:
            self._received[name] += 1
            if index == DEPTH:
                self._frames_in += 1
                self._arrivals.append(time.monotonic())
        self._sync.add(index, stamp_to_ns(msg.header.stamp), msg)

    def _on_matched(self, depth: Any, info: Any, masks: Any, poses: Any) -> None:
        # runs on the executor thread, outside the synchroniser's lock; the worker does the refinement
        self._worker.submit((depth, info, masks, poses, time.monotonic(), self._sync.stats().resets))

    def _on_discard(self, index: int, msg: Any, why: str, missing: tuple[int, ...]) -> None:
        names = list(INPUT_TYPES)
        if index != DEPTH:
            with self._lock:
                self._lost_inputs[f"{names[index]}.{why}"] += 1
                if index == POSES and DEPTH in missing and why not in ("duplicate", "out_of_order"):
                    # one initial_poses per frame: its depth image never reached this node (lost in
                    # transport, or never sent). Not in frames_in, so counted on its own.
                    self._depthless += 1
            return
        stamp = stamp_to_ns(msg.header.stamp)
        if why == "out_of_order":
            self._reject("stamp_out_of_order", f"depth stamp {stamp} ns is not newer than the last frame used", stamp)
        elif why == "duplicate":
            self._reject("duplicate_stamp", f"a second depth image with stamp {stamp} ns replaced the first", stamp)
        elif why == "reset":
            self._reject("stamp_reset", "stamps jumped backwards (looped replay?): synchroniser buffers cleared",
                         stamp)
        elif CAMERA_INFO in missing:
            self._reject("missing_camera_info",
                         f"no camera_info within {self.params.slop_s} s of depth stamp {stamp} ns", stamp)
        else:
            lacking = ", ".join(names[j] for j in missing) or "none (a better match won)"
            self._reject("unsynchronised", f"depth stamp {stamp} ns left the queue ({why}); missing: {lacking}",
                         stamp)

    def _on_replaced(self, item: Any) -> None:
        stamp = stamp_to_ns(item[0].header.stamp)
        self._reject("replaced", f"frame {stamp} ns replaced by a newer one while refining", stamp, log=False)

    def _on_worker_error(self, item: Any, err: BaseException) -> None:
        stamp = stamp_to_ns(item[0].header.stamp)
        self._reject("internal_error", f"{type(err).__name__}: {err}", stamp)

    def _reject(self, reason: str, detail: str, stamp_ns: int, log: bool = True) -> None:
        with self._lock:
            self._rejected[reason] += 1
            self._last_rejection = (reason, detail, stamp_ns)
        if log:
            self.get_logger().warning(f"frame {stamp_ns} ns rejected [{reason}]: {detail}",
                                      throttle_duration_sec=1.0)

    # ------------------------------------------------------------------------------------------ worker
    def _process(self, item: tuple[Any, Any, Any, Any, float, int]) -> None:
        depth, info, masks, poses, t_matched, epoch = item
        if self._refiner_proc is not None:
            got = self._refine_in_process((depth, info, masks, poses), epoch)
            if got is None:
                return
            ok, reason, detail, refine_ms, outputs = got
        else:
            if epoch != self._pipeline_epoch:
                # stamps jumped back (looped bag): the pipeline must forget the old last stamp, and only the
                # worker may tell it, after the frame of the old epoch it may still have been refining
                self.pipeline.reset()
                self._pipeline_epoch = epoch
            t0 = time.monotonic()
            res = self.pipeline.process(depth, info, masks, poses)
            refine_ms = (time.monotonic() - t0) * 1e3
            ok, reason, detail = res.ok, res.reason, res.detail
            outputs = self.pipeline.build_outputs(res, RCLPY_TYPES)
        if not ok:
            self._reject(str(reason), str(detail), stamp_to_ns(depth.header.stamp))
        else:
            with self._lock:
                self._refined += 1
                self._refine_ms.append(refine_ms)
                self._latency_ms.append((time.monotonic() - t_matched) * 1e3)
        if not self.context.ok():  # shut down while refining: nothing can be published any more
            return
        for topic, msg in outputs.items():
            pub = self._pubs.get(topic)
            if pub is not None and msg is not None:
                if topic == "/diagnostics":
                    self._merge_node_values(msg)
                pub.publish(msg)
        if not ok and "/diagnostics" not in outputs:
            self._publish_node_status()  # the rejection reaches /diagnostics now, not a period later

    def _refine_in_process(self, msgs: tuple[Any, Any, Any, Any], epoch: int
                           ) -> tuple[bool, str | None, str, float, dict[str, Any]] | None:
        """One frame through the worker process: (ok, reason, detail, refine_ms, outputs), or None when there is
        nothing to publish: the node is shutting down (the frame is dropped with its publishers), or the worker
        died with the frame (rejected here as ``worker_died``, and the worker respawned)."""
        from rclpy.serialization import deserialize_message

        worker = self._refiner_proc
        stamp = stamp_to_ns(msgs[0].header.stamp)
        try:
            if not worker.alive():
                if worker.pid is not None:  # died between frames: no frame lost, but a death all the same
                    with self._lock:
                        self._worker_deaths += 1
                    self.get_logger().error(f"refinement worker {worker.pid} died while idle (exit code "
                                            f"{worker.exitcode}); respawning it")
                worker.start()  # also retries a respawn that failed after an earlier death
            reply = worker.process(msgs, epoch)
        except WorkerStopped:
            return None
        except (WorkerDied, ValueError) as err:
            with self._lock:
                self._worker_deaths += 1
            self.get_logger().error(f"refinement worker died with frame {stamp} ns ({err}); respawning it")
            self._reject("worker_died", str(err), stamp, log=False)  # counted before the (seconds long) respawn
            if self.context.ok():
                self._publish_node_status()
            try:
                worker.start()
            except WorkerStopped:
                pass
            except Exception as start_err:  # noqa: BLE001 - retried with the next frame
                self.get_logger().error(f"refinement worker respawn failed: {start_err}")
            return None
        # outputs stay CDR bytes (published raw): turning a mesh MarkerArray back into Python objects here would
        # hold this process's GIL for tens of ms per frame, time the executor needs for taking input messages.
        # Only /diagnostics is decoded, to add the node's counters.
        outputs: dict[str, Any] = dict(reply.outputs)
        if "/diagnostics" in outputs:
            outputs["/diagnostics"] = deserialize_message(outputs["/diagnostics"], DiagnosticArray)
        return reply.ok, reply.reason, reply.detail, reply.refine_ms, outputs

    def _merge_node_values(self, msg: Any) -> None:
        """Add the node's counters to the pipeline's node status of a per-frame DiagnosticArray.

        Keys both report (``frames_in``) take the node's value: the pipeline (in the worker) only counts the
        frames that reached it, and one node status must not mean two things depending on who published it."""
        _, _, values = self._node_summary()
        for status in msg.status:
            if status.name == self.get_name():
                kept = [kv for kv in status.values if kv.key not in values]
                extra = node_status(RCLPY_TYPES, self.get_name(), OK, "", values)
                status.values = kept + list(extra.values)
                return

    # ------------------------------------------------------------------------------------------ status
    def _node_summary(self) -> tuple[int, str, dict[str, Any]]:
        sync = self._sync.stats()
        with self._lock:
            now = time.monotonic()
            recent = [t for t in self._arrivals if now - t <= 5.0]
            rate = (len(recent) - 1) / (recent[-1] - recent[0]) if len(recent) > 1 and recent[-1] > recent[0] else 0.0
            values: dict[str, Any] = {
                "frames_in": self._frames_in,
                "frames_refined": self._refined,
                "frames_rejected": sum(self._rejected.values()),
                "frames_replaced": self._rejected.get("replaced", 0),
                "input_rate_hz": f"{rate:.2f}",
                "latency_ms_mean": f"{_mean(self._latency_ms):.1f}",
                "latency_ms_last": f"{self._latency_ms[-1]:.1f}" if self._latency_ms else "",
                "refine_ms_mean": f"{_mean(self._refine_ms):.1f}",
                "sync_matched": sync.matched,
                "sync_resets": sync.resets,
                "worker": self.worker_mode,
                "worker_starts": self._refiner_proc.starts if self._refiner_proc is not None else 0,
                "worker_pid": (self._refiner_proc.pid or 0) if self._refiner_proc is not None else os.getpid(),
                "worker_deaths": self._worker_deaths,
                "frames_without_depth": self._depthless,
            }
            for name in INPUT_TYPES:
                values[f"received.{name}"] = self._received.get(name, 0)
            for reason, n in sorted(self._rejected.items()):
                values[f"rejected.{reason}"] = n
            for key, n in sorted(self._lost_inputs.items()):
                values[f"lost.{key}"] = n
            last = self._last_rejection
        for name, n in zip(INPUT_TYPES, sync.dropped):
            values[f"dropped.{name}"] = n
        for topic, (n, policy) in sorted(self._incidents.snapshot().items()):
            values[f"qos_incompatible.{topic}"] = f"{n} ({policy})"
        silent = sorted(self._watchdog.silent())
        values["silent_inputs"] = ",".join(silent)
        if last is not None:
            values["last_rejection.reason"], values["last_rejection.detail"], values["last_rejection.stamp_ns"] = (
                last[0], last[1], last[2])
        if self._incidents.snapshot():
            return ERROR, "incompatible QoS on " + ", ".join(sorted(self._incidents.snapshot())), values
        if silent:
            return WARN, "no input on " + ", ".join(silent), values
        if last is not None and last[0] != "replaced":
            return WARN, f"last frame rejected: {last[0]}", values
        return OK, "running", values

    def _publish_node_status(self) -> None:
        pub = self._pubs.get("/diagnostics")
        if pub is None:
            return
        level, message, values = self._node_summary()
        # not derived from an input frame, so the node clock is the right stamp here (as diagnostic_updater)
        header = make_header(RCLPY_TYPES, self.get_clock().now().nanoseconds, "")
        msg = DiagnosticArray(header=header, status=[node_status(RCLPY_TYPES, self.get_name(), level, message,
                                                                 values)])
        pub.publish(msg)

    def _check_inputs(self) -> None:
        silent = self._watchdog.silent()
        if not silent:
            return
        counts = self._watchdog.counts()
        parts = []
        for name, age in sorted(silent.items()):
            topic = self._subs[name].topic_name
            n_pub = self.count_publishers(topic)
            if n_pub == 0:
                why = "no publisher"
            elif counts[name] == 0:
                why = f"{n_pub} publisher(s) but nothing received yet (QoS, type or stamps?)"
            else:
                why = f"{n_pub} publisher(s), {counts[name]} message(s) received before"
            since = "since start" if counts[name] == 0 else "since the last one"
            parts.append(f"'{topic}' silent for {age:.1f} s {since}: {why}")
        self.get_logger().warning("inputs without messages: " + "; ".join(parts),
                                  throttle_duration_sec=self.params.watchdog_timeout_s)

    def destroy_node(self) -> None:
        # a shutdown (SIGINT / SIGTERM) must not wait for a refinement that can take seconds: the worker process
        # is told to stop and killed after 0.3 s, the worker thread is a daemon, and a frame still refining is
        # dropped (its publishers are gone anyway)
        if self._refiner_proc is not None:
            self._refiner_proc.close(timeout_s=0.3)
        self._worker.stop(timeout_s=0.5)
        if not self._worker.idle():
            self.get_logger().warning("shutting down while a frame is being refined: its result is dropped")
        super().destroy_node()


def _mean(values: Sequence[float]) -> float:
    return float(sum(values) / len(values)) if values else 0.0


def _backend_kwargs(p: node_params.NodeParams) -> dict[str, Any]:
    # backend-specific settings (ICP iterations, thresholds) live in the backends' own config files
    kwargs: dict[str, Any] = {"device": p.device}
    if p.weights:
        kwargs["weights"] = p.weights
    return kwargs


def _pipeline_params(p: node_params.NodeParams, node_name: str) -> Any:
    from spore_ros.pipeline import PipelineParams

    return PipelineParams(
        max_pixels=p.max_pixels,
        min_mask_pixels=p.min_mask_pixels,
        marker_mode=p.marker_mode,
        publish_plane=p.publish_plane,
        node_name=node_name,
    )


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
