"""The refiner node's parameters while it runs: ``ros2 param set`` (the SetParameters service) judged by the table
(:func:`spore_ros.params.change_problems`), the accepted change handed on, and the synchroniser retuned.

rclpy's callbacks, in the order it calls them for every set request:

1. pre-set (:func:`_as_floats`): an integer for a float parameter becomes that float (``ros2 param set ...
   limits.min_init_in_mask 1`` means 1.0), as the params file's YAML does at start;
2. on-set (:func:`_judge`): refused with the reason, each naming its parameter: unknown (with the nearest known
   name: the node is created with ``allow_undeclared_parameters`` so that rclpy's own "Invalid access to
   undeclared parameter(s): []" never reaches a user), read-only while the node runs ("read-only: restart the node
   to change X"), off its choices, a bad combination; a wrong type or a value out of range: rclpy's own check of
   the descriptor comes first and names the type or the range;
3. post-set: the accepted values (ROS name -> value) go to ``apply``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

from rcl_interfaces.msg import SetParametersResult
from rclpy.parameter import Parameter

from spore_ros import params as node_params
from spore_ros.node.static_sync import slop_of
from spore_ros.param_specs import SPEC_BY_NAME


def install(node: Any, *, live: Callable[[], bool], restart: str, apply: Callable[[dict[str, Any]], None]) -> None:
    """Judge and apply parameter changes on ``node`` (its parameters declared: :func:`spore_ros.params.declare_specs`).

    Args:
        live: True while a change to a read-only parameter must be refused (the node runs with it).
        restart: what takes a read-only parameter's new value, in the refusal ("restart the node").
        apply: called with the accepted changes of the refiner's own parameters (name -> value), after they are set.
    """
    node.add_pre_set_parameters_callback(_as_floats)
    node.add_on_set_parameters_callback(lambda ps: _judge(node, ps, live(), restart))
    node.add_post_set_parameters_callback(lambda ps: _apply(ps, apply))


def _as_floats(params: list[Parameter]) -> list[Parameter]:
    out = []
    for p in params:
        spec = SPEC_BY_NAME.get(p.name)
        if spec is not None and isinstance(spec.default, float) and p.type_ == Parameter.Type.INTEGER:
            p = Parameter(p.name, Parameter.Type.DOUBLE, float(p.value))
        out.append(p)
    return out


def _judge(node: Any, params: list[Parameter], live: bool, restart: str) -> SetParametersResult:
    changes = {p.name: p.value for p in params}
    problems = node_params.change_problems(node_params.current_values(node), changes, live=live, restart=restart)
    return SetParametersResult(successful=not problems, reason="; ".join(problems))


def _apply(params: list[Parameter], apply: Callable[[dict[str, Any]], None]) -> None:
    ours = {p.name: p.value for p in params if p.name in SPEC_BY_NAME}
    if ours:
        apply(ours)


def retune_sync(sync: Any, slop_s: float) -> None:
    """A new ``sync.slop_s`` (0 = automatic) for the synchroniser ``sync`` (:func:`spore_ros.node.static_sync.
    make_input_sync`: an ApproximateTimeSync, or a StaticInputSync around one), from the next arrival on; the late
    detections read the synchroniser's current slop."""
    sync.set_slop(slop_of(slop_s))


#: the parameters whose change can ask for a publisher the node did not make at start
OUTPUT_PARAMS: frozenset[str] = frozenset({"outputs.marker_mode", "outputs.plane", "outputs.tf"})


def outputs_changed(changes: Mapping[str, Any]) -> bool:
    """Whether ``changes`` touch what is published (:data:`OUTPUT_PARAMS`)."""
    return not OUTPUT_PARAMS.isdisjoint(changes)
