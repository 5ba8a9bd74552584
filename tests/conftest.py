"""Session-wide test set-up: every ROS participant the tests create, in this process and in the child processes
it starts, uses the Fast DDS profile the project ships (config/fastdds.xml: a shared-memory segment large enough
for 640 x 480 and 1280 x 720 images). The test publishers stand in for camera drivers, and docs/ros_interface.md
says drivers must run with the profile: at Fast DDS defaults a best-effort subscription loses most large images.
Fast DDS reads the file once per process, when the first participant is created, so it is set before any test
runs. A profile the user set already is kept."""

from __future__ import annotations

import os
from pathlib import Path

PROFILE = Path(__file__).resolve().parents[1] / "config" / "fastdds.xml"

if not any(
    v in os.environ
    for v in ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE", "FASTDDS_BUILTIN_TRANSPORTS")
):
    os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(PROFILE)
