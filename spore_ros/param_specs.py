"""The refiner node's parameter table: one :class:`ParamSpec` (name, default, description, range or choices, dynamic
or not, the settings field it fills) per parameter, grouped by prefix, in declaration order. :data:`PARAM_SPECS` is
the whole table, and the one place a parameter is written:

- ``spore_ros.params`` builds :class:`~spore_ros.params.NodeParams` from it, validates values against it, declares
  it on a node and checks changes at run time (``dynamic`` ones only);
- ``spore_ros.tools.reference_docs`` writes it into docs/ros_interface.md and config/refiner.yaml.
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
        dynamic: a running node takes a new value (``ros2 param set``) from its next frame on; False: read at start
            only (the node refuses a change, naming the parameter).
        field: the :class:`~spore_ros.params.NodeParams` attribute that holds the value; None for the parameters
            composed into one (``qos.*`` into ``qos``, the tracking thresholds into ``tracking``).
    """

    name: str
    default: bool | int | float | str
    description: str
    lo: float | None = None
    hi: float | None = None
    choices: tuple[str, ...] | None = None
    dynamic: bool = False
    field: str | None = None


#: ``objects.registry`` and ``refiner.*``: what is refined, by which backend, where
REFINER_PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec(
        "objects.registry",
        "ycbv",
        "object set: 'ycbv' (built-in YCB-Video models) or a path to an objects YAML (ids, names, mesh "
        "files, units, symmetry classes); relative paths are resolved against the package share dir",
        field="registry",
    ),
    ParamSpec("refiner.backend", "spore_icp", "refinement backend", choices=BACKEND_NAMES, field="backend"),
    ParamSpec(
        "refiner.backend_config",
        "config/backends.yaml",
        "settings of every backend (YAML: backend name -> settings); relative paths are resolved "
        "against the package share dir",
        field="backend_config",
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
        field="hypotheses",
    ),
    ParamSpec("refiner.device", "cpu", "torch device of the learned backend, e.g. 'cpu' or 'cuda:0'", field="device"),
    ParamSpec(
        "refiner.weights",
        "",
        "safetensors weights of the learned backends ('' = those of refiner.backend_config)",
        field="weights",
    ),
    ParamSpec(
        "refiner.worker",
        "process",
        "where refinement runs: a spawned worker process (the executor keeps taking messages while a "
        "CPU-heavy backend holds the GIL) or a thread of the node process (debugging)",
        choices=WORKER_MODES,
        field="worker",
    ),
    ParamSpec(
        "refiner.worker_nice",
        10,
        "niceness added to the worker process: on a saturated CPU the node's middleware threads keep "
        "taking (and acknowledging) input messages ahead of refinement",
        0,
        19,
        field="worker_nice",
    ),
    ParamSpec(
        "refiner.worker_threads",
        0,
        "CPU threads of the worker process's numeric libraries (torch intra-op, OpenMP of Open3D and "
        "BLAS; refiner.worker 'process' only); 0 = automatic: half the cores, at least 1 (threads that wait "
        "for each other on cores the camera driver and the middleware also use refine far slower: 4.6 times on "
        "2 shared cores); -1 = the libraries' defaults (all cores)",
        -1,
        256,
        field="worker_threads",
    ),
    ParamSpec(
        "refiner.frame_timeout_s",
        30.0,
        "per-frame time budget, seconds (0 = none): a process worker still refining after this is killed "
        "and respawned, the frame counted 'timeout'; a thread worker cannot be killed, its frame is "
        "counted in frames_late",
        0.0,
        86400.0,
        dynamic=True,
        field="frame_timeout_s",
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
        field="objects_input",
    ),
    ParamSpec(
        "sync.queue_s",
        1.0,
        "seconds of stamps the synchroniser holds per input: a depth image waits this long (in stamps) for masks "
        "and initial_poses that come late (a detector up to 500 ms behind, with margin)",
        0.0,
        60.0,
        field="queue_s",
    ),
    ParamSpec(
        "sync.queue_max_messages",
        50,
        "most messages the synchroniser holds per input whatever sync.queue_s (memory: 50 depth images of "
        "1920 x 1200 float32 are 460 MB); beyond it the one that arrived first leaves",
        1,
        1000,
        field="queue_max_messages",
    ),
    ParamSpec(
        "sync.slop_s",
        0.0,
        "largest stamp spread of a synchronised set, seconds (inclusive); 0 = automatic: half the depth images' "
        "stamp period (median of the last 15 steps; 30 Hz until measured), at most 0.05",
        0.0,
        10.0,
        dynamic=True,
        field="slop_s",
    ),
    ParamSpec(
        "sync.reset_backwards_s",
        1.0,
        "stamps this far (s) behind the last matched frame are backwards: a run of them (3 in a row, or "
        "lasting this long in wall time) clears the buffers (looped bag replay); a single one is dropped "
        "as out of order",
        0.0,
        86400.0,
        field="reset_backwards_s",
    ),
    ParamSpec(
        "sync.max_future_s",
        1.0,
        "inputs stamped further than this ahead of the node clock on arrival (stamp - now, seconds) are dropped "
        "and counted (rejected.future_stamp, lost.<input>.future_stamp): published, they would hold every later "
        "frame out of order; 0 = no limit",
        0.0,
        86400.0,
        field="max_future_s",
    ),
    ParamSpec(
        "sync.max_input_age_s",
        5.0,
        "inputs whose stamp is older than this on arrival (node clock now - stamp, seconds) are dropped "
        "and counted (rejected.stale, lost.<input>.stale); 0 = no limit (replaying a bag without "
        "use_sim_time)",
        0.0,
        86400.0,
        dynamic=True,
        field="max_input_age_s",
    ),
    ParamSpec(
        "sync.camera_info",
        "latest",
        "'latest': the newest camera_info received for the depth image's frame_id is used (static or "
        "slower camera_info); 'stamp': camera_info is matched by stamp like the other inputs",
        choices=CAMERA_INFO_MODES,
        field="camera_info",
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
        dynamic=True,
        field="max_pixels",
    ),
    ParamSpec(
        "limits.min_mask_pixels",
        50,
        "objects with fewer valid mask pixels pass through unrefined and flagged",
        0,
        1 << 24,
        dynamic=True,
        field="min_mask_pixels",
    ),
    ParamSpec(
        "limits.max_objects",
        64,
        "frames whose mask holds more object ids are rejected (too_many_objects)",
        1,
        4096,
        dynamic=True,
        field="max_objects",
    ),
    ParamSpec(
        "limits.min_init_in_mask",
        0.1,
        "an object whose initial pose projects less than this share of its model into its own mask is "
        "reported init_outside_mask (poses in the wrong order, or far off)",
        0.0,
        1.0,
        dynamic=True,
        field="min_init_in_mask",
    ),
)

#: ``watchdog.*``, ``diagnostics.*``, ``outputs.*``: what the node reports and publishes
OUTPUT_PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec(
        "watchdog.timeout_s",
        3.0,
        "warn when an input has had no message for this long, seconds",
        0.1,
        3600.0,
        field="watchdog_timeout_s",
    ),
    ParamSpec(
        "diagnostics.period_s",
        1.0,
        "period of the node status on /diagnostics, seconds",
        0.05,
        60.0,
        field="diagnostics_period_s",
    ),
    ParamSpec(
        "outputs.marker_mode",
        "mesh",
        "refined_markers: each object as a mesh (TRIANGLE_LIST), its surface points, or not at all",
        choices=MARKER_MODES,
        dynamic=True,
        field="marker_mode",
    ),
    ParamSpec(
        "outputs.plane", True, "publish the support plane marker on 'plane'", dynamic=True, field="publish_plane"
    ),
    ParamSpec(
        "outputs.tf",
        "refined",
        "transforms on /tf, from the depth image's frame to '<class>_<id>' per object, stamped with the input "
        "stamp: of every refined object ('refined'), of the refined ones judged plausible ('plausible'), or none",
        choices=TF_MODES,
        dynamic=True,
        field="tf",
    ),
    ParamSpec(
        "outputs.qos_depth", 5, "QoS history depth of the publishers (reliable)", 1, 1000, field="output_qos_depth"
    ),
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
        field="tracking_backend",
    ),
    ParamSpec(
        "tracking.iterations",
        0,
        "policy steps of spore / spore_icp between detections (0 = none: spore_icp polishes the last pose "
        "alone; -1 = the backend's own), ICP iterations of icp (0 or -1 = its own): a pose from the last "
        "frame is close already",
        -1,
        1000,
        field="tracking_iterations",
    ),
    ParamSpec(
        "tracking.polish_iterations",
        4,
        "ICP polish iterations of spore_icp between detections, at its finest threshold only (0 = the "
        "backend's own iterations and stages)",
        0,
        1000,
        field="tracking_polish_iterations",
    ),
    ParamSpec(
        "tracking.mask_dilation_px",
        _TRACKING_DEFAULTS.mask_dilation_px,
        "pixels each silhouette rendered from the last poses grows by",
        0,
        100,
        dynamic=True,
    ),
    ParamSpec(
        "tracking.mask_depth_gate_m",
        _TRACKING_DEFAULTS.mask_depth_gate_m,
        "rendered-mask pixels are kept where the observed depth is within this of the rendering, metres",
        0.001,
        10.0,
        dynamic=True,
    ),
    ParamSpec(
        "tracking.min_score",
        _TRACKING_DEFAULTS.min_score,
        "a tracked pose with a lower rendering score is suspect",
        0.0,
        1.0,
        dynamic=True,
    ),
    ParamSpec(
        "tracking.max_step_m",
        _TRACKING_DEFAULTS.max_step_m,
        "a larger translation of a tracked object from its start (its "
        "last pose moved by the scene's motion) is suspect, metres",
        0.001,
        10.0,
        dynamic=True,
    ),
    ParamSpec(
        "tracking.max_step_deg",
        _TRACKING_DEFAULTS.max_step_deg,
        "a larger rotation of a tracked object from its start is suspect, degrees",
        0.1,
        180.0,
        dynamic=True,
    ),
    ParamSpec(
        "tracking.lost_statuses",
        ",".join(_TRACKING_DEFAULTS.lost_statuses),
        "comma-separated plausibility statuses that make a tracked pose suspect (intersecting, floating, "
        "unstable; '' = none)",
        dynamic=True,
    ),
    ParamSpec(
        "tracking.lost_after",
        _TRACKING_DEFAULTS.lost_after,
        "suspect frames in a row after which an object is lost",
        1,
        1000,
        dynamic=True,
    ),
    ParamSpec(
        "tracking.lost_timeout_s",
        _TRACKING_DEFAULTS.lost_timeout_s,
        "a lost object no detection names for this long (seconds of stamps) is reported a last time and then "
        "forgotten (counted in track.expired); 0 = never",
        0.0,
        86400.0,
        dynamic=True,
    ),
    ParamSpec(
        "tracking.sync_wait_s",
        0.1,
        "the node processes a depth frame without masks / initial_poses this long (seconds) after it "
        "arrived when nothing matched it",
        0.0,
        10.0,
        field="tracking_sync_wait_s",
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

#: parameters that are no longer declared -> what replaced them (a params file naming one is told)
RETIRED: dict[str, str] = {
    "sync.queue_size": "sync.queue_s (seconds of stamps per input, default 1.0) and sync.queue_max_messages "
    "(a memory cap, default 50): a count of messages is 167 ms at 30 Hz, too short for a late detector",
}
