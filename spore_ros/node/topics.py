"""The refiner node's topics: its subscriptions (per-input QoS from parameters, incompatible-QoS events reported),
its publishers (reliable; the markers and plane outputs left out by parameter, an optional output left out when its
message package is missing), what is published on them, and the start-up line that names them.

Topic names and types: :mod:`msg_bridge.contract`; QoS: :mod:`spore_ros.node.qos`.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from typing import Any

from rclpy.node import Node

from msg_bridge.contract import (
    OPTIONAL_OUTPUTS,
    OUTPUTS,
    TF_QOS,
    TOPIC_DIAGNOSTICS,
    TOPIC_MARKERS,
    TOPIC_PLANE,
    TOPIC_TF,
)
from msg_bridge.diagnostics import node_status
from msg_bridge.headers import make_header
from msg_bridge.types import RCLPY_TYPES
from spore_ros.node.counters import merge_node_values
from spore_ros.node.qos import QosIncidents, make_qos, publisher_events, subscription_events


def make_subscriptions(
    node: Node, p: Any, callback: Callable[[int, Any], None], incidents: QosIncidents
) -> dict[str, Any]:
    """Input name -> subscription of ``node`` for every input of ``p.inputs`` (:func:`msg_bridge.contract.inputs`),
    delivering ``callback(index, msg)`` (index in input order), with the QoS of ``p.qos[name]``."""
    log = node.get_logger()
    return {
        name: node.create_subscription(
            _input_class(name, typename),
            name,
            functools.partial(callback, i),
            make_qos(p.qos[name].reliability, p.qos[name].depth),
            event_callbacks=subscription_events(name, log.warning, incidents),
        )
        for i, (name, typename) in enumerate(p.inputs.items())
    }


def _input_class(name: str, typename: str) -> type:
    """The message class of input ``name``; a missing message package is a ValueError saying what to install."""
    try:
        return RCLPY_TYPES.cls(typename)
    except ImportError as err:
        package = typename.split("/")[0]
        raise ValueError(
            f"input '{name}' is {typename}, but {package} does not import ({err}): run 'make install' (builds it "
            f"into the venv) or install ros-jazzy-{package.replace('_', '-')}"
        ) from None


def make_publishers(
    node: Node, p: Any, incidents: QosIncidents, have: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """Topic -> publisher of ``node`` for the outputs ``p`` asks for (markers unless ``marker_mode`` "none", the
    plane with ``publish_plane``, /tf unless ``tf`` "none") whose message package is installed. ``have``: publishers
    made before, kept, and not made again (an output parameter changed at run time: only the missing ones are
    made; one no longer asked for stays, idle)."""
    skip = ({TOPIC_MARKERS} if p.marker_mode == "none" else set()) | (set() if p.publish_plane else {TOPIC_PLANE})
    have = have or {}
    skip |= ({TOPIC_TF} if p.tf == "none" else set()) | set(have)
    pubs = {
        t: _publisher(node, t, ty, TF_QOS.depth if t == TOPIC_TF else p.output_qos_depth, incidents)
        for t, ty in {**OUTPUTS, **OPTIONAL_OUTPUTS}.items()
        if t not in skip
    }
    return {**have, **{topic: pub for topic, pub in pubs.items() if pub is not None}}  # optional ones may be None


def _publisher(node: Node, topic: str, typename: str, depth: int, incidents: QosIncidents) -> Any:
    """A reliable publisher of ``topic``, or None (logged) for an optional output without its message package."""
    try:
        cls = RCLPY_TYPES.cls(typename)
    except ImportError:
        if topic not in OPTIONAL_OUTPUTS:
            raise
        node.get_logger().info(f"{typename.split('/')[0]} not installed: not publishing {topic}")
        return None
    qos, events = make_qos("reliable", depth), publisher_events(topic, node.get_logger().warning, incidents)
    return node.create_publisher(cls, topic, qos, event_callbacks=events)


def publish_outputs(
    pubs: Mapping[str, Any], outputs: Mapping[str, Any], node_name: str, node_values: Callable[[], Mapping[str, Any]]
) -> None:
    """Publish each message of ``outputs`` (topic -> message object, or CDR bytes from the worker process, published
    raw) that has a publisher; a DiagnosticArray gets the node's values (``node_values()``) in its node status."""
    for topic, msg in outputs.items():
        pub = pubs.get(topic)
        if pub is not None and msg is not None:
            if topic == TOPIC_DIAGNOSTICS:
                merge_node_values(msg, node_name, node_values(), RCLPY_TYPES)
            pub.publish(msg)


def node_status_message(node_name: str, now_ns: int, summary: tuple[int, str, Mapping[str, Any]]) -> Any:
    """The DiagnosticArray of the node status alone: ``summary`` (level, message, values) stamped ``now_ns`` (the
    node clock: not derived from an input frame, as diagnostic_updater does)."""
    level, message, values = summary
    header = make_header(RCLPY_TYPES, now_ns, "")
    status = node_status(RCLPY_TYPES, node_name, level, message, values)
    return RCLPY_TYPES.new(OUTPUTS[TOPIC_DIAGNOSTICS], header=header, status=[status])


def describe_topics(subs: Mapping[str, Any], pubs: Mapping[str, Any], p: Any) -> str:
    """The start-up line naming the resolved input and output topics and the matching settings."""
    return (
        f"subscribed {', '.join(subs[n].topic_name for n in p.inputs)}; publishing "
        f"{', '.join(pub.topic_name for pub in pubs.values())}; slop {p.slop_s or 'auto'} (s), queue {p.queue_s} s, "
        f"camera_info {p.camera_info}, max input age {p.max_input_age_s} s, QoS "
        f"{', '.join(sorted({q.reliability for q in p.qos.values()}))}"
    )
