"""The refiner node's topics: its subscriptions (per-input QoS from parameters and ``qos_overrides``, ``auto``
reliability following the publishers, incompatible-QoS and lost-message events reported),
its publishers (reliable; the markers and plane outputs left out by parameter, an optional output left out when its
message package is missing), what is published on them, and the start-up line that names them.

Topic names and types: :mod:`msg_bridge.contract`; QoS: :mod:`spore_ros.node.qos`.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from typing import Any

from rclpy.node import Node
from rclpy.qos import QoSPolicyKind
from rclpy.qos_overriding_options import QoSOverridingOptions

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
from spore_ros.node.qos import (
    AUTO,
    DeliveryCheck,
    QosIncidents,
    adapt_reliability,
    make_qos,
    publisher_events,
    subscription_events,
)

#: the ``qos_overrides.<topic>.subscription.<policy>`` an input takes (rclpy's QoSOverridingOptions), with the
#: values accepted
OVERRIDE_POLICIES: dict[str, tuple[str, ...] | None] = {
    "reliability": ("reliable", "best_effort"),
    "history": ("keep_last", "keep_all"),
    "depth": None,  # an int >= 1
}
#: seconds between two looks at what the publishers of an ``auto`` input offer
ADAPT_PERIOD_S = 1.0
#: image inputs, with the small inputs of the same frames: as many images are expected (:class:`DeliveryCheck`)
_IMAGE_COMPANIONS = {"depth": ("camera_info", "initial_poses", "detections"), "masks": ("initial_poses", "detections")}


class InputSubscriptions:
    """The subscriptions of ``node`` for every input of ``p.inputs`` (:func:`msg_bridge.contract.inputs`),
    delivering ``callback(index, msg)`` (index in input order), with the QoS of ``p.qos[name]`` under the given
    ``qos_overrides.<topic>.subscription.*`` parameters (:data:`OVERRIDE_POLICIES`; an override that names no input
    subscription, or a value outside those, is a ValueError).

    An ``auto`` input (reliability ``auto`` and no reliability override) is subscribed with
    :func:`spore_ros.node.qos.adapt_reliability` of its publishers' offers, looked at every :data:`ADAPT_PERIOD_S`;
    when the answer changes the subscription is made again (one log line). :meth:`short` names the inputs that
    receive far fewer messages than their publishers send (:class:`spore_ros.node.qos.DeliveryCheck`).
    """

    def __init__(self, node: Node, p: Any, callback: Callable[[int, Any], None], incidents: QosIncidents) -> None:
        self._node, self._p, self._callback, self._incidents = node, p, callback, incidents
        self.topics = {name: node.resolve_topic_name(name) for name in p.inputs}
        overrides = given_overrides(node, self.topics)
        self._fixed = {n: overrides.get(n, {}).get("reliability") for n in p.inputs}  # override, else None
        self._kinds = {n: _override_kinds("reliability" in overrides.get(n, {})) for n in p.inputs}
        self.reliability = {
            n: self._fixed[n] or (p.qos[n].reliability if p.qos[n].reliability != AUTO else self._offered(n))
            for n in p.inputs
        }
        companions = {n: tuple(c for c in _IMAGE_COMPANIONS.get(n, ()) if c in p.inputs) for n in p.inputs}
        self.delivery = DeliveryCheck(p.inputs, companions)
        self.subs: dict[str, Any] = {n: self._subscribe(n) for n in p.inputs}
        self._timer = node.create_timer(ADAPT_PERIOD_S, self.adapt) if any(map(self.auto, p.inputs)) else None

    def auto(self, name: str) -> bool:
        """Whether input ``name`` follows its publishers (reliability ``auto``, no reliability override)."""
        return self._fixed[name] is None and self._p.qos[name].reliability == AUTO

    def mode(self, name: str) -> str:
        """``auto`` / ``reliable`` / ``best_effort``: what input ``name`` was configured with."""
        return self._fixed[name] or self._p.qos[name].reliability

    def _offered(self, name: str) -> str:
        infos = self._node.get_publishers_info_by_topic(self.topics[name])
        return adapt_reliability(info.qos_profile.reliability for info in infos)

    def _subscribe(self, name: str) -> Any:
        i = list(self._p.inputs).index(name)
        log = self._node.get_logger()
        events = subscription_events(
            name,
            log.warning,
            self._incidents,
            on_lost=functools.partial(self.delivery.lost, name),
            adapting=functools.partial(self.auto, name),
        )
        return self._node.create_subscription(
            _input_class(name, self._p.inputs[name]),
            name,
            functools.partial(self._deliver, name, i),
            make_qos(self.reliability[name], self._p.qos[name].depth),
            event_callbacks=events,
            qos_overriding_options=QoSOverridingOptions(self._kinds[name]),
        )

    def _deliver(self, name: str, index: int, msg: Any) -> None:
        self.delivery.delivered(name)
        self._callback(index, msg)

    def adapt(self) -> None:
        """Subscribe every ``auto`` input again whose publishers' offers call for another reliability."""
        for name in self._p.inputs:
            if self.auto(name):
                self._adapt_one(name)

    def _adapt_one(self, name: str) -> None:
        want = self._offered(name)
        if want != self.reliability[name]:
            n_pub = self._node.count_publishers(self.topics[name])
            offers = "all reliable" if want == "reliable" else "not all reliable" if n_pub else "none yet"
            self._node.get_logger().info(
                f"input '{self.topics[name]}': {n_pub} publisher(s), {offers}: subscribing {want} "
                f"(qos.{name}.reliability auto)"
            )
            self._node.destroy_subscription(self.subs[name])
            self.reliability[name] = want
            self.delivery.forget(name)
            self.subs[name] = self._subscribe(name)

    def close(self) -> None:
        """Destroy the subscriptions and the re-check timer (a managed node deactivated)."""
        if self._timer is not None:
            self._node.destroy_timer(self._timer)
            self._timer = None
        for sub in self.subs.values():
            self._node.destroy_subscription(sub)
        self.subs.clear()

    def short(self) -> list[str]:
        """One line per input with a publisher that delivers under the expected share: the topic, what
        arrived of what was expected, and the fix (the node status and the log say it)."""
        lines = []
        for name, (got, expected) in sorted(self.delivery.short().items()):
            topic = self.topics[name]
            n_pub = self._node.count_publishers(topic)
            if n_pub == 0:
                continue
            if self.reliability[name] == "reliable":  # retransmission cannot keep up with the publisher's segment
                fix = "give the publisher the Fast DDS profile (config/fastdds.xml)"
            elif self._offered(name) == "reliable":
                fix = f"set qos.{name}.reliability auto or reliable (the publishers offer reliable)"
            else:
                fix = "give the publisher the Fast DDS profile (config/fastdds.xml) or make it reliable"
            lines.append(
                f"{topic}: {n_pub} publisher(s), {got} of {expected} expected messages in "
                f"{self.delivery.window_s:g} s ({self.reliability[name]}): {fix}"
            )
        return lines

    def values(self) -> dict[str, Any]:
        """``qos.<input>`` (the reliability now, with ``auto`` when it follows) and ``transport_lost.<input>`` (the
        messages the middleware reported lost) of the node status."""
        out: dict[str, Any] = {
            f"qos.{n}": f"{self.reliability[n]} (auto)" if self.auto(n) else self.reliability[n] for n in self.subs
        }
        out.update({f"transport_lost.{n}": self.delivery.lost_total.get(n, 0) for n in self.subs})
        return out


def _override_kinds(reliability: bool) -> tuple[QoSPolicyKind, ...]:
    """The policies rclpy's overriding options declare for an input: history and depth, reliability when given (an
    ``auto`` input's reliability is the node's, declared by none)."""
    return (QoSPolicyKind.HISTORY, QoSPolicyKind.DEPTH) + ((QoSPolicyKind.RELIABILITY,) if reliability else ())


def given_overrides(node: Node, topics: Mapping[str, str]) -> dict[str, dict[str, Any]]:
    """Input name -> {policy: value} of the ``qos_overrides.<resolved topic>.subscription.<policy>`` parameters
    ``node`` was given (:data:`OVERRIDE_POLICIES`). A ``qos_overrides.*`` name that matches no input subscription
    (a typo, a remapped topic under its old name, a publisher's) or a value outside the policy's is a ValueError
    naming it: rclpy itself would ignore the first without a word."""
    by_topic = {t: n for n, t in topics.items()}
    out: dict[str, dict[str, Any]] = {}
    problems = []
    for key, param in sorted(node.get_parameters_by_prefix("qos_overrides").items()):
        topic, _, rest = key.rpartition(".subscription.")
        value = param.value
        if topic not in by_topic or rest not in OVERRIDE_POLICIES:
            problems.append(
                f"qos_overrides.{key} names no input subscription: the node takes "
                f"qos_overrides.<topic>.subscription.{{{','.join(OVERRIDE_POLICIES)}}} for {', '.join(topics.values())}"
            )
        elif OVERRIDE_POLICIES[rest] is not None and value not in OVERRIDE_POLICIES[rest]:
            problems.append(f"qos_overrides.{key} must be one of {list(OVERRIDE_POLICIES[rest])}, got {value!r}")
        elif OVERRIDE_POLICIES[rest] is None and not (type(value) is int and 1 <= value <= 1000):
            problems.append(f"qos_overrides.{key} must be an int in [1, 1000], got {value!r}")
        else:
            out.setdefault(by_topic[topic], {})[rest] = value
    if problems:
        raise ValueError("; ".join(problems))
    return out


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


def describe_topics(inputs: InputSubscriptions, pubs: Mapping[str, Any], p: Any) -> str:
    """The start-up line naming the resolved input and output topics and the matching settings (QoS: each input's
    reliability now, ``auto`` for those that follow their publishers)."""
    qos = ", ".join(f"{n} {inputs.mode(n)}{f' ({inputs.reliability[n]})' * inputs.auto(n)}" for n in p.inputs)
    return (
        f"subscribed {', '.join(inputs.subs[n].topic_name for n in p.inputs)}; publishing "
        f"{', '.join(pub.topic_name for pub in pubs.values())}; slop {p.slop_s or 'auto'} (s), queue {p.queue_s} s, "
        f"camera_info {p.camera_info}, max input age {p.max_input_age_s} s, QoS {qos}"
    )
