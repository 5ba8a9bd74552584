"""``diagnostic_msgs/DiagnosticArray``: one status per refined object plus one status for the node.

Key names are stable (tools parse them): ``object_id``, ``name``, ``plausibility``, ``score``,
``chosen_iteration``, ``translation_change_mm``, ``rotation_change_deg``, ``refined``, ``note``,
``init_in_mask``, ``warnings``, and ``track_state`` (tracking on only: ``tracking``, ``lost`` or
``reinitialised``; a lost object's status is WARN).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from msg_bridge.types import MsgTypes, byte_value

OK, WARN, ERROR, STALE = 0, 1, 2, 3
LEVEL_NAMES = {OK: "OK", WARN: "WARN", ERROR: "ERROR", STALE: "STALE"}


class DiagnosticsError(ValueError):
    """A diagnostics message that does not follow this module's layout."""


@dataclass(frozen=True)
class ObjectDiagnostic:
    """What the diagnostics report about one object of a frame.

    Attributes:
        obj_id: object id.
        name: object name, e.g. "002_master_chef_can".
        plausibility: plausibility status ("plausible", "unstable", "floating", "intersecting", "unknown").
        score: rendering-based score of the returned pose in [0, 1], or None when not scored.
        chosen_iteration: iteration whose pose was returned (0 = initial pose).
        translation_change_mm: |t_refined - t_init| in millimetres.
        rotation_change_deg: angle of R_refined R_init^T in degrees.
        refined: False when the object was passed through unrefined.
        note: why it was passed through ("" otherwise).
        init_in_mask: share of the model projected under the initial pose that falls inside the object's mask
            (None when unknown).
        warnings: codes of what looks wrong with the input of this object (e.g. "init_outside_mask").
        track_state: tracking state ("tracking", "lost", "reinitialised"), "" with tracking off.
    """

    obj_id: int
    name: str
    plausibility: str
    score: float | None
    chosen_iteration: int
    translation_change_mm: float
    rotation_change_deg: float
    refined: bool = True
    note: str = ""
    init_in_mask: float | None = None
    warnings: tuple[str, ...] = ()
    track_state: str = ""


def _kv(types: MsgTypes, key: str, value: Any) -> Any:
    return types.new("diagnostic_msgs/msg/KeyValue", key=str(key), value=str(value))


def object_level(obj: ObjectDiagnostic) -> int:
    """An object's diagnostic level: OK when refined, plausible (or not judged), without warnings and not lost,
    else WARN."""
    fine = obj.refined and obj.plausibility in ("plausible", "unknown") and not obj.warnings
    return OK if fine and obj.track_state != "lost" else WARN


def object_status(types: MsgTypes, obj: ObjectDiagnostic, node_name: str) -> Any:
    """One ``DiagnosticStatus`` named "<node_name>: object <id> <name>"; level :func:`object_level`."""
    level = object_level(obj)
    message = ("lost, " if obj.track_state == "lost" else "") + f"{obj.plausibility}"
    message += "" if obj.refined else f", not refined ({obj.note})"
    message += "".join(f", {w}" for w in obj.warnings)
    values = [
        _kv(types, "object_id", obj.obj_id),
        _kv(types, "name", obj.name),
        _kv(types, "plausibility", obj.plausibility),
        _kv(types, "score", "" if obj.score is None else f"{obj.score:.4f}"),
        _kv(types, "chosen_iteration", obj.chosen_iteration),
        _kv(types, "translation_change_mm", f"{obj.translation_change_mm:.3f}"),
        _kv(types, "rotation_change_deg", f"{obj.rotation_change_deg:.3f}"),
        _kv(types, "refined", str(bool(obj.refined)).lower()),
        _kv(types, "note", obj.note),
        _kv(types, "init_in_mask", "" if obj.init_in_mask is None else f"{obj.init_in_mask:.3f}"),
        _kv(types, "warnings", ",".join(obj.warnings)),
    ]
    if obj.track_state:
        values.append(_kv(types, "track_state", obj.track_state))
    return types.new(
        "diagnostic_msgs/msg/DiagnosticStatus",
        level=types.byte(level),
        name=f"{node_name}: object {obj.obj_id} {obj.name}",
        message=message,
        hardware_id=str(obj.obj_id),
        values=values,
    )


def node_status(types: MsgTypes, node_name: str, level: int, message: str, values: Mapping[str, Any]) -> Any:
    """The node's own ``DiagnosticStatus`` from a dict of key -> value (rendered with ``str``)."""
    if level not in LEVEL_NAMES:
        raise DiagnosticsError(f"diagnostic level must be one of {sorted(LEVEL_NAMES)}, got {level}")
    return types.new(
        "diagnostic_msgs/msg/DiagnosticStatus",
        level=types.byte(level),
        name=node_name,
        message=str(message),
        hardware_id=node_name,
        values=[_kv(types, k, v) for k, v in values.items()],
    )


def build_diagnostics(
    types: MsgTypes,
    header: Any,
    objects: list[ObjectDiagnostic],
    node_name: str,
    node_level: int = OK,
    node_message: str = "",
    node_values: Mapping[str, Any] | None = None,
) -> Any:
    """DiagnosticArray: the node status first, then one status per object in the given order."""
    status = [node_status(types, node_name, node_level, node_message, node_values or {})]
    status += [object_status(types, o, node_name) for o in objects]
    return types.new("diagnostic_msgs/msg/DiagnosticArray", header=header, status=status)


def diagnostics_to_dicts(msg: Any) -> list[dict[str, Any]]:
    """DiagnosticArray -> [{"level": int, "name": str, "message": str, "values": {key: value}}] in order."""
    out = []
    for st in msg.status:
        values = {str(kv.key): str(kv.value) for kv in st.values}
        if len(values) != len(st.values):
            raise DiagnosticsError(f"status {st.name!r} has duplicate keys")
        out.append({"level": byte_value(st.level), "name": str(st.name), "message": str(st.message), "values": values})
    return out
