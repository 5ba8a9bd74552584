"""Parameters of the refiner node: the validated :class:`NodeParams` that the table of
:mod:`spore_ros.param_specs` (name, default, description, range or choices, dynamic or not, field) produces, and
where ``config/refiner.yaml`` lives.

The table is the single source of truth: :class:`NodeParams` has an attribute per entry with a ``field``;
:func:`declare` turns it into ROS parameters with descriptors (so ``ros2 param describe`` shows ranges, choices and
whether a running node takes a change), :func:`validate` / :func:`params_from_values` check a plain mapping and
list every problem at once, and :func:`change_problems` judges a change at run time (the node's on-set callback),
which keeps the rules testable without ROS.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, make_dataclass
from pathlib import Path
from typing import Any

from msg_bridge import contract
from spore_core.refine.backends import BACKEND_NAMES
from spore_core.tracking.state import TrackingParams
from spore_ros.param_specs import INPUTS, PARAM_SPECS, RETIRED, SPEC_BY_NAME, TRACKING_PARAMS, ParamSpec

PACKAGE = "spore_ros"

#: parameters every rclpy node may be given that are not the refiner's own (REP / rclpy standard)
ROS_STANDARD_PARAMS: tuple[str, ...] = ("use_sim_time", "start_type_description_service")
ROS_STANDARD_PREFIXES: tuple[str, ...] = ("qos_overrides.",)


def tracking_params(v: Mapping[str, Any]) -> TrackingParams | None:
    """TrackingParams of validated ``tracking.*`` values (each threshold of :data:`TRACKING_PARAMS` without a
    ``field`` fills the TrackingParams attribute of its name; ``limits.min_mask_pixels`` too); None when
    ``tracking.enabled`` is false."""
    if not v["tracking.enabled"]:
        return None
    given = {s.name.removeprefix("tracking."): v[s.name] for s in TRACKING_PARAMS if s.field is None}
    given.pop("enabled")
    given["lost_statuses"] = _statuses(given["lost_statuses"])
    return TrackingParams(**given, min_mask_pixels=v["limits.min_mask_pixels"])


def _statuses(text: str) -> tuple[str, ...]:
    """``tracking.lost_statuses`` as a tuple of names."""
    return tuple(x.strip() for x in text.split(",") if x.strip())


@dataclass(frozen=True)
class InputQos:
    """QoS of one input: ``reliability`` in :data:`spore_ros.param_specs.RELIABILITIES`, history ``depth`` >= 1."""

    reliability: str
    depth: int


def _inputs(self: Any) -> dict[str, str]:
    """The four synchronised inputs, name -> message type, with the objects from ``inputs.objects``."""
    return contract.inputs(self.objects_input)


def _node_params_class() -> type:
    """:class:`NodeParams`, made from the table: one attribute per :attr:`ParamSpec.field`, typed as its default."""
    specs = [s for s in PARAM_SPECS if s.field is not None]
    listed = "\n".join(f"        {s.field}: ``{s.name}``" for s in specs)
    doc = f"""Validated node parameters (SI units: seconds), made from :data:`spore_ros.param_specs.PARAM_SPECS`.

    Attributes:
{listed}
        qos: input name -> :class:`InputQos` (``qos.<input>.*``).
        tracking: :class:`TrackingParams` of the ``tracking.*`` thresholds, None = tracking off.
        values: every parameter by its ROS name (what :func:`with_values` starts from).
    """
    fields = [(s.field, type(s.default)) for s in specs]
    fields += [("qos", dict[str, InputQos]), ("tracking", TrackingParams | None), ("values", dict[str, Any])]
    namespace = {"__module__": __name__, "__doc__": doc, "inputs": property(_inputs)}
    return make_dataclass("NodeParams", fields, frozen=True, namespace=namespace)


#: the validated node parameters (a frozen dataclass): an attribute per table entry with a ``field``, plus ``qos``,
#: ``tracking``, ``values`` and the ``inputs`` property (``params.inputs``: name -> message type)
NodeParams = _node_params_class()


def _check(spec: ParamSpec, value: Any) -> Any:
    want = type(spec.default)
    if want is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)  # YAML writes 1 for 1.0
    if type(value) is not want:
        raise ValueError(f"parameter {spec.name} must be {want.__name__}, got {type(value).__name__} {_short(value)}")
    if spec.choices is not None and value not in spec.choices:
        raise ValueError(f"parameter {spec.name} must be one of {list(spec.choices)}, got {value!r}")
    if spec.lo is not None and not spec.lo <= value <= spec.hi:
        raise ValueError(f"parameter {spec.name} must be in [{spec.lo}, {spec.hi}], got {value!r}")
    return value


def _combination_problems(v: Mapping[str, Any]) -> list[str]:
    """What is wrong with values that are each valid, taken together (names missing from ``v`` are skipped)."""
    problems = []
    if "objects.registry" in v and not v["objects.registry"].strip():
        problems.append("parameter objects.registry must be 'ycbv' or a path to an objects YAML, got ''")
    if {"sync.reset_backwards_s", "sync.slop_s"} <= set(v) and v["sync.reset_backwards_s"] < v["sync.slop_s"]:
        problems.append(
            f"sync.reset_backwards_s ({v['sync.reset_backwards_s']}) must be >= sync.slop_s ({v['sync.slop_s']}): "
            "otherwise an ordinary late message inside the slop window would reset the synchroniser"
        )
    if {"sync.queue_s", "sync.slop_s"} <= set(v) and v["sync.queue_s"] < v["sync.slop_s"]:
        problems.append(
            f"sync.queue_s ({v['sync.queue_s']}) must be >= sync.slop_s ({v['sync.slop_s']}): a queue shorter "
            "than the slop drops messages that would match"
        )
    bad = sorted(set(_statuses(v.get("tracking.lost_statuses", ""))) - {"intersecting", "floating", "unstable"})
    if bad:
        problems.append(
            f"parameter tracking.lost_statuses: unknown status(es) {bad}; use intersecting, floating, unstable"
        )
    return problems


def validate(values: Mapping[str, Any]) -> tuple[Any, list[str]]:
    """``{name: value}`` (missing names take their defaults) -> (:class:`NodeParams` or None, problems): every
    unknown name, wrong type, value out of range or off its choices, and bad combination, each naming its
    parameter."""
    problems = [f"parameter {name} was replaced by {RETIRED[name]}" for name in values if name in RETIRED]
    problems += [
        f"unknown parameter {name}{_near(name)}" for name in values if name not in SPEC_BY_NAME and name not in RETIRED
    ]
    v: dict[str, Any] = {}
    for s in PARAM_SPECS:
        try:
            v[s.name] = _check(s, values.get(s.name, s.default))
        except ValueError as err:
            problems.append(str(err))
    problems += _combination_problems(v)
    if problems:
        return None, problems
    simple = {s.field: v[s.name] for s in PARAM_SPECS if s.field is not None}
    qos = {t: InputQos(v[f"qos.{t}.reliability"], v[f"qos.{t}.depth"]) for t in INPUTS}
    return NodeParams(**simple, qos=qos, tracking=tracking_params(v), values=v), []


def params_from_values(values: Mapping[str, Any]) -> Any:
    """Validate ``{name: value}`` (missing names take their defaults) -> :class:`NodeParams`.

    Raises ValueError listing every problem (:func:`validate`), each naming its parameter.
    """
    p, problems = validate(values)
    if problems:
        raise ValueError("bad parameters: " + "; ".join(problems))
    return p


def with_values(p: Any, changes: Mapping[str, Any]) -> Any:
    """:class:`NodeParams` ``p`` with the parameters ``changes`` (ROS name -> value) changed; ValueError as
    :func:`params_from_values`."""
    return params_from_values({**p.values, **changes})


def change_problems(current: Mapping[str, Any], changes: Mapping[str, Any], *, live: bool, restart: str) -> list[str]:
    """Why the parameter ``changes`` (name -> value) cannot be made on top of the ``current`` values (ROS name ->
    value), [] when they can: an unknown name (with the nearest known one), a read-only parameter while ``live``
    (the node runs: ``restart`` says what takes a new value, e.g. "restart the node"), a wrong type, a value out of
    range or off its choices, a bad combination. ROS-standard names (``use_sim_time``) are left to rclpy."""
    problems = []
    for name in changes:
        spec = SPEC_BY_NAME.get(name)
        if spec is None and not _standard(name):
            problems.append(f"unknown parameter {name}{_near(name)}")
        elif spec is not None and live and not spec.dynamic:
            problems.append(f"read-only: {restart} to change {name}")
    if problems:
        return problems
    ours = {k: x for k, x in changes.items() if k in SPEC_BY_NAME}
    return validate({**current, **ours})[1]


def _near(name: str) -> str:
    """`` (did you mean X?)`` for the known parameter nearest ``name``, or ""."""
    import difflib

    near = difflib.get_close_matches(name, list(SPEC_BY_NAME), n=1)
    return f" (did you mean {near[0]}?)" if near else ""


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
    values: dict[str, Any] = {}
    problems: list[str] = []
    for name, value in given.items():
        spec = SPEC_BY_NAME.get(name)
        if spec is None and name in RETIRED:
            problems.append(f"{source}parameter {name} was replaced by {RETIRED[name]}")
            continue
        if spec is None:
            if not _standard(name):
                problems.append(f"{source}unknown parameter {name}{_near(name)}")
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


#: what is said about a parameter's dynamics (``ros2 param describe``: additional constraints)
DYNAMIC_NOTE = "dynamic: a new value (ros2 param set) takes effect on the next frame"
READ_ONLY_NOTE = "read-only while the node runs: set it at start (params file, -p)"


def descriptor(spec: ParamSpec) -> Any:
    """The ``rcl_interfaces/ParameterDescriptor`` of ``spec``: description, choices and dynamics (additional
    constraints), numeric range (rclpy refuses a value outside it, naming it), the type of its default (rclpy
    refuses another). Not ``read_only``: the node's on-set callback refuses a change to a parameter that is not
    dynamic itself, saying how to change it (rclpy would only say 'Trying to set a read-only parameter')."""
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

    desc = spec.description + (f" (one of: {', '.join(spec.choices)})" if spec.choices is not None else "")
    d = ParameterDescriptor(description=desc, additional_constraints=DYNAMIC_NOTE if spec.dynamic else READ_ONLY_NOTE)
    if spec.lo is not None and isinstance(spec.default, int) and not isinstance(spec.default, bool):
        d.integer_range = [IntegerRange(from_value=int(spec.lo), to_value=int(spec.hi), step=0)]
    elif spec.lo is not None:
        d.floating_point_range = [FloatingPointRange(from_value=float(spec.lo), to_value=float(spec.hi), step=0.0)]
    return d


def declare_specs(node: Any) -> list[str]:
    """Declare every parameter of :data:`PARAM_SPECS` on an rclpy ``node`` with its :func:`descriptor`, at the value
    the node was given or its default; returns the problems of what it was given (unknown names, wrong types, values
    out of range or off their choices: each one declared at its default instead), all of them.

    The node must be created with ``automatically_declare_parameters_from_overrides=True``, so that every parameter
    it was given (params files, ``-p``, ``parameter_overrides``) is visible through ``get_parameters_by_prefix``;
    they are declared again here, typed."""
    given = {name: param.value for name, param in node.get_parameters_by_prefix("").items()}
    values, problems = check_given(given)
    for s in PARAM_SPECS:
        value = values.get(s.name, s.default)
        try:
            value = _check(s, value)
        except ValueError as err:
            problems.append(str(err))
            value = s.default
        if node.has_parameter(s.name):
            node.undeclare_parameter(s.name)  # declared from the overrides, untyped: declared again, typed
        node.declare_parameter(s.name, value, descriptor(s), ignore_override=True)
    return problems


def current_values(node: Any) -> dict[str, Any]:
    """The node's values of every parameter of :data:`PARAM_SPECS` (declared: :func:`declare_specs`)."""
    return {s.name: node.get_parameter(s.name).value for s in PARAM_SPECS}


def node_params(node: Any, given_problems: list[str] = ()) -> Any:
    """The validated :class:`NodeParams` of the node's current values. Raises one ValueError listing
    ``given_problems`` (:func:`declare_specs`) and every problem of the values together."""
    p, problems = validate(current_values(node))
    problems = list(dict.fromkeys([*given_problems, *problems]))
    if problems:
        raise ValueError("bad parameters: " + "; ".join(problems))
    return p


def declare(node: Any) -> Any:
    """:func:`declare_specs`, then :func:`node_params`: the validated values, or one ValueError naming every
    offending parameter."""
    return node_params(node, declare_specs(node))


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
) -> Any:
    """Node parameters for a command-line tool (``spore replay`` / ``eval`` / ``demo``): ``params_file`` (a node
    parameter file such as config/refiner.yaml, so that a bag is refined exactly as the node would; validated
    like the node's: an unknown or wrong-typed name is a ValueError naming it), then the explicit ``backend`` /
    ``device`` / ``hypotheses`` (``refiner.hypotheses``) on top.

    Raises:
        OSError: the file cannot be read; ValueError: invalid values.
    """
    if backend is not None and backend not in BACKEND_NAMES:
        raise ValueError(f"unknown backend {backend!r}; expected one of {list(BACKEND_NAMES)}")
    values = read_params_file(params_file) if params_file is not None else {}
    explicit = {"refiner.backend": backend, "refiner.device": device, "refiner.hypotheses": hypotheses}
    return params_from_values({**values, **{k: v for k, v in explicit.items() if v is not None}})
