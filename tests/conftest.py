"""Session-wide test set-up: every ROS participant the tests create, in this process and in the child processes
it starts, uses the Fast DDS profile the project ships (config/fastdds.xml: a shared-memory segment large enough
for 640 x 480 and 1280 x 720 images). The test publishers stand in for camera drivers, and docs/ros_interface.md
says drivers must run with the profile: at Fast DDS defaults a best-effort subscription loses most large images.
Fast DDS reads the file once per process, when the first participant is created, so it is set before any test
runs. A profile the user set already is kept.

It also holds the fixtures that several test modules share: the YCB-Video stand-in registry, the demo bag's frames
and the generated frames the converter tests write as dataset folders."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROFILE = ROOT / "config" / "fastdds.xml"

if not any(
    v in os.environ
    for v in ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE", "FASTDDS_BUILTIN_TRANSPORTS")
):
    os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(PROFILE)
DEMO_BAG = ROOT / "bags" / "demo.mcap"


@pytest.fixture(scope="session")
def registry():
    """The 21 YCB-Video stand-in objects (:func:`spore_core.objects.ycbv_models.ycbv_registry`): one build shared
    by every test, which must treat it as read-only."""
    from spore_core.objects.ycbv_models import ycbv_registry

    return ycbv_registry()


@pytest.fixture(scope="module")
def bag_frames() -> list:
    """Every :class:`BagFrame` of the bundled demo bag (each one complete: depth, camera_info, masks, initial and
    ground-truth poses), in stamp order; one read per test module (the messages are mutable)."""
    from spore_ros.tools.bag_io import read_frames

    frames = list(read_frames(DEMO_BAG))
    assert len(frames) >= 2 and all(f.complete for f in frames)
    return frames


@pytest.fixture(scope="module")
def ycbv_frames(registry) -> list:
    """Three generated frames of 2-3 objects without sensor noise, their ground-truth and initial rotations
    orthonormal to about 1e-6 only, as real meta.mat rotations and the inits derived from them: the source of the
    tiny YCB-Video and BOP folders that the converter tests write."""
    import numpy as np
    from test_ycbv_io import imprecise

    from spore_core.synthesis.scene_gen import generate_frames

    frames = generate_frames(registry, 3, 5, n_objects=(2, 3), noise=False)
    rng = np.random.default_rng(12)
    for f in frames:
        f.gt_poses, f.init_poses = imprecise(f.gt_poses, rng), imprecise(f.init_poses, rng)
    return frames
