"""Input QoS: ``auto`` reliability follows the publishers (a reliable camera driver without the Fast DDS profile gets
its large images through), ``qos_overrides.<topic>.subscription.*`` change the subscription, and images that do not
arrive although their publisher sends them turn the node status WARN with the loss and the fix.

The ROS tests start the node as a process on an isolated graph and the driver as another process
(tests/qos_driver.py), which has Fast DDS's defaults: this test process has the profile (tests/ros_harness.py).
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import threading

import pytest
from ros_harness import ROOT, RefinerProcess, pick_domain_id, ros_env, run_refiner, wait_until

from msg_bridge.contract import NODE_NAME
from msg_bridge.diagnostics import WARN
from spore_ros.node.counters import NodeCounters
from spore_ros.node.qos import DeliveryCheck, adapt_reliability

NODE_ARGS = ["-p", "refiner.backend:=init", "-p", "refiner.worker:=thread", "-p", "diagnostics.period_s:=0.2"]


def test_adapt_reliability_is_reliable_only_when_every_publisher_offers_it():
    from rclpy.qos import ReliabilityPolicy as R

    assert adapt_reliability([]) == "best_effort"  # none yet: best effort hears both
    assert adapt_reliability([R.RELIABLE, R.RELIABLE]) == "reliable"
    assert adapt_reliability([R.RELIABLE, R.BEST_EFFORT]) == "best_effort"


def test_delivery_check_names_an_image_input_that_gets_few_of_its_messages():
    now = [0.0]
    check = DeliveryCheck(["depth", "camera_info"], {"depth": ("camera_info",)}, window_s=3.0, clock=lambda: now[0])
    for k in range(45):  # 15 Hz for 3 s: every camera_info, 3 depth images, 12 reported lost
        now[0] = k / 15
        check.delivered("camera_info")
        if k % 15 == 0:
            check.delivered("depth")
        if k % 4 == 0:
            check.lost("depth", 1)
    assert check.short() == {"depth": (3, 45)} and check.lost_total["depth"] == 12
    now[0] += 10.0  # the window moved on
    assert check.short() == {}


def test_node_status_warns_with_the_loss_and_the_fix():
    from types import SimpleNamespace

    line = "/depth: 1 publisher(s), 3 of 45 expected messages in 5 s (best_effort): set qos.depth.reliability ..."
    sync = SimpleNamespace(matched=0, resets=0, dropped=(0, 0, 0, 0))
    level, message, values = NodeCounters().summary(sync, {}, ["depth"], short=[line], transport={"qos.depth": "x"})
    assert level == WARN and "3 of 45" in message and "qos.depth.reliability" in message
    assert values["short_inputs"] == "/depth" and values["qos.depth"] == "x"


class _Observer:
    """An rclpy node on its own context (this process: the Fast DDS profile) that keeps the refiner's newest node
    status and looks at the graph."""

    def __init__(self, domain: int) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor

        from msg_bridge.diagnostics import diagnostics_to_dicts
        from spore_ros.node.qos import make_qos

        self._rclpy, self.ctx = rclpy, rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.node = rclpy.create_node("spore_qos_observer", context=self.ctx)
        self.status: dict = {}
        self._lock = threading.Lock()

        def on_diag(msg) -> None:
            for st in diagnostics_to_dicts(msg):
                if st["name"] == NODE_NAME and "frames_in" in st["values"]:
                    with self._lock:
                        self.status = st

        self.node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, make_qos("reliable", 10))
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        threading.Thread(target=self.executor.spin, daemon=True).start()

    def values(self) -> dict:
        with self._lock:
            return dict(self.status.get("values", {}))

    def depth_subscriptions(self) -> list:
        return [s for s in self.node.get_subscriptions_info_by_topic("/depth") if s.node_name == NODE_NAME]

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=2)
        self.node.destroy_node()
        self._rclpy.try_shutdown(context=self.ctx)


def _driver(domain: int, reliability: str, count: int, rate: float, wait_for: str) -> subprocess.CompletedProcess:
    env = ros_env(domain)
    env["FASTRTPS_DEFAULT_PROFILES_FILE"] = ""  # Fast DDS's defaults, as a camera driver ships
    args = ["--domain", str(domain), "--reliability", reliability, "--count", str(count), "--rate", str(rate)]
    return subprocess.run(
        [sys.executable, str(ROOT / "tests" / "qos_driver.py"), *args, "--wait-for", wait_for],
        env=env,
        cwd=str(ROOT),
        capture_output=True,
        text=True,
        timeout=60,
    )


@pytest.mark.ros
@pytest.mark.slow
def test_a_reliable_driver_without_the_profile_gets_its_depth_images_through_with_qos_auto(tmp_path):
    """640 x 480 16UC1 depth (614 KB, over Fast DDS's default 512 KiB segment) from a reliable publisher without the
    profile: a best-effort subscription loses about half of it here; ``auto`` subscribes reliable and gets it all."""
    domain = pick_domain_id()
    observer = _Observer(domain)
    proc = RefinerProcess(tmp_path / "refiner.log", ros_env(domain), [*NODE_ARGS, "-p", "sync.max_input_age_s:=0.0"])
    try:
        proc.wait_log(r"subscribed /depth", 90)
        assert "QoS depth auto (best_effort)" in proc.log()  # no publisher yet: best effort, which hears both
        wait_until(lambda: observer.values(), 30, "a node status")
        res = _driver(domain, "reliable", count=20, rate=10.0, wait_for="reliable")
        assert res.returncode == 0, res.stdout + res.stderr
        assert json.loads(res.stdout.splitlines()[-1])["published"] == 20
        vals = wait_until(
            lambda: (v := observer.values()) and int(v["received.depth"]) >= 18 and v, 15, "18 of 20 depth images"
        )
        assert vals["qos.depth"] == "reliable (auto)" and int(vals["received.depth"]) <= 20
        assert not any(k.startswith("qos_incompatible.") for k in vals)
    finally:
        observer.close()
        code = proc.stop()
    log = proc.log()
    assert code == 0 and "Traceback" not in log, log
    assert "input '/depth': 1 publisher(s), all reliable: subscribing reliable (qos.depth.reliability auto)" in log


@pytest.mark.ros
@pytest.mark.slow
def test_qos_overrides_change_the_input_subscription(tmp_path):
    """``-p qos_overrides./depth.subscription.reliability:=reliable`` (the ROS 2 way): the node's /depth subscription
    is reliable with no publisher at all (``auto`` would be best effort); the other inputs keep ``auto``."""
    domain = pick_domain_id()
    observer = _Observer(domain)
    args = [*NODE_ARGS, "-p", "qos_overrides./depth.subscription.reliability:=reliable"]
    proc = RefinerProcess(tmp_path / "refiner.log", ros_env(domain), args)
    try:
        proc.wait_log(r"subscribed /depth", 90)
        subs = wait_until(observer.depth_subscriptions, 30, "the refiner's /depth subscription")
        from rclpy.qos import ReliabilityPolicy

        assert [s.qos_profile.reliability for s in subs] == [ReliabilityPolicy.RELIABLE]
        cam = [s for s in observer.node.get_subscriptions_info_by_topic("/camera_info") if s.node_name == NODE_NAME]
        assert [s.qos_profile.reliability for s in cam] == [ReliabilityPolicy.BEST_EFFORT]
        vals = wait_until(observer.values, 30, "a node status")
        assert vals["qos.depth"] == "reliable" and vals["qos.camera_info"] == "best_effort (auto)"
    finally:
        observer.close()
        code = proc.stop()
    assert code == 0, proc.log()
    assert "QoS depth reliable, camera_info auto (best_effort)" in proc.log()


@pytest.mark.ros
@pytest.mark.slow
def test_a_qos_override_that_names_no_input_stops_the_node_naming_it():
    res = run_refiner(
        ros_env(pick_domain_id()), [*NODE_ARGS, "-p", "qos_overrides./detph.subscription.reliability:=reliable"]
    )
    assert res.returncode == 2, res.stdout + res.stderr
    assert "qos_overrides./detph.subscription.reliability names no input subscription" in res.stderr, res.stderr
    assert "Traceback" not in res.stderr


@pytest.mark.parametrize(
    "given,problem",
    [
        ({"/detph.subscription.reliability": "reliable"}, "names no input subscription"),
        ({"/depth.publisher.reliability": "reliable"}, "names no input subscription"),
        ({"/depth.subscription.reliability": "sometimes"}, "must be one of ['reliable', 'best_effort']"),
        ({"/depth.subscription.depth": 0}, "must be an int in [1, 1000]"),
    ],
)
def test_qos_overrides_outside_the_inputs_or_their_values_are_named(given, problem):
    from types import SimpleNamespace

    from spore_ros.node.topics import given_overrides

    node = SimpleNamespace(get_parameters_by_prefix=lambda _: {k: SimpleNamespace(value=v) for k, v in given.items()})
    with pytest.raises(ValueError, match=re.escape(problem)):
        given_overrides(node, {"depth": "/depth", "camera_info": "/camera_info"})
    ok = {"/depth.subscription.reliability": "reliable", "/depth.subscription.depth": 3}
    node = SimpleNamespace(get_parameters_by_prefix=lambda _: {k: SimpleNamespace(value=v) for k, v in ok.items()})
    assert given_overrides(node, {"depth": "/depth"}) == {"depth": {"reliability": "reliable", "depth": 3}}
