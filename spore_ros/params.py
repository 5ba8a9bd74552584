"""Parameters of the refiner node: the validated :class:`NodeParams` that the table of
:mod:`spore_ros.param_specs` (name, default, description, range or choices) produces, and where
``config/refiner.yaml`` lives.

The table is the single source of truth: :func:`declare` turns it into ROS parameters with descriptors (so
``ros2 param describe`` shows ranges and rclpy rejects out-of-range overrides at start), and
:func:`params_from_values` validates a plain mapping, which keeps the rules testable without ROS.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from msg_bridge import contract
from spore_core.refine.backends import BACKEND_NAMES
from spore_core.tracking.state import TrackingParams
from spore_ros.param_specs import INPUTS, PARAM_SPECS, RETIRED, SPEC_BY_NAME, ParamSpec

PACKAGE = "spore_ros"

#: parameters every rclpy node may be given that are not the refiner's own (REP / rclpy standard)
ROS_STANDARD_PARAMS: tuple[str, ...] = ("use_sim_time", "start_type_description_service")
ROS_STANDARD_PREFIXES: tuple[str, ...] = ("qos_overrides.",)


def tracking_params(v: Mapping[str, Any]) -> TrackingParams | None:
    """TrackingParams of validated ``tracking.*`` values; None when ``tracking.enabled`` is false."""
    if not v["tracking.enabled"]:
        return None
    statuses = tuple(x.strip() for x in v["tracking.lost_statuses"].split(",") if x.strip())
    bad = sorted(set(statuses) - {"intersecting", "floating", "unstable"})
    if bad:
        raise ValueError(
            f"parameter tracking.lost_statuses: unknown status(es) {bad}; use intersecting, floating, unstable"
        )
    return TrackingParams(
        mask_dilation_px=v["tracking.mask_dilation_px"],
        mask_depth_gate_m=v["tracking.mask_depth_gate_m"],
        min_score=v["tracking.min_score"],
        max_step_m=v["tracking.max_step_m"],
        max_step_deg=v["tracking.max_step_deg"],
        lost_statuses=statuses,
        lost_after=v["tracking.lost_after"],
        lost_timeout_s=v["tracking.lost_timeout_s"],
    )


@dataclass(frozen=True)
class InputQos:
    """QoS of one input: ``reliability`` in :data:`spore_ros.param_specs.RELIABILITIES`, history ``depth`` >= 1."""

    reliability: str
    depth: int


@dataclass(frozen=True)
class NodeParams:
    """Validated node parameters (SI units: seconds)."""

    registry: str
    backend: str
    backend_config: str
    device: str
    weights: str
    worker: str
    worker_nice: int
    worker_threads: int
    frame_timeout_s: float
    queue_s: float
    queue_max_messages: int
    slop_s: float  #: 0 = automatic (:data:`spore_ros.node.approx_sync.AUTO_SLOP_FRACTION`)
    reset_backwards_s: float
    max_input_age_s: float
    camera_info: str
    max_pixels: int
    min_mask_pixels: int
    max_objects: int
    min_init_in_mask: float
    watchdog_timeout_s: float
    diagnostics_period_s: float
    marker_mode: str
    publish_plane: bool
    output_qos_depth: int
    qos: dict[str, InputQos]
    objects_input: str = "initial_poses"
    tf: str = "refined"
    hypotheses: int = 1
    tracking: TrackingParams | None = None  #: None = tracking off
    tracking_backend: str = ""  #: "" = backend
    tracking_iterations: int = -1  #: -1 = the backend's own
    tracking_polish_iterations: int = 0  #: 0 = the backend's own
    tracking_sync_wait_s: float = 0.1
    max_future_s: float = 1.0  #: 0 = no limit

    @property
    def inputs(self) -> dict[str, str]:
        """The four synchronised inputs, name -> message type, with the objects from ``inputs.objects``."""
        return contract.inputs(self.objects_input)


def _check(spec: ParamSpec, value: Any) -> Any:
    want = type(spec.default)
    if want is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)  # YAML writes 1 for 1.0
    if type(value) is not want:
        raise ValueError(f"parameter {spec.name} must be {want.__name__}, got {type(value).__name__} {value!r}")
    if spec.choices is not None and value not in spec.choices:
        raise ValueError(f"parameter {spec.name} must be one of {list(spec.choices)}, got {value!r}")
    if spec.lo is not None and not spec.lo <= value <= spec.hi:
        raise ValueError(f"parameter {spec.name} must be in [{spec.lo}, {spec.hi}], got {value!r}")
    return value


def params_from_values(values: Mapping[str, Any]) -> NodeParams:
    """Validate ``{name: value}`` (missing names take their defaults) -> :class:`NodeParams`.

    Raises ValueError naming the parameter for an unknown name, a wrong type, a value out of range or a bad
    combination.
    """
    retired = [f"{name} was replaced by {RETIRED[name]}" for name in sorted(set(values) & set(RETIRED))]
    if retired:
        raise ValueError("; ".join(retired))
    unknown = sorted(set(values) - set(SPEC_BY_NAME))
    if unknown:
        raise ValueError(f"unknown parameter(s) {unknown}; known: {sorted(SPEC_BY_NAME)}")
    v = {s.name: _check(s, values.get(s.name, s.default)) for s in PARAM_SPECS}
    if not v["objects.registry"].strip():
        raise ValueError("parameter objects.registry must be 'ycbv' or a path to an objects YAML, got ''")
    if v["sync.reset_backwards_s"] < v["sync.slop_s"]:
        raise ValueError(
            f"sync.reset_backwards_s ({v['sync.reset_backwards_s']}) must be >= sync.slop_s ({v['sync.slop_s']}): "
            "otherwise an ordinary late message inside the slop window would reset the synchroniser"
        )
    if v["sync.queue_s"] < v["sync.slop_s"]:
        raise ValueError(
            f"sync.queue_s ({v['sync.queue_s']}) must be >= sync.slop_s ({v['sync.slop_s']}): a queue shorter "
            "than the slop drops messages that would match"
        )
    return NodeParams(
        registry=v["objects.registry"],
        backend=v["refiner.backend"],
        backend_config=v["refiner.backend_config"],
        device=v["refiner.device"],
        weights=v["refiner.weights"],
        worker=v["refiner.worker"],
        worker_nice=v["refiner.worker_nice"],
        worker_threads=v["refiner.worker_threads"],
        frame_timeout_s=v["refiner.frame_timeout_s"],
        queue_s=v["sync.queue_s"],
        queue_max_messages=v["sync.queue_max_messages"],
        max_future_s=v["sync.max_future_s"],
        slop_s=v["sync.slop_s"],
        reset_backwards_s=v["sync.reset_backwards_s"],
        max_input_age_s=v["sync.max_input_age_s"],
        camera_info=v["sync.camera_info"],
        max_pixels=v["limits.max_pixels"],
        min_mask_pixels=v["limits.min_mask_pixels"],
        max_objects=v["limits.max_objects"],
        min_init_in_mask=v["limits.min_init_in_mask"],
        watchdog_timeout_s=v["watchdog.timeout_s"],
        diagnostics_period_s=v["diagnostics.period_s"],
        marker_mode=v["outputs.marker_mode"],
        publish_plane=v["outputs.plane"],
        output_qos_depth=v["outputs.qos_depth"],
        objects_input=v["inputs.objects"],
        tf=v["outputs.tf"],
        qos={t: InputQos(v[f"qos.{t}.reliability"], v[f"qos.{t}.depth"]) for t in INPUTS},
        hypotheses=v["refiner.hypotheses"],
        tracking=tracking_params(v),
        tracking_backend=v["tracking.backend"],
        tracking_iterations=v["tracking.iterations"],
        tracking_polish_iterations=v["tracking.polish_iterations"],
        tracking_sync_wait_s=v["tracking.sync_wait_s"],
    )


def _type_ok(spec: ParamSpec, value: Any) -> bool:
    want = type(spec.default)
    if want is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    return type(value) is want


def _standard(name: str) -> bool:
    return name in ROS_STANDARD_PARAMS or name.startswith(ROS_STANDARD_PREFIXES)


def check_given(given: Mapping[str, Any], source: str = "") -> tuple[dict[str, Any], list[str]]:
    """Sort parameter values given to the node (``name -> value``: its overrides) into the refiner's own, with
    the int that YAML writes for a whole float turned into that float, and the problems: names the refiner does not
    declare (with the nearest known name) and values of the wrong type. ROS-standard names (``use_sim_time``,
    ``qos_overrides.*``) are left to rclpy. ``source`` prefixes each problem (e.g. ``"-p "``)."""
    import difflib

    values: dict[str, Any] = {}
    problems: list[str] = []
    for name, value in given.items():
        spec = SPEC_BY_NAME.get(name)
        if spec is None and name in RETIRED:
            problems.append(f"{source}parameter {name} was replaced by {RETIRED[name]}")
            continue
        if spec is None:
            if not _standard(name):
                near = difflib.get_close_matches(name, list(SPEC_BY_NAME), n=1)
                hint = f" (did you mean {near[0]}?)" if near else ""
                problems.append(f"{source}unknown parameter {name}{hint}")
            continue
        if not _type_ok(spec, value):
            problems.append(
                f"{source}parameter {name} must be {type(spec.default).__name__}, "
                f"got {type(value).__name__} {_short(value)}"
            )
            continue
        values[name] = float(value) if isinstance(spec.default, float) else value
    return values, problems


def _short(value: Any, n: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= n else text[: n - 3] + "..."


def _rcl_value(text: str) -> Any:
    """A ``-p name:=value`` value typed as rcl types it (YAML scalars: bool words, integers, floats such as
    ``1e-2`` or ``.inf``, quoted or other text as strings, ``[...]`` as a list)."""
    import re

    t = text.strip()
    if t[:1] in ("'", '"'):
        return t[1:-1]
    if t[:1] == "[":
        return [t]
    if t.lower() in ("true", "yes", "on"):
        return True
    if t.lower() in ("false", "no", "off"):
        return False
    if re.fullmatch(r"[+-]?\d+", t):
        return int(t)
    try:
        return float(t.replace(".inf", "inf").replace(".nan", "nan"))
    except ValueError:
        return t


def command_line_problems(argv: list[str], node_name: str = contract.NODE_NAME) -> list[str]:
    """Problems of the ``-p`` / ``--param`` overrides in ``argv`` (inside ``--ros-args``) that apply to
    ``node_name``: unknown names and wrong types. Checked here because rcl drops a ``-p`` whose type differs from
    the same parameter in a params file without a word (``-p sync.slop_s:=fast`` with config/refiner.yaml)."""
    given: dict[str, Any] = {}
    in_ros, expect = False, False
    for arg in argv:
        if expect:
            expect = False
            target, sep, value = arg.partition(":=")
            node, colon, name = target.rpartition(":")
            if sep and (not colon or node.lstrip("/").split("/")[-1] == node_name):
                given[name] = _rcl_value(value)
        elif arg == "--ros-args":
            in_ros = True
        elif arg == "--":
            in_ros = False
        elif in_ros and arg in ("-p", "--param"):
            expect = True
    return check_given(given, "-p ")[1]


def declare(node: Any) -> NodeParams:
    """Declare every parameter of :data:`PARAM_SPECS` on an rclpy ``node`` (read-only, with descriptors) and
    return the validated values.

    The node must be created with ``automatically_declare_parameters_from_overrides=True``, so that every
    parameter it was given (params files, ``-p``, ``parameter_overrides``) is visible through the public
    ``get_parameters_by_prefix``: names the refiner does not know, wrong types, values out of range and bad
    combinations all raise one ValueError naming every offending parameter. The given values are then declared
    again with their descriptors (typed, ranged, read-only)."""
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

    given = {name: param.value for name, param in node.get_parameters_by_prefix("").items()}
    values, problems = check_given(given)
    if problems:
        raise ValueError("bad parameters: " + "; ".join(problems))
    result = params_from_values(values)
    for s in PARAM_SPECS:
        desc = s.description
        if s.choices is not None:
            desc += f" (one of: {', '.join(s.choices)})"
        d = ParameterDescriptor(description=desc, read_only=True)
        if s.lo is not None and isinstance(s.default, int) and not isinstance(s.default, bool):
            d.integer_range = [IntegerRange(from_value=int(s.lo), to_value=int(s.hi), step=0)]
        elif s.lo is not None:
            d.floating_point_range = [FloatingPointRange(from_value=float(s.lo), to_value=float(s.hi), step=0.0)]
        if node.has_parameter(s.name):
            node.undeclare_parameter(s.name)  # declared from the overrides, untyped: declared again, typed
        node.declare_parameter(s.name, values.get(s.name, s.default), d, ignore_override=True)
    return result


def share_dir() -> Path:
    """The installed ``share/spore_ros`` (ament index) when the package is installed, else the source tree."""
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

        try:
            return Path(get_package_share_directory(PACKAGE))
        except (PackageNotFoundError, ValueError, LookupError, OSError):  # OSError: AMENT_PREFIX_PATH unset
            pass
    except ImportError:
        pass
    return Path(__file__).resolve().parents[1]


def default_params_file() -> Path:
    """``config/refiner.yaml`` of :func:`share_dir`."""
    return share_dir() / "config" / "refiner.yaml"


def resolve_file(spec: str, what: str, base: Path | None = None) -> str:
    """A file parameter's path: as given when it exists relative to the working directory, else relative to
    ``base`` (default :func:`share_dir`, so an installed node finds its ``config/`` files). Raises ValueError
    naming the parameter ``what`` when neither exists."""
    p = Path(os.path.expanduser(spec))
    if p.is_file():
        return str(p.resolve())
    if not p.is_absolute():
        q = (base or share_dir()) / p
        if q.is_file():
            return str(q)
    raise ValueError(f"{what}: no file at {spec!r} (nor under {base or share_dir()})")


def resolve_registry(spec: str, base: Path | None = None) -> str:
    """``objects.registry``: ``'ycbv'`` stays, a YAML path is resolved by :func:`resolve_file`."""
    return spec if spec == "ycbv" else resolve_file(spec, "objects.registry", base)


def flatten(doc: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested mapping -> ``{"a.b.c": value}`` (ROS parameter names)."""
    flat: dict[str, Any] = {}
    for k, v in doc.items():
        if isinstance(v, Mapping):
            flat.update(flatten(v, f"{prefix}{k}."))
        else:
            flat[f"{prefix}{k}"] = v
    return flat


def read_params_file(path: str | Path) -> dict[str, Any]:
    """The parameters of a ROS 2 parameter file (``<node or /**>: {ros__parameters: {...}}``; a plain mapping is
    taken as the parameters themselves), flattened to ROS names. Raises OSError / ValueError."""
    from spore_core.yaml_io import read_yaml

    doc = read_yaml(path)
    doc = {} if doc is None else doc
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: expected a YAML mapping, got {type(doc).__name__}")
    sections = [v["ros__parameters"] for v in doc.values() if isinstance(v, dict) and "ros__parameters" in v]
    if len(sections) > 1:
        raise ValueError(f"{path}: parameters for {len(sections)} nodes; give a file with one")
    params = sections[0] if sections else doc
    if not isinstance(params, dict):
        raise ValueError(f"{path}: ros__parameters must be a mapping")
    return flatten(params)


def tool_params(
    params_file: str | Path | None, backend: str | None = None, device: str | None = None, hypotheses: int | None = None
) -> NodeParams:
    """Node parameters for a command-line tool (``spore replay`` / ``eval`` / ``demo``): ``params_file`` (a node
    parameter file such as config/refiner.yaml, so that a bag is refined exactly as the node would; validated
    like the node's: an unknown or wrong-typed name is a ValueError naming it), then the explicit ``backend`` /
    ``device`` / ``hypotheses`` (``refiner.hypotheses``) on top.

    Raises:
        OSError: the file cannot be read; ValueError: invalid values.
    """
    from dataclasses import replace

    p = params_from_values(read_params_file(params_file) if params_file is not None else {})
    overrides = {k: v for k, v in (("backend", backend), ("device", device)) if v is not None}
    if "backend" in overrides and overrides["backend"] not in BACKEND_NAMES:
        raise ValueError(f"unknown backend {backend!r}; expected one of {list(BACKEND_NAMES)}")
    if hypotheses is not None:
        overrides["hypotheses"] = _check(SPEC_BY_NAME["refiner.hypotheses"], hypotheses)
    return replace(p, **overrides)
