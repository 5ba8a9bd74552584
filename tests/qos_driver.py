"""A camera driver for the QoS tests, run as its own process so that it has Fast DDS's defaults (no profile: what
drivers ship; Fast DDS reads the profile once per process): publishes ``--count`` 640 x 480 16UC1 depth images at
``--rate`` Hz with ``--reliability`` once the refiner's /depth subscription has matched it with the reliability
``--wait-for`` (the node's subscription as the graph reports it), and prints ``{"published": n}``.

    python tests/qos_driver.py --domain 42 --reliability reliable --count 20 --rate 10 --wait-for reliable
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

if os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE") == "":  # "no profile": Fast DDS's defaults
    os.environ.pop("FASTRTPS_DEFAULT_PROFILES_FILE")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--domain", type=int, required=True)
    ap.add_argument("--reliability", choices=("reliable", "best_effort"), default="reliable")
    ap.add_argument("--count", type=int, default=20)
    ap.add_argument("--rate", type=float, default=10.0)
    ap.add_argument("--wait-for", choices=("reliable", "best_effort"), default="reliable")
    ap.add_argument("--timeout", type=float, default=30.0)
    a = ap.parse_args()

    import rclpy
    from rclpy.qos import ReliabilityPolicy
    from sensor_msgs.msg import Image

    from spore_ros.node.qos import make_qos

    rclpy.init(domain_id=a.domain)
    node = rclpy.create_node("spore_qos_test_driver")
    pub = node.create_publisher(Image, "/depth", make_qos(a.reliability, 5))
    want = ReliabilityPolicy.RELIABLE if a.wait_for == "reliable" else ReliabilityPolicy.BEST_EFFORT

    def ready() -> bool:
        subs = node.get_subscriptions_info_by_topic("/depth")
        return pub.get_subscription_count() > 0 and bool(subs) and all(s.qos_profile.reliability == want for s in subs)

    deadline = time.monotonic() + a.timeout
    while not ready():
        if time.monotonic() > deadline:
            print(json.dumps({"published": 0, "error": "no matching /depth subscription"}))
            return 1
        rclpy.spin_once(node, timeout_sec=0.05)
    img = Image(height=480, width=640, encoding="16UC1", step=1280, data=bytes(640 * 480 * 2))
    img.header.frame_id = "camera"
    t0 = time.monotonic()
    for n in range(a.count):
        img.header.stamp.sec, img.header.stamp.nanosec = divmod(time.time_ns(), 1_000_000_000)
        pub.publish(img)
        rclpy.spin_once(node, timeout_sec=max(0.0, t0 + (n + 1) / a.rate - time.monotonic()))
    for _ in range(20):  # a reliable writer resends what a reader missed: keep the participant up a moment
        rclpy.spin_once(node, timeout_sec=0.05)
    print(json.dumps({"published": a.count}), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
