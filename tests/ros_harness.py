"""Test harness for the real-middleware tests: an isolated ROS graph (LOCALHOST discovery, a random domain id),
the refiner started as a separate process, and an in-test rclpy node that plays bag frames into it and
records what comes back.

Bag messages (rosbags dataclasses) are re-serialised to CDR and deserialised as rclpy messages, so the node
receives byte-for-byte what the bag holds; bad inputs are made by editing those rclpy messages.
"""

from __future__ import annotations

import contextlib
import os
import random
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.serialization import deserialize_message

from msg_bridge.contract import (
    BAG_EXTRAS,
    GROUND_TRUTH,
    NODE_NAME,
    OUTPUTS,
    TOPIC_DIAGNOSTICS,
    TOPIC_REFINED_POSES,
    inputs,
)
from msg_bridge.diagnostics import diagnostics_to_dicts
from msg_bridge.types import RCLPY_TYPES
from spore_ros.node.qos import make_qos

ROOT = Path(__file__).resolve().parents[1]
BAG = Path(os.environ.get("SPORE_DEMO_BAG", ROOT / "bags" / "demo.mcap"))
#: the node's Fast DDS profile (large shared-memory segment). The segment belongs to the *sending* participant, so
#: the in-test publishers need it as much as the node: without it a best-effort subscription loses 20-60 % of
#: 600 KB+ images (docs/ros_interface.md). Fast DDS reads it once per process, at the first participant, so it is
#: set when this module is imported (collection time, before any test creates a participant); child processes
#: inherit it through ros_env().
FASTDDS_PROFILE = ROOT / "config" / "fastdds.xml"
os.environ.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(FASTDDS_PROFILE))


def input_classes(objects: str = "initial_poses") -> dict[str, type]:
    """Input name -> rclpy message class, in synchroniser order, the objects from ``objects`` (``inputs.objects``)."""
    return {name: RCLPY_TYPES.cls(typename) for name, typename in inputs(objects).items()}


#: input name -> rclpy message class of the default inputs, in synchroniser order (from the topic contract)
INPUT_CLASSES: dict[str, type] = input_classes()


def pick_domain_id() -> int:
    """A random ROS domain id (1..100) so that concurrent test runs on this machine do not hear each other; under
    pytest-xdist each test process draws from its own share of the range, so the suite's workers never meet."""
    lo, hi = 1, 100
    worker = os.environ.get("PYTEST_XDIST_WORKER", "")  # "gw0", "gw1", ...
    if worker.startswith("gw"):
        share = max(1, (hi - lo + 1) // int(os.environ["PYTEST_XDIST_WORKER_COUNT"]))
        lo += share * int(worker[2:])
        hi = lo + share - 1
    return random.SystemRandom().randint(lo, hi)


def ros_env(domain_id: int) -> dict[str, str]:
    """Environment for a child ROS process on the isolated graph."""
    env = dict(os.environ)
    env.update(ROS_DOMAIN_ID=str(domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONUNBUFFERED="1")
    env.pop("ROS_STATIC_PEERS", None)
    return env


def bag_frames(path: Path = BAG) -> list[Any]:
    """Complete :class:`spore_ros.tools.bag_io.BagFrame` s of the bundled bag, in stamp order."""
    from spore_ros.tools.bag_io import read_frames

    frames = [f for f in read_frames(path) if f.complete]
    if not frames:
        raise AssertionError(f"{path} has no complete frames")
    return frames


def to_rclpy(msg: Any, cls: type) -> Any:
    """rosbags message -> rclpy message of ``cls`` via CDR (the bytes a bag player would send)."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    return deserialize_message(bytes(store.serialize_cdr(msg, msg.__msgtype__)), cls)


def frame_msgs(bf: Any) -> dict[str, Any]:
    """role -> rclpy message for the four inputs of a bag frame (plus ground_truth_poses when present)."""
    out = {role: to_rclpy(getattr(bf, role), cls) for role, cls in INPUT_CLASSES.items()}
    if bf.ground_truth_poses is not None:
        out[GROUND_TRUTH] = to_rclpy(bf.ground_truth_poses, RCLPY_TYPES.cls(BAG_EXTRAS[GROUND_TRUTH]))
    return out


def set_stamp(msgs: dict[str, Any], stamp_ns: int) -> dict[str, Any]:
    """Give every message of a frame the header stamp ``stamp_ns`` (in place; returns ``msgs``)."""
    for m in msgs.values():
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return msgs


def stamp_ns(msg: Any) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def run_refiner(env: dict[str, str], ros_args: list[str], timeout_s: float = 90.0) -> subprocess.CompletedProcess:
    """``python -m spore_ros.node.refiner --ros-args ...`` run to its end (a start-up error), output captured."""
    return subprocess.run(
        [sys.executable, "-m", "spore_ros.node.refiner", "--ros-args", *ros_args],
        env=env,
        cwd=str(ROOT),
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )


def wait_until(pred: Callable[[], Any], timeout_s: float, what: str, poll_s: float = 0.05) -> Any:
    """``pred()`` every ``poll_s`` until it is true (returned), or AssertionError after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = pred()
        if got:
            return got
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def now_ns() -> int:
    """The node's clock (system time, no use_sim_time) in nanoseconds: stamps that are not stale."""
    return time.time_ns()


class RefinerProcess:
    """``python -m spore_ros.node.refiner`` as a child process with its output in a log file."""

    def __init__(
        self,
        log_path: Path,
        env: dict[str, str],
        ros_args: list[str],
        cmd: list[str] | None = None,
        shell_prefix: str | None = None,
        cwd: Path = ROOT,
    ) -> None:
        self.log_path = log_path
        self._log = open(log_path, "wb")  # noqa: SIM115 - closed by stop()
        argv = (cmd or [sys.executable, "-m", "spore_ros.node.refiner"]) + (
            ["--ros-args", *ros_args] if ros_args else []
        )
        if shell_prefix is not None:  # e.g. "source install/setup.bash &&"
            import shlex

            argv = ["bash", "-c", f"{shell_prefix} exec {' '.join(shlex.quote(a) for a in argv)}"]
        self.proc = subprocess.Popen(
            argv, env=env, stdout=self._log, stderr=subprocess.STDOUT, cwd=str(cwd), start_new_session=True
        )

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait_log(self, pattern: str, timeout_s: float) -> re.Match:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            m = re.search(pattern, self.log())
            if m:
                return m
            if self.proc.poll() is not None:
                raise AssertionError(f"refiner exited with {self.proc.returncode} before {pattern!r}:\n{self.log()}")
            time.sleep(0.2)
        raise AssertionError(f"no {pattern!r} in the refiner log within {timeout_s} s:\n{self.log()}")

    def stop(self, timeout_s: float = 15.0) -> int:
        """SIGINT (as Ctrl-C), then SIGKILL if it hangs; returns the exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._log.close()
        return int(self.proc.returncode)


class Harness:
    """In-test ROS node on its own context: input publishers and output recorders."""

    def __init__(self, domain_id: int, namespace: str = "", objects: str = "initial_poses") -> None:
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=domain_id)
        self.node = rclpy.create_node("spore_test_harness", namespace=namespace or None, context=self.ctx)
        qos = make_qos("reliable", 10)
        self.inputs = input_classes(objects)
        self.pubs = {r: self.node.create_publisher(c, r, qos) for r, c in self.inputs.items()}
        self._lock = threading.RLock()  # wait() predicates call the accessors below, which take it again
        self.poses: list[Any] = []
        self.diagnostics: list[Any] = []
        self.recorded: dict[str, list[Any]] = {}  # topic -> messages of the outputs :meth:`record` was asked for
        self.subs = [
            self.node.create_subscription(RCLPY_TYPES.cls(OUTPUTS[topic]), topic, self._rec(into), qos)
            for topic, into in ((TOPIC_REFINED_POSES, self.poses), (TOPIC_DIAGNOSTICS, self.diagnostics))
        ]
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self.executor.spin, daemon=True)
        self._thread.start()

    def record(self, topic: str, typename: str, depth: int = 10) -> list[Any]:
        """Record ``topic`` (message type ``typename``) with a reliable subscription of ``depth``: the list it fills."""
        into: list[Any] = []
        qos = make_qos("reliable", depth)
        self.subs.append(self.node.create_subscription(RCLPY_TYPES.cls(typename), topic, self._rec(into), qos))
        return into

    def _rec(self, into: list) -> Callable[[Any], None]:
        def cb(msg: Any) -> None:
            with self._lock:
                into.append(msg)

        return cb

    def wait(self, pred: Callable[[], Any], timeout_s: float, what: str) -> Any:
        """:func:`wait_until` with ``pred`` called under the recorders' lock."""

        def locked() -> Any:
            with self._lock:
                return pred()

        return wait_until(locked, timeout_s, what)

    def wait_connected(self, timeout_s: float = 30.0) -> None:
        """Until our input publishers have matched the refiner's subscriptions, and our refined_poses and /diagnostics
        subscriptions its publishers (matched, not only seen in the graph: a volatile publisher does not send a
        reader it has not matched yet what it published before). That the refiner's subscriptions have matched our
        publishers cannot be seen from here: the two sides of discovery complete at different times."""

        def ready() -> bool:
            return all(p.get_subscription_count() > 0 for p in self.pubs.values()) and all(
                s.get_publisher_count() > 0 for s in self.subs
            )

        self.wait(ready, timeout_s, "the refiner's subscriptions")

    def publish(self, msgs: dict[str, Any], roles: tuple[str, ...] | None = None) -> None:
        for r in self.inputs if roles is None else roles:
            self.pubs[r].publish(msgs[r])

    def poses_at(self, stamp: int) -> Any:
        return next((m for m in self.poses if stamp_ns(m) == stamp), None)

    def frame_diagnostics(self, stamp: int) -> list[dict[str, Any]] | None:
        """Statuses of the per-frame DiagnosticArray of ``stamp`` (node status first), or None."""
        for m in self.diagnostics:
            if stamp_ns(m) == stamp and len(m.status) > 1:
                return diagnostics_to_dicts(m)
        return None

    def node_values(self) -> dict[str, str]:
        """Values of the newest node status on /diagnostics ({} before the first)."""
        with self._lock:
            msgs = list(self.diagnostics)
        for m in reversed(msgs):
            for st in diagnostics_to_dicts(m):
                if st["name"] == NODE_NAME and "frames_in" in st["values"] and "silent_inputs" in st["values"]:
                    return st["values"]
        return {}

    def counter(self, key: str) -> int:
        return int(self.node_values().get(key, 0))

    def _node_statuses_since(self, start: int) -> int:
        """How many node statuses (the periodic DiagnosticArray with the node's counters) have come after the first
        ``start`` messages on /diagnostics."""
        with self._lock:
            msgs = self.diagnostics[start:]
        return sum(
            any(st["name"] == NODE_NAME and "frames_in" in st["values"] for st in diagnostics_to_dicts(m)) for m in msgs
        )

    def fresh_node_values(self, timeout_s: float) -> dict[str, str]:
        """Values of a node status the node composed after this call: two more statuses come (the first may have
        been on its way already), then the newest one."""
        with self._lock:
            start = len(self.diagnostics)
        self.wait(lambda: self._node_statuses_since(start) >= 2, timeout_s, "two more node statuses")
        return self.node_values()

    def publish_until(
        self, publish: Callable[[], Any], done: Callable[[], Any], what: str, every_s: float, timeout_s: float
    ) -> Any:
        """``publish()``, again every ``every_s`` until ``done()`` is true (returned) or ``timeout_s`` has passed.
        For best-effort subscriptions: a sample may be lost, or sent before the node's subscription has matched
        our publisher (which cannot be seen from this side), and a camera's stream shrugs that off by sending
        the next frame."""
        deadline = time.monotonic() + timeout_s
        while True:
            publish()
            try:
                return self.wait(done, min(every_s, max(0.1, deadline - time.monotonic())), what)
            except AssertionError:
                if time.monotonic() >= deadline:
                    raise

    def wait_counter(self, key: str, at_least: int, timeout_s: float) -> dict[str, str]:
        """The values of the first node status whose counter ``key`` is at least ``at_least``."""

        def reached() -> dict[str, str] | None:
            vals = self.node_values()
            return vals if vals and int(vals.get(key, 0)) >= at_least else None

        try:
            return wait_until(reached, timeout_s, key, poll_s=0.1)
        except AssertionError:
            raise AssertionError(
                f"{key} did not reach {at_least} within {timeout_s} s; last status {self.node_values()}"
            ) from None

    def call(self, srv_type: type, name: str, request: Any, timeout_s: float = 30.0) -> Any:
        """The response of service ``name`` (type ``srv_type``) to ``request``, waiting for the service first."""
        client = self.node.create_client(srv_type, name)
        try:
            if not client.wait_for_service(timeout_sec=timeout_s):
                raise AssertionError(f"no service {name} within {timeout_s} s")
            future = client.call_async(request)
            self.wait(future.done, timeout_s, f"the response of {name}")
            return future.result()
        finally:
            self.node.destroy_client(client)

    def set_parameters(self, node_name: str, values: dict[str, Any]) -> list[Any]:
        """``ros2 param set`` of each of ``values`` on the node ``node_name``: the SetParametersResult of each."""
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter

        request = SetParameters.Request(
            parameters=[Parameter(k, value=v).to_parameter_msg() for k, v in values.items()]
        )
        return list(self.call(SetParameters, f"/{node_name}/set_parameters", request).results)

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=2)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)


@contextlib.contextmanager
def refiner_session(
    log_dir: Path, ros_args: list[str], objects: str = "initial_poses", record: dict[str, str] | None = None
) -> Iterator[tuple[Harness, RefinerProcess]]:
    """A refiner process (``ros_args``) on a fresh isolated graph and a :class:`Harness` connected to it (inputs with
    the objects from ``objects``; ``record``: topic -> type of further outputs recorded, in ``harness.recorded``); at
    the end both are stopped, and the node must have exited 0 without a traceback."""
    domain = pick_domain_id()
    harness = Harness(domain, objects=objects)
    harness.recorded.update({t: harness.record(t, ty, 100) for t, ty in (record or {}).items()})
    proc = RefinerProcess(log_dir / "refiner.log", ros_env(domain), ros_args)
    try:
        proc.wait_log(r"subscribed /depth", 90)
        harness.wait_connected(30)
        yield harness, proc
    finally:
        harness.close()
        code = proc.stop()
        log = proc.log()
        assert code == 0, f"refiner exited with {code}:\n{log}"
        assert "Traceback" not in log, log
