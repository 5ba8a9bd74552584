"""The ROS 2 message packages the node uses that come as no wheel: their ``.msg`` files, the one source of them.

``<package>/msg/<Type>.msg`` beside this file holds the definitions of the upstream packages: ``vision_msgs``
4.1 (https://github.com/ros-perception/vision_msgs, Apache-2.0; all 16 messages, the comments of the five the
detections output uses are upstream's, the others carry a one-line summary) and ``tf2_msgs``' ``TFMessage``
(https://github.com/ros2/geometry2, BSD). Both worlds read these files:

- rosbags typestores (:mod:`msg_bridge.vision_msgs_defs`), so bags carry these schemas;
- ``make install`` (:mod:`msg_bridge.interfaces.build`), which builds them with ``rosidl_generate_interfaces``
  into the venv when they do not import (a ROS install's ``ros-jazzy-vision-msgs`` is used as it is).

A type hash follows from the definition (comments left out), so identical fields give the upstream hash and the
packages built here interoperate with the upstream ones.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from spore_core.bounded_io import read_limited

#: folder of the ``<package>/msg/*.msg`` files (package data)
INTERFACES_DIR = Path(__file__).resolve().parent
#: Largest ``.msg`` file read (bytes); the largest here is under 2 kB.
MAX_MSG_BYTES = 64 << 10


@dataclass(frozen=True)
class InterfacePackage:
    """One message package defined here: its name, the upstream version, and the packages its messages use."""

    name: str
    version: str
    license: str
    dependencies: tuple[str, ...]

    @property
    def msg_dir(self) -> Path:
        return INTERFACES_DIR / self.name / "msg"

    def msg_files(self) -> list[Path]:
        """The package's ``.msg`` files, sorted by type name."""
        return sorted(self.msg_dir.glob("*.msg"))

    def type_names(self) -> list[str]:
        """``<package>/msg/<Type>`` of every message, sorted."""
        return [f"{self.name}/msg/{p.stem}" for p in self.msg_files()]


#: the message packages defined here, by name
PACKAGES: dict[str, InterfacePackage] = {
    p.name: p
    for p in (
        InterfacePackage("vision_msgs", "4.1.1", "Apache-2.0", ("std_msgs", "geometry_msgs")),
        InterfacePackage("tf2_msgs", "0.39.0", "BSD-3-Clause", ("std_msgs", "geometry_msgs")),
    )
}


def read_msg(path: Path) -> str:
    """The text of one ``.msg`` file (at most :data:`MAX_MSG_BYTES`; ``ValueError`` naming it otherwise)."""
    return read_limited(path, MAX_MSG_BYTES, ".msg file", ValueError).decode("utf-8")


def msg_definitions(package: str) -> dict[str, str]:
    """``<package>/msg/<Type>`` -> ``.msg`` text of every message of ``package`` (a key of :data:`PACKAGES`)."""
    pkg = PACKAGES[package]
    return {f"{package}/msg/{p.stem}": read_msg(p) for p in pkg.msg_files()}
