"""The refiner node's parameter table: one :class:`ParamSpec` (name, default, description, range or choices) per
parameter, grouped by prefix, in declaration order. :data:`PARAM_SPECS` is the whole table.

``spore_ros.params`` validates values against it and declares it on a node; ``spore_ros.tools.reference_docs``
writes it into docs/ros_interface.md.
"""

from __future__ import annotations

from dataclasses import dataclass

from msg_bridge import contract
from msg_bridge.outputs import MARKER_MODES, TF_MODES
from spore_core.refine.backends import BACKEND_NAMES
from spore_core.refine.hypotheses import MAX_HYPOTHESES
from spore_core.tracking.state import TrackingParams

#: every input topic: the four synchronised inputs (:data:`msg_bridge.contract.INPUTS`) and the alternative objects
#: input (:data:`msg_bridge.contract.OBJECT_INPUTS`)
INPUTS: tuple[str, ...] = tuple(dict.fromkeys((*contract.INPUTS, *contract.OBJECT_INPUTS)))

RELIABILITIES: tuple[str, ...] = ("reliable", "best_effort")
#: ``qos.<input>.reliability``: ``auto`` follows what the publishers offer (spore_ros.node.qos.adapt_reliability)
INPUT_RELIABILITIES: tuple[str, ...] = ("auto", *RELIABILITIES)
WORKER_MODES: tuple[str, ...] = ("process", "thread")
CAMERA_INFO_MODES: tuple[str, ...] = ("latest", "stamp")


@dataclass(frozen=True)
class ParamSpec:
    """One declared parameter.

    Attributes:
        name: dotted ROS parameter name.
        default: default value; its Python type is the parameter type (bool, int, float or str).
        description: shown by ``ros2 param describe``.
        lo, hi: inclusive numeric range, or None.
        choices: allowed string values, or None.
    """

    name: str
    default: bool | int | float | str
    description: str
    lo: float | None = None
    hi: float | None = None
    choices: tuple[str, ...] | None = None


#: ``objects.registry`` and ``refiner.*``: what is refined, by which backend, where
REFINER_PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec(
        "objects.registry",
        "ycbv",
        "object set: 'ycbv' (built-in YCB-Video models) or a path to an objects YAML (ids, names, mesh "
        "files, units, symmetry classes); relative paths are resolved against the package share dir",
    ),
    ParamSpec("refiner.backend", "spore_icp", "refinement backend", choices=BACKEND_NAMES),
    ParamSpec(
        "refiner.backend_config",
        "config/backends.yaml",
        "settings of every backend (YAML: backend name -> settings); relative paths are resolved "
        "against the package share dir",
    ),
    ParamSpec(
        "refiner.hypotheses",
        1,
        "starting poses refined per object (1 = the initial pose only); more adds its flips and quarter "
        "turns about the model's principal axes, refined as that many scenes, the pose chosen by "
        "rendering score per object, a candidate intersecting the table or an object all of whose "
        "hypotheses agree losing (spore_core/refine/hypotheses.py); each one more backend call per frame",
        1,
        MAX_HYPOTHESES,
    ),
    ParamSpec("refiner.device", "cpu", "torch device of the learned backend, e.g. 'cpu' or 'cuda:0'"),
    ParamSpec(
        "refiner.weights", "", "safetensors weights of the learned backends ('' = those of refiner.backend_config)"
    ),
    ParamSpec(
        "refiner.worker",
        "process",
        "where refinement runs: a spawned worker process (the executor keeps taking messages while a "
        "CPU-heavy backend holds the GIL) or a thread of the node process (debugging)",
        choices=WORKER_MODES,
    ),
    ParamSpec(
        "refiner.worker_nice",
        10,
        "niceness added to the worker process: on a saturated CPU the node's middleware threads keep "
        "taking (and acknowledging) input messages ahead of refinement",
        0,
        19,
    ),
    ParamSpec(
        "refiner.worker_threads",
        0,
        "CPU threads of the worker process's numeric libraries (torch intra-op, OpenMP of Open3D and "
        "BLAS; refiner.worker 'process' only); 0 = the libraries' defaults (all cores). On a machine "
        "shared with the camera driver and the middleware, 1 can refine faster than all cores fighting "
        "them",
        0,
        256,
    ),
    ParamSpec(
        "refiner.frame_timeout_s",
        30.0,
        "per-frame time budget, seconds (0 = none): a process worker still refining after this is killed "
        "and respawned, the frame counted 'timeout'; a thread worker cannot be killed, its frame is "
        "counted in frames_late",
        0.0,
        86400.0,
    ),
)

#: ``inputs.*`` and ``sync.*``: what the node subscribes to, and the approximate-time synchroniser
SYNC_PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec(
        "inputs.objects",
        "initial_poses",
        "where the objects come from: 'initial_poses' (geometry_msgs/PoseArray, one pose per mask id in "
        "ascending order) or 'detections' (vision_msgs/Detection3DArray: one Detection3D per instance, its id "
        "the instance's mask label, its results class hypotheses with poses and scores)",
        choices=tuple(contract.OBJECT_INPUTS),
    ),
    ParamSpec("sync.queue_size", 5, "approximate-time synchroniser queue length per input", 1, 100),
    ParamSpec("sync.slop_s", 0.05, "largest stamp spread of a synchronised set, seconds (inclusive)", 0.0, 10.0),
    ParamSpec(
        "sync.reset_backwards_s",
        1.0,
        "stamps this far (s) behind the last matched frame are backwards: a run of them (3 in a row, or "
        "lasting this long in wall time) clears the buffers (looped bag replay); a single one is dropped "
        "as out of order",
        0.0,
        86400.0,
    ),
    ParamSpec(
        "sync.max_input_age_s",
        5.0,
        "inputs whose stamp is older than this on arrival (node clock now - stamp, seconds) are dropped "
        "and counted (rejected.stale, lost.<input>.stale); 0 = no limit (replaying a bag without "
        "use_sim_time)",
        0.0,
        86400.0,
    ),
    ParamSpec(
        "sync.camera_info",
        "latest",
        "'latest': the newest camera_info received for the depth image's frame_id is used (static or "
        "slower camera_info); 'stamp': camera_info is matched by stamp like the other inputs",
        choices=CAMERA_INFO_MODES,
    ),
)

#: ``limits.*``: the input sizes accepted
LIMITS_PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec(
        "limits.max_pixels",
        1920 * 1200,
        "images with more pixels than this are rejected (default: 1920 x 1200 depth cameras)",
        1,
        1 << 30,
    ),
    ParamSpec(
        "limits.min_mask_pixels",
        50,
        "objects with fewer valid mask pixels pass through unrefined and flagged",
        0,
        1 << 24,
    ),
    ParamSpec(
        "limits.max_objects", 64, "frames whose mask holds more object ids are rejected (too_many_objects)", 1, 4096
    ),
    ParamSpec(
        "limits.min_init_in_mask",
        0.1,
        "an object whose initial pose projects less than this share of its model into its own mask is "
        "reported init_outside_mask (poses in the wrong order, or far off)",
        0.0,
        1.0,
    ),
)

#: ``watchdog.*``, ``diagnostics.*``, ``outputs.*``: what the node reports and publishes
OUTPUT_PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("watchdog.timeout_s", 3.0, "warn when an input has had no message for this long, seconds", 0.1, 3600.0),
    ParamSpec("diagnostics.period_s", 1.0, "period of the node status on /diagnostics, seconds", 0.05, 60.0),
    ParamSpec(
        "outputs.marker_mode",
        "mesh",
        "refined_markers: each object as a mesh (TRIANGLE_LIST), its surface points, or not at all",
        choices=MARKER_MODES,
    ),
    ParamSpec("outputs.plane", True, "publish the support plane marker on 'plane'"),
    ParamSpec(
        "outputs.tf",
        "refined",
        "transforms on /tf, from the depth image's frame to '<class>_<id>' per object, stamped with the input "
        "stamp: of every refined object ('refined'), of the refined ones judged plausible ('plausible'), or none",
        choices=TF_MODES,
    ),
    ParamSpec("outputs.qos_depth", 5, "QoS history depth of the publishers (reliable)", 1, 1000),
)

_TRACKING_DEFAULTS = TrackingParams()
#: ``tracking.*`` (spore_core.tracking.state.TrackingParams; docs/ros_interface.md "Tracking")
TRACKING_PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec(
        "tracking.enabled",
        False,
        "track between detections: a depth frame without initial_poses is refined from each object's last "
        "pose (mask rendered from the last poses when none comes), initial_poses re-initialise the ids they "
        "name, and each object is reported tracking / lost / reinitialised",
    ),
    ParamSpec(
        "tracking.backend",
        "",
        "backend of frames without detections ('' = refiner.backend)",
        choices=("",) + tuple(BACKEND_NAMES),
    ),
    ParamSpec(
        "tracking.iterations",
        0,
        "policy steps of spore / spore_icp between detections (0 = none: spore_icp polishes the last pose "
        "alone; -1 = the backend's own), ICP iterations of icp (0 or -1 = its own): a pose from the last "
        "frame is close already",
        -1,
        1000,
    ),
    ParamSpec(
        "tracking.polish_iterations",
        4,
        "ICP polish iterations of spore_icp between detections, at its finest threshold only (0 = the "
        "backend's own iterations and stages)",
        0,
        1000,
    ),
    ParamSpec(
        "tracking.mask_dilation_px",
        _TRACKING_DEFAULTS.mask_dilation_px,
        "pixels each silhouette rendered from the last poses grows by",
        0,
        100,
    ),
    ParamSpec(
        "tracking.mask_depth_gate_m",
        _TRACKING_DEFAULTS.mask_depth_gate_m,
        "rendered-mask pixels are kept where the observed depth is within this of the rendering, metres",
        0.001,
        10.0,
    ),
    ParamSpec(
        "tracking.min_score",
        _TRACKING_DEFAULTS.min_score,
        "a tracked pose with a lower rendering score is suspect",
        0.0,
        1.0,
    ),
    ParamSpec(
        "tracking.max_step_m",
        _TRACKING_DEFAULTS.max_step_m,
        "a larger translation of a tracked object from its start (its "
        "last pose moved by the scene's motion) is suspect, metres",
        0.001,
        10.0,
    ),
    ParamSpec(
        "tracking.max_step_deg",
        _TRACKING_DEFAULTS.max_step_deg,
        "a larger rotation of a tracked object from its start is suspect, degrees",
        0.1,
        180.0,
    ),
    ParamSpec(
        "tracking.lost_statuses",
        ",".join(_TRACKING_DEFAULTS.lost_statuses),
        "comma-separated plausibility statuses that make a tracked pose suspect (intersecting, floating, "
        "unstable; '' = none)",
    ),
    ParamSpec(
        "tracking.lost_after",
        _TRACKING_DEFAULTS.lost_after,
        "suspect frames in a row after which an object is lost",
        1,
        1000,
    ),
    ParamSpec(
        "tracking.lost_timeout_s",
        _TRACKING_DEFAULTS.lost_timeout_s,
        "a lost object no detection names for this long (seconds of stamps) is reported a last time and then "
        "forgotten (counted in track.expired); 0 = never",
        0.0,
        86400.0,
    ),
    ParamSpec(
        "tracking.sync_wait_s",
        0.1,
        "the node processes a depth frame without masks / initial_poses this long (seconds) after it "
        "arrived when nothing matched it",
        0.0,
        10.0,
    ),
)

#: ``qos.<input>.*``: reliability and history depth of each input subscription
QOS_PARAMS: tuple[ParamSpec, ...] = tuple(
    spec
    for topic in INPUTS
    for spec in (
        ParamSpec(
            f"qos.{topic}.reliability",
            "auto",
            f"QoS reliability of the '{topic}' input: auto = reliable while every publisher of the topic offers "
            "reliable (retransmitted fragments: large images arrive), else best effort (REP 2003's sensor-data "
            "QoS, hears both), re-checked as publishers come and go; reliable and best_effort stay fixed",
            choices=INPUT_RELIABILITIES,
        ),
        ParamSpec(f"qos.{topic}.depth", 5, f"QoS history depth of the '{topic}' input", 1, 1000),
    )
)

#: every parameter, in declaration order
PARAM_SPECS: tuple[ParamSpec, ...] = (
    *REFINER_PARAMS,
    *SYNC_PARAMS,
    *LIMITS_PARAMS,
    *OUTPUT_PARAMS,
    *TRACKING_PARAMS,
    *QOS_PARAMS,
)
SPEC_BY_NAME: dict[str, ParamSpec] = {s.name: s for s in PARAM_SPECS}
