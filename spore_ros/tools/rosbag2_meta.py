"""What rosbag2 (Jazzy) records beside the messages, for the bags :mod:`spore_ros.tools.bag_writer` writes.

- Per MCAP channel (the ``ros2`` MCAP profile; rosbag2_storage_mcap writes and reads these keys):
  ``offered_qos_profiles``, a YAML list of QoS profiles (:func:`topic_profiles`; what ``ros2 bag play``
  offers when it republishes the topic), and ``topic_type_hash``, the ``RIHS01_<64 hex>`` type description
  hash (:func:`type_hash`). :meth:`TopicRecord.channel_metadata` gives both.
- Per bag: a ``rosbag2`` metadata record ``{"ROS_DISTRO": "jazzy"}`` (:data:`ROSBAG2_RECORD`), and, for a bag
  folder, ``metadata.yaml`` (:func:`metadata_yaml`, rosbag2 metadata version 9, storage ``mcap``).

QoS enums are written as rmw's numbers (history 1 keep-last; reliability 1 reliable, 2 best-effort; durability
1 transient-local, 2 volatile; liveliness 0 system default), the form rosbag2 wrote before Jazzy (Jazzy
reads numbers as well as the names it writes itself); deadline, lifespan and liveliness lease are ``{sec: 0, nsec: 0}``,
rmw's "default" (no limit). The QoS of each topic of the node's contract comes from
:data:`msg_bridge.contract.TOPIC_QOS`; a topic outside it keeps the QoS its input bag recorded, else gets
rosbag2's default offer (:data:`DEFAULT_QOS`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import yaml

from msg_bridge.contract import TOPIC_QOS, TopicQos, bag_topic

ROS_DISTRO = "jazzy"
#: rosbag2's metadata format version of Jazzy (QoS profiles as a YAML list, ``ros_distro``)
METADATA_VERSION = 9
#: the MCAP metadata record rosbag2_storage_mcap writes and reads (name, data)
ROSBAG2_RECORD = ("rosbag2", {"ROS_DISTRO": ROS_DISTRO})
#: rosbag2's publisher offer when a bag records no QoS for a topic (rclcpp's default profile, depth 10)
DEFAULT_QOS = TopicQos("reliable", "volatile", 10)
QOS_KEY, HASH_KEY = "offered_qos_profiles", "topic_type_hash"

# rmw_qos_*_policy_t values
_KEEP_LAST = 1
_RELIABILITY = {"reliable": 1, "best_effort": 2}
_DURABILITY = {"transient_local": 1, "volatile": 2}
_LIVELINESS_SYSTEM_DEFAULT = 0
_BAG_QOS = {bag_topic(name): q for name, q in TOPIC_QOS.items()}


def qos_profile(q: TopicQos) -> dict[str, Any]:
    """One rosbag2 QoS profile (keys in rosbag2's order) of ``q``."""
    no_limit = {"sec": 0, "nsec": 0}
    return {
        "history": _KEEP_LAST,
        "depth": int(q.depth),
        "reliability": _RELIABILITY[q.reliability],
        "durability": _DURABILITY[q.durability],
        "deadline": dict(no_limit),
        "lifespan": dict(no_limit),
        "liveliness": _LIVELINESS_SYSTEM_DEFAULT,
        "liveliness_lease_duration": dict(no_limit),
        "avoid_ros_namespace_conventions": False,
    }


def type_hash(typestore: Any, typename: str) -> str:
    """``RIHS01_<64 hex>``: the ROS 2 type description hash of ``typename`` in a rosbags ``typestore``."""
    return str(typestore.hash_rihs01(typename))


def recorded_profiles(text: str) -> list[dict[str, Any]] | None:
    """The QoS profiles of an input bag's ``offered_qos_profiles`` text (YAML read bounded, no aliases), or None
    when it is not a list of profiles with every rosbag2 key."""
    from spore_core.yaml_io import load_yaml_text

    try:
        doc = load_yaml_text(text, QOS_KEY)
    except ValueError:
        return None
    keys = qos_profile(DEFAULT_QOS).keys()
    ok = isinstance(doc, list) and doc and all(isinstance(p, dict) and keys <= p.keys() for p in doc)
    return [{k: p[k] for k in keys} for p in doc] if ok else None


def topic_profiles(topic: str, recorded: Mapping[str, str] | None = None) -> list[dict[str, Any]]:
    """The QoS profiles a bag records for ``topic``: its contract QoS (:data:`msg_bridge.contract.TOPIC_QOS`),
    else the ones in ``recorded`` (the input bag's channel metadata), else :data:`DEFAULT_QOS`."""
    if topic in _BAG_QOS:
        return [qos_profile(_BAG_QOS[topic])]
    text = (recorded or {}).get(QOS_KEY, "")
    return (recorded_profiles(text) if text else None) or [qos_profile(DEFAULT_QOS)]


@dataclass
class TopicRecord:
    """One topic of a bag as rosbag2 lists it: name, type, type hash, QoS profiles and messages written."""

    name: str
    typename: str
    type_hash: str
    profiles: list[dict[str, Any]]
    count: int = 0

    def channel_metadata(self) -> dict[str, str]:
        """The MCAP channel metadata: ``offered_qos_profiles`` (YAML text) and ``topic_type_hash``."""
        return {QOS_KEY: yaml.safe_dump(self.profiles, sort_keys=False), HASH_KEY: self.type_hash}


def metadata_yaml(file_name: str, topics: list[TopicRecord], start_ns: int, end_ns: int) -> str:
    """The ``metadata.yaml`` of a rosbag2 folder holding the one MCAP file ``file_name`` with ``topics``, its
    messages logged from ``start_ns`` to ``end_ns`` (both 0 for an empty bag)."""
    total = sum(t.count for t in topics)
    start, duration = {"nanoseconds_since_epoch": int(start_ns)}, {"nanoseconds": int(end_ns - start_ns)}
    info = {
        "version": METADATA_VERSION,
        "storage_identifier": "mcap",
        "duration": duration,
        "starting_time": start,
        "message_count": total,
        "topics_with_message_count": [
            {
                "topic_metadata": {
                    "name": t.name,
                    "type": t.typename,
                    "serialization_format": "cdr",
                    QOS_KEY: t.profiles,
                    "type_description_hash": t.type_hash,
                },
                "message_count": t.count,
            }
            for t in topics
        ],
        "compression_format": "",
        "compression_mode": "",
        "relative_file_paths": [file_name],
        "files": [  # copies: the same objects twice would be written as a YAML anchor and alias
            {"path": file_name, "starting_time": dict(start), "duration": dict(duration), "message_count": total}
        ],
        "custom_data": None,
        "ros_distro": ROS_DISTRO,
    }
    return yaml.safe_dump({"rosbag2_bagfile_information": info}, sort_keys=False)
