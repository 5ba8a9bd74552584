#!/usr/bin/env python3
"""Grasping-stack example: listen to the refiner, pick the most plausible, stable object, print a grasp target.

Subscribes ``refined_poses`` (geometry_msgs/PoseArray) and ``/diagnostics`` (diagnostic_msgs/DiagnosticArray),
pairs them by header stamp (the refiner stamps both with the input frame's stamp), and for every frame prints
the chosen object's position and orientation in the camera's optical frame plus a pre-grasp point 10 cm
towards the camera along the line of sight.

Choice: objects the refiner refined (``refined == "true"``) and classed ``plausible`` (feasible and stable on
its support); among them the highest rendering score, then the one closest to the camera (shortest reach). With
tracking on, an object the refiner reports lost (``track_state == "lost"``) is ``refined: false``: never chosen.

Run next to the refiner: ``python examples/grasp_target.py [--count N] [--ros-args ...]``.
"""

from __future__ import annotations

import argparse
import sys
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np

PREGRASP_OFFSET_M = 0.10


@dataclass(frozen=True)
class GraspTarget:
    """The chosen object of one frame.

    Attributes:
        stamp_ns: header stamp of the frame, nanoseconds.
        frame_id: optical frame the pose is expressed in.
        obj_id, name: object id and name from the diagnostics.
        score: rendering score in [0, 1], or None when the backend does not score.
        position: (3,) object origin in the camera frame, metres.
        orientation: (4,) unit quaternion x, y, z, w (camera-from-object).
        pregrasp: (3,) point ``PREGRASP_OFFSET_M`` in front of the object towards the camera, metres.
    """

    stamp_ns: int
    frame_id: str
    obj_id: int
    name: str
    score: float | None
    position: np.ndarray
    orientation: np.ndarray
    pregrasp: np.ndarray

    def describe(self) -> str:
        p, q, g = (
            np.array2string(v, precision=4, separator=", ") for v in (self.position, self.orientation, self.pregrasp)
        )
        score = "unscored" if self.score is None else f"score {self.score:.3f}"
        return (
            f"grasp target @ {self.stamp_ns}: object {self.obj_id} {self.name} (plausible, {score}) "
            f"at {p} m in {self.frame_id}, q {q}, pre-grasp {g}"
        )


def _stamp_ns(msg: Any) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def object_statuses(diag_msg: Any) -> list[dict[str, Any]]:
    """Per-object statuses of a refiner DiagnosticArray, in pose order (those carrying an ``object_id``)."""
    from msg_bridge.diagnostics import diagnostics_to_dicts

    return [s for s in diagnostics_to_dicts(diag_msg) if "object_id" in s["values"]]


def choose_target(poses_msg: Any, diag_msg: Any) -> GraspTarget | None:
    """The grasp target of one frame, or None when no object is refined and plausible.

    Raises ValueError when the two messages do not describe the same frame (stamp or object count differ).
    """
    if _stamp_ns(poses_msg) != _stamp_ns(diag_msg):
        raise ValueError(f"refined_poses stamp {_stamp_ns(poses_msg)} != diagnostics stamp {_stamp_ns(diag_msg)}")
    objects = object_statuses(diag_msg)
    if len(objects) != len(poses_msg.poses):
        raise ValueError(f"{len(poses_msg.poses)} refined poses but {len(objects)} object statuses")
    best: tuple[float, float, int] | None = None
    for i, s in enumerate(objects):
        v = s["values"]
        if v.get("plausibility") != "plausible" or v.get("refined") != "true":
            continue
        p = poses_msg.poses[i].position
        dist = float(np.linalg.norm([p.x, p.y, p.z]))
        score = float(v["score"]) if v.get("score") else -1.0
        key = (-score, dist, i)  # highest score, then nearest
        if best is None or key < best:
            best = key
    if best is None:
        return None
    i = best[2]
    v = objects[i]["values"]
    pose = poses_msg.poses[i]
    position = np.array([pose.position.x, pose.position.y, pose.position.z])
    orientation = np.array([pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w])
    towards_camera = -position / max(np.linalg.norm(position), 1e-9)
    return GraspTarget(
        stamp_ns=_stamp_ns(poses_msg),
        frame_id=str(poses_msg.header.frame_id),
        obj_id=int(v["object_id"]),
        name=v.get("name", ""),
        score=float(v["score"]) if v.get("score") else None,
        position=position,
        orientation=orientation,
        pregrasp=position + PREGRASP_OFFSET_M * towards_camera,
    )


def main(argv: list[str] | None = None) -> int:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseArray
    from rclpy.executors import ExternalShutdownException
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    argv = list(sys.argv if argv is None else argv)
    ros_argv = rclpy.utilities.remove_ros_args(argv)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=0, help="exit after this many frames (0 = run forever)")
    args = parser.parse_args(ros_argv[1:])
    rclpy.init(args=argv)
    node = rclpy.create_node("grasp_target")
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)  # the refiner publishes reliable
    pending: dict[str, dict[int, Any]] = {"poses": {}, "diag": {}}
    done = threading.Event()
    handled = [0]

    def on(kind: str, msg: Any) -> None:
        if kind == "diag" and not object_statuses(msg):
            return  # the periodic node status: no objects
        stamp = _stamp_ns(msg)
        pending[kind][stamp] = msg
        if stamp in pending["poses"] and stamp in pending["diag"]:
            poses, diag = pending["poses"].pop(stamp), pending["diag"].pop(stamp)
            for d in pending.values():  # older unpaired frames will never pair now
                for old in [t for t in d if t < stamp]:
                    del d[old]
            target = choose_target(poses, diag)
            print(target.describe() if target else f"no plausible, stable object in frame {stamp}", flush=True)
            handled[0] += 1
            if args.count and handled[0] >= args.count:
                done.set()

    node.create_subscription(PoseArray, "refined_poses", lambda m: on("poses", m), qos)
    node.create_subscription(DiagnosticArray, "/diagnostics", lambda m: on("diag", m), qos)
    try:
        while rclpy.ok() and not done.is_set():
            rclpy.spin_once(node, timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
