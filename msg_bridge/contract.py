"""The node's topic contract, in one place: every input and output topic with its ROS 2 message type.

Names are relative to the node's namespace (remappable) except ``/diagnostics``, which is global by convention.
The rclpy node, the worker process, the bag reader and writer, the replay, the benchmarks and the tests all
take their topic names and types from here; ``MsgTypes.cls(type_name)`` gives the class for either world.
"""

from __future__ import annotations

from typing import NamedTuple

#: the node's default name, also the name of its own status on /diagnostics (replays use it too)
NODE_NAME = "spore_refiner"

#: the four synchronised inputs, in synchroniser order: name -> message type
INPUTS: dict[str, str] = {
    "depth": "sensor_msgs/msg/Image",
    "camera_info": "sensor_msgs/msg/CameraInfo",
    "masks": "sensor_msgs/msg/Image",
    "initial_poses": "geometry_msgs/msg/PoseArray",
}
#: indices of the inputs in synchroniser order
DEPTH, CAMERA_INFO, MASKS, INITIAL_POSES = range(4)
#: the name of the objects' role (the fourth input) in bags and bag frames, whichever input carries them
INITIAL_POSES_ROLE = "initial_poses"
#: where the objects come from, the fourth input (parameter ``inputs.objects``): ``initial_poses`` (one pose per
#: mask id, ascending) or ``detections`` (one Detection3D per instance: its mask label as ``id``, class hypotheses
#: with poses and scores; any number of instances of a class)
OBJECT_INPUTS: dict[str, str] = {
    "initial_poses": INPUTS["initial_poses"],
    "detections": "vision_msgs/msg/Detection3DArray",
}


def inputs(objects: str = "initial_poses") -> dict[str, str]:
    """The four synchronised inputs (name -> message type, synchroniser order) with the objects from ``objects``
    (a key of :data:`OBJECT_INPUTS`)."""
    if objects not in OBJECT_INPUTS:
        raise ValueError(f"objects input must be one of {list(OBJECT_INPUTS)}, got {objects!r}")
    names = [*list(INPUTS)[:INITIAL_POSES], objects]
    return {n: INPUTS.get(n) or OBJECT_INPUTS[n] for n in names}


TOPIC_REFINED_POSES = "refined_poses"
TOPIC_DIAGNOSTICS = "/diagnostics"
TOPIC_MARKERS = "refined_markers"
TOPIC_PLANE = "plane"

#: every output: topic -> message type (``build_outputs`` keys)
OUTPUTS: dict[str, str] = {
    TOPIC_REFINED_POSES: "geometry_msgs/msg/PoseArray",
    TOPIC_DIAGNOSTICS: "diagnostic_msgs/msg/DiagnosticArray",
    TOPIC_MARKERS: "visualization_msgs/msg/MarkerArray",
    TOPIC_PLANE: "visualization_msgs/msg/Marker",
}

TOPIC_DETECTIONS = "refined_detections"
#: one transform per refined object, camera frame -> ``<class>_<id>`` (parameter ``outputs.tf``)
TOPIC_TF = "/tf"
#: outputs whose message package may be missing (vision_msgs and tf2_msgs have no wheel: ``make install`` builds
#: them, a ROS install has ros-jazzy-vision-msgs and ros-jazzy-tf2-msgs): the node publishes them when the type
#: imports and says once at start when it cannot; bags always carry them (rosbags stores define the types)
OPTIONAL_OUTPUTS: dict[str, str] = {
    TOPIC_DETECTIONS: "vision_msgs/msg/Detection3DArray",
    TOPIC_TF: "tf2_msgs/msg/TFMessage",
}

#: bag-only topics (recordings and replays): ground truth and the static camera transform
GROUND_TRUTH = "ground_truth_poses"
TF_STATIC = "/tf_static"
BAG_EXTRAS: dict[str, str] = {
    GROUND_TRUTH: "geometry_msgs/msg/PoseArray",
    TF_STATIC: "tf2_msgs/msg/TFMessage",
}


class TopicQos(NamedTuple):
    """The QoS a topic is offered with: ``reliability`` "reliable" | "best_effort" (the spellings of the node's
    ``qos.*`` parameters), ``durability`` "volatile" | "transient_local", keep-last history of ``depth`` messages."""

    reliability: str
    durability: str
    depth: int


#: camera drivers' sensor-data QoS (REP 2003, rclpy's ``qos_profile_sensor_data``): images and camera_info
SENSOR_DATA_QOS = TopicQos("best_effort", "volatile", 5)
#: what the node's publishers offer (reliable, volatile, depth = the ``outputs.qos_depth`` default); detectors'
#: pose arrays and the bag-only ground truth likewise
RELIABLE_QOS = TopicQos("reliable", "volatile", 5)
#: tf2's static broadcaster: reliable, transient-local (latched), depth 1
TF_STATIC_QOS = TopicQos("reliable", "transient_local", 1)
#: tf2's broadcaster (and the node's /tf): reliable, volatile, depth 100
TF_QOS = TopicQos("reliable", "volatile", 100)

#: every topic of the contract -> the QoS bags record for it (rosbag2's ``offered_qos_profiles``: what
#: ``ros2 bag play`` offers when it republishes the topic); the node's default best-effort subscriptions accept
#: every one of them
TOPIC_QOS: dict[str, TopicQos] = {
    **dict.fromkeys(("depth", "camera_info", "masks"), SENSOR_DATA_QOS),
    **dict.fromkeys(OBJECT_INPUTS, RELIABLE_QOS),
    **dict.fromkeys((*OUTPUTS, *OPTIONAL_OUTPUTS), RELIABLE_QOS),
    TOPIC_TF: TF_QOS,
    GROUND_TRUTH: RELIABLE_QOS,
    TF_STATIC: TF_STATIC_QOS,
}


def bag_topic(name: str) -> str:
    """The topic a bag stores ``name`` under: relative names go to the root namespace (``depth`` -> ``/depth``)."""
    return name if name.startswith("/") else "/" + name


#: node status values the pipeline counts over its own life: it runs in the node's worker, so they restart with a
#: respawned worker, and the node adds the earlier workers' counts (``spore_ros.node.counters.WorkerTotals``)
LIFETIME_VALUES = frozenset(
    {
        "frames_ok",
        "rejected",
        "track.losses",
        "track.reinits",
        "track.late_reinits",
        "track.late_unrefined",
        "track.expired",
    }
)
#: ... and every value under these prefixes (per flag and per warning code)
LIFETIME_PREFIXES = ("passed_through.", "warnings.")


def is_lifetime_value(key: str) -> bool:
    """Whether node status value ``key`` is one of the pipeline's lifetime counts (:data:`LIFETIME_VALUES`,
    :data:`LIFETIME_PREFIXES`)."""
    return key in LIFETIME_VALUES or key.startswith(LIFETIME_PREFIXES)
