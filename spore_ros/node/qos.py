"""QoS profiles from parameters, incompatible-QoS reporting and the input watchdog.

A QoS mismatch between a publisher and a subscription is silent in ROS 2 (no callback, no warning), the
complaint users raise most about perception nodes. Everything here exists to make it loud: the event callbacks
name the topic and the disagreeing policy, and the watchdog names inputs that went quiet, with their publisher
count, so "no publisher" and "publishers but nothing arrives (QoS?)" read differently.

``auto`` reliability (:func:`adapt_reliability`) subscribes with what the publishers offer, as ``ros2 bag record``
adapts its request. A reliable subscription to a reliable publisher has every lost fragment of a large image sent
again; a best-effort one loses the whole image (Fast DDS's default 512 KiB shared-memory segment holds less than one
640 x 480 depth image). :class:`DeliveryCheck` notices images that do not arrive although their publisher sends
them: the middleware's message-lost count, and the small inputs of the same frames that did arrive.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSPolicyKind,
    QoSProfile,
    ReliabilityPolicy,
    qos_policy_name_from_kind,
)

#: parameter value -> rclpy reliability
RELIABILITY: dict[str, ReliabilityPolicy] = {
    "reliable": ReliabilityPolicy.RELIABLE,
    "best_effort": ReliabilityPolicy.BEST_EFFORT,
}


#: ``qos.<input>.reliability`` that follows the publishers (:func:`adapt_reliability`)
AUTO = "auto"
#: seconds of deliveries :class:`DeliveryCheck` compares
DELIVERY_WINDOW_S = 5.0
#: an input is short when it delivered under this share of the messages expected in the window
DELIVERY_MIN_SHARE = 0.9
#: fewer expected messages than this in the window say nothing
DELIVERY_MIN_EXPECTED = 5


def adapt_reliability(offered: Iterable[Any]) -> str:
    """The reliability (a :data:`RELIABILITY` key) a subscription takes when the topic's publishers offer
    ``offered`` (rclpy ReliabilityPolicy each), as ``ros2 bag record`` adapts its request: reliable when every
    publisher offers reliable, else best effort, which hears both; best effort while there is none yet."""
    offered = list(offered)
    return "reliable" if offered and all(o == ReliabilityPolicy.RELIABLE for o in offered) else "best_effort"


def make_qos(reliability: str, depth: int) -> QoSProfile:
    """Keep-last QoS with ``depth`` (>= 1) and ``reliability`` in :data:`RELIABILITY`, volatile durability."""
    if reliability not in RELIABILITY:
        raise ValueError(f"reliability must be one of {sorted(RELIABILITY)}, got {reliability!r}")
    if int(depth) < 1:
        raise ValueError(f"QoS depth must be >= 1, got {depth}")
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=int(depth),
        reliability=RELIABILITY[reliability],
        durability=DurabilityPolicy.VOLATILE,
    )


def policy_name(kind: Any) -> str:
    """rmw policy kind (int or QoSPolicyKind) -> readable name such as ``"RELIABILITY"``."""
    try:
        return str(qos_policy_name_from_kind(QoSPolicyKind(int(kind))))
    except (ValueError, TypeError):
        return f"policy kind {kind}"


@dataclass
class QosIncidents:
    """Thread-safe count of incompatible-QoS events per topic, with the last policy named."""

    counts: dict[str, int] = field(default_factory=dict)
    last_policy: dict[str, str] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def record(self, topic: str, policy: str, n: int) -> None:
        with self._lock:
            self.counts[topic] = self.counts.get(topic, 0) + max(1, int(n))
            self.last_policy[topic] = policy

    def snapshot(self) -> dict[str, tuple[int, str]]:
        with self._lock:
            return {t: (c, self.last_policy.get(t, "")) for t, c in self.counts.items()}


def subscription_events(
    topic: str,
    warn: Callable[[str], None],
    incidents: QosIncidents | None = None,
    on_lost: Callable[[int], None] | None = None,
    adapting: Callable[[], bool] | None = None,
) -> SubscriptionEventCallbacks:
    """Event callbacks for a subscription on ``topic`` that warn on a requested-incompatible QoS and pass the
    middleware's lost-message counts to ``on_lost(n)``. While ``adapting()`` is true (``auto`` reliability, which
    follows the publishers: a new best-effort publisher meets the reliable subscription for up to one check), an
    incompatible reliability is not an incident: ``adapting`` re-checks the publishers."""

    def on_incompatible(info: Any) -> None:
        name = policy_name(info.last_policy_kind)
        if adapting is not None and name == "RELIABILITY" and adapting():
            return
        if incidents is not None:
            incidents.record(topic, name, info.total_count_change)
        warn(
            f"incompatible QoS on input '{topic}': a publisher offers a {name} policy this subscription cannot "
            f"accept ({info.total_count} incompatible publisher(s) so far); set the qos.* parameters of this "
            f"input to match the publisher (e.g. best_effort or auto for sensor-data publishers)"
        )

    def message_lost(info: Any) -> None:
        if on_lost is not None:
            on_lost(int(info.total_count_change))

    return SubscriptionEventCallbacks(incompatible_qos=on_incompatible, message_lost=message_lost)


def publisher_events(
    topic: str, warn: Callable[[str], None], incidents: QosIncidents | None = None
) -> PublisherEventCallbacks:
    """Event callbacks for a publisher on ``topic`` that warn on an offered-incompatible QoS."""

    def on_incompatible(info: Any) -> None:
        name = policy_name(info.last_policy_kind)
        if incidents is not None:
            incidents.record(topic, name, info.total_count_change)
        warn(
            f"incompatible QoS on output '{topic}': a subscription requests a {name} policy this publisher does "
            f"not offer ({info.total_count} incompatible subscription(s) so far)"
        )

    return PublisherEventCallbacks(incompatible_qos=on_incompatible)


class InputWatchdog:
    """Remembers when each input last delivered a message and names the ones silent for too long.

    Times are seconds of a monotonic clock (``time.monotonic`` by default) so that a simulated or replayed
    ROS clock cannot fake liveness. Topics in ``once`` need one message only (camera_info with
    ``sync.camera_info: latest``: drivers publish it latched or rarely): silent only until their first message.
    """

    def __init__(
        self,
        topics: Iterable[str],
        timeout_s: float,
        clock: Callable[[], float] = time.monotonic,
        once: Iterable[str] = (),
    ):
        if not timeout_s > 0:
            raise ValueError(f"watchdog timeout must be > 0 s, got {timeout_s}")
        self.timeout_s = float(timeout_s)
        self._clock = clock
        start = clock()
        self._last: dict[str, float] = dict.fromkeys(topics, start)
        self._count: dict[str, int] = dict.fromkeys(self._last, 0)
        self._once = frozenset(once)
        self._lock = threading.Lock()
        if not self._last:
            raise ValueError("watchdog needs at least one topic")
        if not self._once <= set(self._last):
            raise ValueError(f"once topics {sorted(self._once - set(self._last))} are not watched")

    def note(self, topic: str) -> None:
        """Record a message on ``topic`` (one of the watched topics)."""
        if topic not in self._last:
            raise ValueError(f"topic {topic!r} is not watched (watched: {sorted(self._last)})")
        now = self._clock()
        with self._lock:
            self._last[topic] = now
            self._count[topic] += 1

    def silent(self) -> dict[str, float]:
        """Topic -> seconds since its last message (or since start), for topics silent longer than the timeout."""
        now = self._clock()
        with self._lock:
            return {
                t: now - s
                for t, s in self._last.items()
                if now - s > self.timeout_s and not (t in self._once and self._count[t] > 0)
            }

    def counts(self) -> dict[str, int]:
        """Topic -> messages received so far."""
        with self._lock:
            return dict(self._count)

    def report(self, topic_of: Callable[[str], str], publishers: Callable[[str], int]) -> str | None:
        """One warning line naming every silent input with its resolved topic (``topic_of(name)``) and its
        publisher count (``publishers(topic)``), so that "no publisher" and "publishers but nothing arrives
        (QoS?)" read differently; None when no input is silent."""
        silent = self.silent()
        if not silent:
            return None
        counts = self.counts()
        parts = []
        for name, age in sorted(silent.items()):
            topic = topic_of(name)
            n_pub = publishers(topic)
            if n_pub == 0:
                why = "no publisher"
            elif counts[name] == 0:
                why = f"{n_pub} publisher(s) but nothing received yet (QoS, type or stamps?)"
            else:
                why = f"{n_pub} publisher(s), {counts[name]} message(s) received before"
            since = "since start" if counts[name] == 0 else "since the last one"
            parts.append(f"'{topic}' silent for {age:.1f} s {since}: {why}")
        return "inputs without messages: " + "; ".join(parts)


class DeliveryCheck:
    """Per input, over the last ``window_s`` seconds: the messages delivered and the messages the middleware
    reported lost (a gap in a best-effort stream: a large sample the publisher's shared-memory segment could not
    hold, or fragments dropped), to name the inputs that receive far fewer messages than their publishers send.

    An input's expected count is what it delivered plus what was reported lost, or, when more, what its
    ``companions`` (small inputs of the same frames: camera_info, initial_poses) delivered. Times are
    ``clock()`` seconds (monotonic).
    """

    def __init__(
        self,
        inputs: Iterable[str],
        companions: Mapping[str, Sequence[str]],
        window_s: float = DELIVERY_WINDOW_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.window_s = float(window_s)
        self._clock = clock
        self._companions = {k: tuple(v) for k, v in companions.items()}
        self._lock = threading.Lock()
        self._events: dict[str, collections.deque[tuple[float, int, int]]] = {
            n: collections.deque(maxlen=2000) for n in inputs
        }  # (time, delivered, lost)
        self.lost_total: collections.Counter[str] = collections.Counter()

    def delivered(self, name: str) -> None:
        """Input ``name`` delivered a message."""
        with self._lock:
            self._events[name].append((self._clock(), 1, 0))

    def lost(self, name: str, n: int) -> None:
        """The middleware reported ``n`` messages of input ``name`` lost."""
        if n <= 0:
            return
        with self._lock:
            self._events[name].append((self._clock(), 0, int(n)))
            self.lost_total[name] += int(n)

    def forget(self, name: str) -> None:
        """Drop the window of ``name`` (its subscription was replaced: the counts start again)."""
        with self._lock:
            self._events[name].clear()

    def _window_locked(self, name: str) -> tuple[int, int]:
        since = self._clock() - self.window_s
        recent = [(d, lo) for t, d, lo in self._events[name] if t >= since]
        return sum(d for d, _ in recent), sum(lo for _, lo in recent)

    def short(self) -> dict[str, tuple[int, int]]:
        """Input -> (delivered, expected) in the window, for inputs that delivered under
        :data:`DELIVERY_MIN_SHARE` of at least :data:`DELIVERY_MIN_EXPECTED` expected messages."""
        with self._lock:
            counts = {n: self._window_locked(n) for n in self._events}
        out = {}
        for name, (got, lost) in counts.items():
            expected = max([got + lost] + [counts[c][0] for c in self._companions.get(name, ()) if c in counts])
            if expected >= DELIVERY_MIN_EXPECTED and got < DELIVERY_MIN_SHARE * expected:
                out[name] = (got, expected)
        return out
